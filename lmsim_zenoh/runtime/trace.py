"""Off-by-default tracing of the critical path (``LMSIM_TRACE=DIR``), without Zenoh.

With ``LMSIM_TRACE`` set, every process of a run records, per message, the monotonic time (ns, one
clock for all processes of a machine) of: ``put`` (a publisher starts encoding), ``sent`` (the
put returned), ``wake`` (the subscriber's callback began), ``decoded``, ``locked`` (the node's
lock is held) and ``handled`` (the logic returned), with the key, the step and the node. Each
process writes ``DIR/<node>-<pid>.trace`` (one ``t_ns event key step`` line per event) when it
stops. ``benchmarks/trace_step.py`` turns those files into the per-hop breakdown of one step.

Off (the default), :func:`tracer` returns None and the call sites do one ``is not None`` test.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

ENV = "LMSIM_TRACE"
MAX_EVENTS = 2_000_000  # bounded: a long traced run keeps its first events only


class Tracer:
    """An append-only event list of one process (list.append is atomic under the GIL)."""

    def __init__(self, out_dir: str | Path, node: str) -> None:
        self.path = Path(out_dir) / f"{node}-{os.getpid()}.trace"
        self.events: list[tuple[int, str, str, int]] = []
        self._lock = threading.Lock()

    def mark(self, event: str, key: str, step: int | None) -> None:
        if len(self.events) < MAX_EVENTS:
            self.events.append((time.monotonic_ns(), event, key, -1 if step is None else int(step)))

    def mark_at(self, t_ns: int, event: str, key: str, step: int | None) -> None:
        if len(self.events) < MAX_EVENTS:
            self.events.append((t_ns, event, key, -1 if step is None else int(step)))

    def dump(self) -> None:
        with self._lock:
            events, self.events = self.events, []
        if not events:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as fh:
            fh.writelines(f"{t} {e} {k} {s}\n" for t, e, k, s in events)


def tracer(node: str) -> Tracer | None:
    """The process's tracer when ``LMSIM_TRACE`` names a directory, else None."""
    out = os.environ.get(ENV)
    return Tracer(out, node) if out else None


def read_traces(out_dir: str | Path) -> dict[str, list[tuple[int, str, str, int]]]:
    """Every ``*.trace`` file of a directory: node file stem -> its events (read while a process still
    writes, a last line without its newline is left for later)."""
    res: dict[str, list[tuple[int, str, str, int]]] = {}
    for p in sorted(Path(out_dir).glob("*.trace")):
        evs = []
        text = p.read_text()
        for line in text[: text.rfind("\n") + 1].splitlines():
            t, e, k, s = line.split(" ")
            evs.append((int(t), e, k, int(s)))
        res[p.stem] = evs
    return res


STAGES = ("encode+put", "transit", "decode", "lock", "compute")


def _first(events: list[tuple[int, str, str, int]]) -> dict[tuple[str, int], int]:
    out: dict[tuple[str, int], int] = {}
    for t, e, k, s in events:
        out.setdefault((e, k, s), t)
    return out


def loop_breakdown(traces: dict[str, list[tuple[int, str, str, int]]], state_key: str,
                   skip: int = 50) -> dict[str, dict[str, list[float]]]:
    """Per hop of the closed loop (``sim/cmd``: planner -> sim, ``sim/meas``: sim -> filter, ``state_key``:
    filter -> planner), per stage, the microseconds of every step: ``encode+put`` (the sender: put ->
    put returned), ``transit`` (put returned -> the receiver's callback began: routing and wake-up),
    ``decode`` (decode and validation), ``lock`` (until the logic runs), ``compute`` (the receiver's
    logic), plus ``hop`` (put -> the receiver's logic called) and ``step`` (cmd k put -> cmd k+1 put).
    The first ``skip`` steps (start-up) are left out.

    A hop delivered in-process (composed nodes) has no encoding, transit nor decoding: ``lock`` and
    ``hop`` are from the output's hand-over to the co-located node's call."""
    firsts = {name: _first(evs) for name, evs in traces.items()}

    def owner(event: str, key: str) -> dict[tuple[str, str, int], int]:
        """The trace of the process with the most ``event`` marks for ``key`` (the sender, the receiver)."""
        best = max(firsts.values(), key=lambda f: sum(1 for (e, k, _) in f if e == event and k == key),
                   default={})
        return best

    cmd_put = owner("put", "sim/cmd")
    steps = sorted(s for (e, k, s) in cmd_put if e == "put" and k == "sim/cmd" and s > skip)
    res: dict[str, dict[str, list[float]]] = {}
    for key in ("sim/cmd", "sim/meas", state_key):
        snd, rcv = owner("put", key), owner("locked", key)
        st: dict[str, list[float]] = {n: [] for n in (*STAGES, "hop")}
        for s in steps:
            put, sent, local = snd.get(("put", key, s)), snd.get(("sent", key, s)), rcv.get(("local", key, s))
            wake, dec = rcv.get(("wake", key, s)), rcv.get(("decoded", key, s))
            locked, handled = rcv.get(("locked", key, s)), rcv.get(("handled", key, s))
            if locked is None or handled is None:
                continue
            if local is not None:  # composed: a direct call
                st["lock"].append((locked - local) / 1e3)
                st["hop"].append((locked - local) / 1e3)
            elif None not in (put, sent, wake, dec):
                st["encode+put"].append((sent - put) / 1e3)
                st["transit"].append((wake - sent) / 1e3)
                st["decode"].append((dec - wake) / 1e3)
                st["lock"].append((locked - dec) / 1e3)
                st["hop"].append((locked - put) / 1e3)
            st["compute"].append((handled - locked) / 1e3)
        res[key] = st
    res["step"] = {"step": [(cmd_put[("put", "sim/cmd", s + 1)] - cmd_put[("put", "sim/cmd", s)]) / 1e3
                            for s in steps if ("put", "sim/cmd", s + 1) in cmd_put]}
    return res
