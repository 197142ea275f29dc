"""The yardstick a user would pick: dora-rs's three-node Python ring (sim -> filter -> planner -> sim).

    pip install -e '.[bench]'                      # dora-rs and dora-rs-cli 1.1.0 (benchmark only)
    python benchmarks/dora_ring.py --loops 5000    # one `dora run` of the ring; prints loops/s and hop p50

Each member decodes the msgpack message it takes and encodes its own, of the loop's sizes (``SIZES``: the
sim's measurement ~60 bytes, the filter's state ~400, the planner's command ~60), as our nodes do; one
message in flight. The sim starts the loop and, after ``WARMUP`` loops, times ``loops`` of them and the
hops it receives (the planner's put -> decoded in the sim, one clock per machine). The dataflow file is
written to a temporary directory and run with ``dora run`` (no daemon or coordinator to start: it runs
both in its own process). ``dora_ring_stats`` is importable; ``dora_available`` says whether it can run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack

WARMUP = 10
ROLES = ("sim", "filter", "planner")
SIZES = {"sim": 60, "filter": 400, "planner": 60}  # bytes of the message each member puts (msgpack)
TIMEOUT_S = 300.0


def message(role: str, n: int, ts: int) -> bytes:
    """``role``'s message of loop ``n`` sent at ``ts`` (monotonic ns), padded to about SIZES[role] bytes."""
    m = {"v": 1, "n": n, "ts": ts, "pad": b""}
    m["pad"] = b"\0" * max(0, SIZES[role] - len(msgpack.packb(m)))
    return msgpack.packb(m)


def sized_next(role: str, payload: bytes) -> tuple[dict, bytes]:
    """The message ``role`` takes, decoded, and the one it then puts (the loop count advanced by the sim)."""
    m = msgpack.unpackb(payload)
    return m, message(role, m["n"] + (role == "sim"), time.monotonic_ns())


def dora_available() -> str | None:
    """None when the ring can run, else the one line saying why not."""
    try:
        import dora  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError:
        return "dora-rs is not installed (pip install -e '.[bench]'): no dora-rs ring"
    if not (shutil.which("dora") or (Path(sys.executable).parent / "dora").exists()):
        return "the dora command is not on PATH (pip install dora-rs-cli==1.1.0): no dora-rs ring"
    return None


def _dora_bin() -> str:
    return shutil.which("dora") or str(Path(sys.executable).parent / "dora")


def member(role: str, loops: int, out: str) -> None:
    """Ring member ``role`` (inside ``dora run``): the sim starts and times the loop, the others pass it on."""
    import numpy as np
    import pyarrow as pa
    from dora import Node

    node = Node()

    def send(payload: bytes) -> None:
        node.send_output("out", pa.array(np.frombuffer(payload, dtype=np.uint8)))

    if role == "sim":
        send(message("sim", 0, time.monotonic_ns()))
    hops: list[int] = []
    t0 = 0.0
    for ev in node:
        if ev["type"] == "STOP":
            break
        if ev["type"] != "INPUT":
            continue
        m, nxt = sized_next(role, ev["value"].to_numpy().tobytes())
        if role == "sim":
            n = m["n"]
            if n >= WARMUP:
                hops.append(time.monotonic_ns() - m["ts"])
            if n == WARMUP:
                t0 = time.perf_counter()
            if n >= loops + WARMUP:
                el = time.perf_counter() - t0
                Path(out).write_text(json.dumps({"loops_per_s": loops / el, "hop_us": statistics.median(hops) / 1e3}))
                break  # the sim's exit closes the filter's input, whose exit closes the planner's
        send(nxt)


DATAFLOW = """nodes:
{nodes}"""
NODE = """  - id: {role}
    path: {script}
    args: --member {role} --loops {loops} --out {out}
    inputs:
      in: {prev}/out
    outputs: [out]
"""


def dora_ring_stats(loops: int = 5000) -> dict:
    """``loops_per_s`` and ``hop_us`` (p50 of the planner's put -> decoded in the sim) of one `dora run`."""
    with tempfile.TemporaryDirectory(prefix="lmsim-dora-") as d:
        out = Path(d) / "result.json"
        nodes = "".join(NODE.format(role=r, script=Path(__file__).resolve(), loops=loops, out=out,
                                    prev=ROLES[(i - 1) % 3]) for i, r in enumerate(ROLES))
        df = Path(d) / "ring.yml"
        df.write_text(DATAFLOW.format(nodes=nodes))
        # The members run with this interpreter (dora runs a .py path with the python on PATH).
        env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
        r = subprocess.run([_dora_bin(), "run", str(df)], capture_output=True, text=True, cwd=d, env=env,
                           timeout=TIMEOUT_S)
        if r.returncode != 0 or not out.exists():
            raise RuntimeError(f"dora run failed (exit {r.returncode}):\n{(r.stdout + r.stderr)[-2000:]}")
        return json.loads(out.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--member", choices=ROLES, default=None)
    ap.add_argument("--loops", type=int, default=5000)
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    if a.member is not None:
        member(a.member, a.loops, a.out)
        return 0
    if why := dora_available():
        print(why)
        return 0
    st = dora_ring_stats(a.loops)
    print(f"dora-rs ring, 3 Python nodes: {st['loops_per_s']:.0f} loops/s, hop (put -> decoded) p50 "
          f"{st['hop_us']:.0f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
