"""Issue 25 item 3: the locked-down demo, one user per role (configs/zenoh/router-roles.json5). Every forgery
of the issue is put during a real run from a client of each role that may not send it: the router delivers
none of them (a spy client on ``**`` counts what reaches it), and the run is bit-identical to a clean one.
A positive control per attack (the owning role sending the same payload under a ``probe/`` prefix, which
its rule also covers, but no node listens to) shows the spy would have seen a delivered forgery.

Run with ``-s`` for the table of attack x role -> delivered."""

from __future__ import annotations

import json
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import msgpack
import pytest
from conftest import ROOT, wait_for, wait_port
from test_faults import Demo

SEED, STEPS, AT = 4, 12000, 300
ROLES = ("sim", "trajectory", "world", "filters", "ukf_slam", "planner", "operator", "recorder", "viewer", "observer")
LOCKED = ("--zenoh-config", "configs/zenoh/router-roles.json5",
          "--node-zenoh-config", "configs/zenoh/roles/{process}.json5")


def role_session(endpoint: str, user: str):
    """A client session as ``user`` (the password the shipped role file has)."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": f"change-me-{user}"}))
    return zenoh.open(c)


@dataclass(frozen=True)
class Attack:
    name: str
    owners: tuple[str, ...]  # the roles whose rule allows it (they are not attackers; they run the control)
    key: str  # a put's key, or "token" / "query" (a node token, a history query flood)


ATTACKS = (
    Attack("sim/cmd for the next 60 steps", ("trajectory", "world"), "sim/cmd"),
    Attack("sim/meas inside the window", ("sim", "world"), "sim/meas"),
    Attack("sim/truth/pose", ("sim", "world"), "sim/truth/pose"),
    Attack("sim/truth/landmarks", ("sim", "world"), "sim/truth/landmarks"),
    Attack("filter/state/ekf_slam ahead", ("filters",), "filter/state/ekf_slam"),
    Attack("filter/state/naive", ("filters",), "filter/state/naive"),
    Attack("filter/smoothed/ekf_slam", ("filters",), "filter/smoothed/ekf_slam"),
    Attack("plan/goal", ("operator",), "plan/goal"),
    Attack("plan/goal_ack 'taken'", ("planner",), "plan/goal_ack"),
    Attack("plan/path", ("planner",), "plan/path"),
    Attack("a node token 'sim' on evilhost", ("sim", "world"), "token"),
    Attack("200 history/sim/meas queries", ("sim", "trajectory", "world", "filters", "ukf_slam", "planner",
                                            "recorder"), "query"),
)


def forgeries(key: str, seen: dict[str, dict], marker: int) -> list[bytes]:
    """Well-formed payloads for ``key``, made from what the run published (its run id, its steps), each made
    unique by ``marker`` so the spy can tell them apart."""
    meas, state = seen["sim/meas"], seen["filter/state/ekf_slam"]
    k, run = meas["step"], meas.get("run")
    t = meas["t"] + marker * 1e-9
    if key == "sim/cmd":
        return [msgpack.packb({"v": 1, "fwd": 0.5, "ang": 0.3 + marker * 1e-9, "step": k + i, "run": run})
                for i in range(2, 62)]
    if key == "sim/meas":
        return [msgpack.packb({**meas, "step": k + i, "t": t + i}) for i in range(1, 21)]
    if key == "sim/truth/pose":
        return [msgpack.packb({"v": 1, "step": k + i, "t": t + i, "pose": [9.0, 9.0, 0.0], "run": run})
                for i in range(1, 21)]
    if key == "sim/truth/landmarks":
        return [msgpack.packb({"v": 1, "ids": [0], "xy": [[marker * 1e-6, 1.0]]})]
    if key.startswith("filter/state/"):
        name = key.rsplit("/", 1)[1]
        return [msgpack.packb({**state, "filter": name, "step": state["step"] + 20 + i, "t": t + 20 + i})
                for i in range(20)]
    if key == "filter/smoothed/ekf_slam":
        return [msgpack.packb({"v": 1, "step": k, "t": t, "filter": "ekf_slam", "first_step": 1,
                               "poses": [[9.0, 9.0, 0.0]] * 3, "run": run})]
    if key == "plan/goal":
        return [msgpack.packb({"v": 1, "x": 1.0 + i, "y": marker * 1e-6, "token": f"f-{marker}-{i}"})
                for i in range(20)]
    if key == "plan/goal_ack":
        return [msgpack.packb({"v": 1, "x": 50.0, "y": 50.0 + marker * 1e-6, "accepted": True, "reason": "taken",
                               "token": f"t-{marker}", "planner": "evil"})]
    if key == "plan/path":
        return [msgpack.packb({"v": 1, "step": k, "t": t, "path": [[0.0, 0.0], [1.0, marker * 1e-6]]})]
    raise AssertionError(key)


class Spy:
    """A recorder-role client on ``**``: every payload that reaches it, by key, and the run's newest
    payloads of the keys the forgeries are made from."""

    def __init__(self, endpoint: str) -> None:
        self.session = role_session(endpoint, "recorder")
        self.lock = threading.Lock()
        self.got: set[tuple[str, bytes]] = set()
        self.seen: dict[str, dict] = {}
        self.ready = threading.Event()

        def cb(sample) -> None:
            key, raw = str(sample.key_expr), sample.payload.to_bytes()
            with self.lock:
                self.got.add((key, raw))
                if key in ("sim/meas", "filter/state/ekf_slam"):
                    d = msgpack.unpackb(raw)
                    if d["step"] > self.seen.get(key, {}).get("step", -1):
                        self.seen[key] = d
                if len(self.seen) == 2 and self.seen["sim/meas"]["step"] >= AT:
                    self.ready.set()

        self.sub = self.session.declare_subscriber("**", cb)
        self.alive: set[str] = set()  # every node token seen while the run was on

        def on_token(sample) -> None:
            with self.lock:
                self.alive.add(str(sample.key_expr))

        self.tokens = self.session.liveliness().declare_subscriber("**", on_token, history=True)

    def delivered(self, key: str, payloads: list[bytes]) -> int:
        with self.lock:
            return sum((key, p) in self.got for p in payloads)

    def close(self) -> None:
        self.tokens.undeclare()
        self.sub.undeclare()
        self.session.close()


def attack(sessions: dict, spy: Spy, keep: list) -> dict[tuple[str, str], tuple[int, int]]:
    """Every attack from every role that may not make it, and its control from an owner under ``probe/``:
    (attack, role) -> (sent, replies or -1); what reached the spy is counted once the run is over."""
    import zenoh

    seen = {k: dict(v) for k, v in spy.seen.items()}
    sent: dict[tuple[str, str], tuple[int, int]] = {}
    queries: list = []
    for ai, a in enumerate(ATTACKS):
        for ri, role in enumerate(ROLES):
            control = role == a.owners[0]
            if role in a.owners and not control:
                continue
            s, prefix = sessions[role], "probe/" if control else ""
            if a.key == "token":
                keep.append(s.liveliness().declare_token(f"{prefix}lmsim/nodes/sim/evilhost-{role}/1"))
                sent[a.name, role] = (1, -1)
            elif a.key == "query":  # all at once: a refused query gets no answer, only its timeout
                q = msgpack.packb({"v": 1, "from": 1, "to": AT})
                asked = [s.get("history/sim/meas", payload=q, timeout=3) for _ in range(1 if control else 200)]
                queries.append((a.name, role, asked))
            else:
                payloads = forgeries(a.key, seen, 1000 * ai + ri)
                for p in payloads:
                    s.put(prefix + a.key, p, congestion_control=zenoh.CongestionControl.BLOCK)
                sent[a.name, role] = (len(payloads), -1)
                keep.append((prefix + a.key, payloads))
    for name, role, asked in queries:
        sent[name, role] = (len(asked), sum(1 for replies in asked for r in replies if r.ok))
    return sent


def tally(spy: Spy, sent: dict, keep: list) -> dict[tuple[str, str], tuple[int, int]]:
    """(attack, role) -> (sent, delivered): what reached the spy, the replies a query got, the tokens seen."""
    with spy.lock:
        tokens = set(spy.alive)
    puts = dict(x for x in keep if isinstance(x, tuple))
    table = {}
    for (name, role), (n, replies) in sent.items():
        a = next(a for a in ATTACKS if a.name == name)
        prefix = "probe/" if role == a.owners[0] else ""
        if a.key == "token":
            got = sum(f"{prefix}lmsim/nodes/sim/evilhost-{role}/1" in t for t in tokens)
        elif a.key == "query":
            got = replies
        else:
            got = spy.delivered(prefix + a.key, puts[prefix + a.key])
        table[name, role] = (n, got)
    return table


def print_table(table: dict, fired_at: int) -> None:
    print(f"\nforgeries put by step {fired_at} of {STEPS}; attack x role -> delivered/sent "
          "(* = the owner's control under probe/, must arrive)")
    print(f"{'attack':34}" + "".join(f"{r[:9]:>10}" for r in ROLES))
    for a in ATTACKS:
        print(f"{a.name:34}" + "".join(
            f"{'':>10}" if (a.name, r) not in table else
            f"{table[a.name, r][1]}/{table[a.name, r][0]}{'*' if r == a.owners[0] else ''}".rjust(10)
            for r in ROLES))


@pytest.fixture
def zdir(tmp_path: Path) -> Path:
    shutil.copytree(ROOT / "configs" / "zenoh", tmp_path / "configs" / "zenoh", ignore=shutil.ignore_patterns("certs"))
    return tmp_path


def test_every_forgery_from_every_other_role_is_refused_at_the_router(zdir):
    clean = Demo(zdir, "clean", "--steps", str(STEPS), "--seed", str(SEED), *LOCKED)
    try:
        assert clean.wait(240) == 0, clean.text()[-3000:]
    finally:
        clean.kill()
    d = Demo(zdir, "attacked", "--steps", str(STEPS), "--seed", str(SEED), *LOCKED)
    sessions: dict = {}
    keep: list = []
    spy = None
    try:
        wait_port(d.port, 60)
        ep = f"tcp/127.0.0.1:{d.port}"
        spy = Spy(ep)
        sessions = {r: role_session(ep, r) for r in ROLES}
        assert spy.ready.wait(120), "the run did not reach the step " + d.text()[-2000:]
        sent = attack(sessions, spy, keep)
        fired_at = spy.seen["sim/meas"]["step"]
        assert d.wait(240) == 0, d.text()[-3000:]
        # The run's last step reached the spy, long after every forgery was put: what would arrive has.
        wait_for(lambda: spy.seen["sim/meas"]["step"] == STEPS, 30, "the spy to see the last step")
        table = tally(spy, sent, keep)
        print_table(table, fired_at)
    finally:
        for s in sessions.values():
            s.close()
        if spy is not None:
            spy.close()
        d.kill()
    for (name, role), (n, got) in table.items():
        a = next(a for a in ATTACKS if a.name == name)
        if role == a.owners[0]:
            assert got > 0, f"control {name} from {role} never arrived: the spy cannot see deliveries"
        else:
            assert got == 0, f"{name} from {role}: {got} of {n} delivered"
    assert fired_at < STEPS, "the run was over before the forgeries were put"
    for n in ("truth", "ekf_slam", "naive"):
        assert (d.out / f"{n}.tum").read_bytes() == (clean.out / f"{n}.tum").read_bytes(), n
    s = d.summary()
    assert not s.get("ignored_states") and not s["filters"]["ekf_slam"].get("conflicting_states"), s
