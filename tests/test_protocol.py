"""Wire protocol: round trips, schemas, and rejection of malformed payloads."""

from __future__ import annotations

import json
import math

import jsonschema
import msgpack
import numpy as np
import pytest
from conftest import SCHEMAS, schema_for
from hypothesis import given, settings
from hypothesis import strategies as st

from lmsim_zenoh.core.config import NoiseProfile
from lmsim_zenoh.core.motion import Constraints
from lmsim_zenoh.core.sensing import SensorLimits
from lmsim_zenoh.wire import protocol as P


def samples() -> list[tuple[str, object]]:
    lms = P.TruthLandmarks(np.arange(3), np.array([[0.0, 1.0], [2.0, -3.5], [4.0, 4.0]]))
    return [
        (P.CMD, P.Cmd(0.1, -0.02)),
        (P.CMD, P.Cmd(0.1, -0.02, step=4)),
        (P.MEAS, P.Meas(4, 0.2, (0.1, 0.0), np.array([1, 2]), np.array([1.0, 2.5]), np.array([0.3, -1.2]))),
        (P.MEAS, P.Meas(5, 0.25, (0.1, 0.0), np.zeros(0, int), np.zeros(0), np.zeros(0))),
        (P.TRUTH_POSE, P.TruthPose(4, 0.2, np.array([1.0, 2.0, -3.0]))),
        (P.TRUTH_POSE, P.TruthPose(4, 0.2, np.array([1.0, 2.0, -3.0]), collisions=2)),
        (P.TRUTH_LANDMARKS, lms),
        (P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05)),
        (P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, NoiseProfile(0.01, 0.001, 0.01, 0.01), Constraints(0.1, 0.05),
                                   SensorLimits(3.0, -1.5, 1.5), True, 10.0)),
        ("filter/state/ekf_slam", P.FilterState(3, 0.15, "ekf_slam", np.array([0.0, 1.0, 0.5]), np.eye(3) * 0.01,
                                                np.array([4, 9]), np.array([[1.0, 2.0], [3.0, 4.0]]),
                                                np.stack([np.eye(2) * 0.1] * 2))),
        ("filter/state/x", P.FilterState(0, 0.0, "x", np.zeros(3), np.zeros((3, 3)), np.zeros(0, int),
                                         np.zeros((0, 2)), np.zeros((0, 2, 2)), id_source="filter")),
        ("filter/smoothed/graph_slam", P.FilterSmoothed(3, 0.15, "graph_slam", 1, np.array(
            [[0.1, 0.0, 0.0], [0.2, 0.01, 0.05], [0.3, 0.02, -3.1]]))),
        ("filter/smoothed/g", P.FilterSmoothed(5, 0.25, "g", 5, np.array([[1.0, 2.0, 0.5]]), lost=True)),
        (P.GRID, P.Grid(3, 2, 0.5, (-0.5, -0.75), np.eye(3, 2, dtype=bool), np.ones((3, 2), bool), b"\x89PNG")),
        (P.PLAN_GOAL, P.PlanGoal(3.0, -2.0)),
        (P.PLAN_GOAL, P.PlanGoal(3.0, -2.0, id=2, token="5e1f09aa-2")),
        (P.PLAN_GOAL_ACK, P.PlanGoalAck(3.0, -2.0, True, "queued", 2, "5e1f09aa-2")),
        (P.PLAN_GOAL_ACK, P.PlanGoalAck(50.0, 0.0, False, "goal (50.00, 0.00) is off the map (+-10 m)")),
        (P.PLAN_PATH, P.PlanPath(7, 0.35, np.array([[0.0, 0.0], [1.0, 1.0]]), (1.0, 1.0), "goal")),
    ]


def wire_json(payload: bytes) -> dict:
    return P.to_json_compatible(msgpack.unpackb(payload, raw=False))


def test_one_schema_per_key():
    names = {p.name for p in SCHEMAS.glob("*.json")}
    assert names == {spec.schema for spec in P.KEYS.values()}
    for p in SCHEMAS.glob("*.json"):
        jsonschema.Draft202012Validator.check_schema(json.loads(p.read_text()))


@pytest.mark.parametrize("spec", P.KEYS.values(), ids=lambda s: s.key)
def test_schema_states_what_the_keys_table_states(spec):
    """Each KEYS entry has its schema file, and the schema's x- properties say what the entry says: its key
    (``/<name>`` after a per-filter one) and whether it is latched. A schema has no x- property the table
    does not state (one would be a second source of a fact, or an unchecked one)."""
    path = SCHEMAS / spec.schema
    assert path.is_file(), f"{spec.key}: no schema file {spec.schema}"
    schema = json.loads(path.read_text())
    assert schema["x-key"] == (f"{spec.key}/<name>" if spec.key in P.PER_FILTER else spec.key)
    assert schema["x-latched"] is spec.latched
    assert P.is_latched(spec.key) is spec.latched and (spec.key in P.LATCHED) is spec.latched
    assert {k for k in schema if k.startswith("x-")} == {"x-key", "x-latched"}


@pytest.mark.parametrize("key,msg", samples(), ids=lambda x: x if isinstance(x, str) else "")
def test_round_trip_and_schema(key, msg):
    payload = P.encode(msg)
    jsonschema.validate(wire_json(payload), schema_for(key))
    back = P.decode(key, payload)
    assert P.encode(back) == payload


BAD = [
    b"", b"\xc1", b"\x00\x01\x02", msgpack.packb([1, 2, 3]), msgpack.packb({"v": 2, "fwd": 0.1, "ang": 0}),
    msgpack.packb({"fwd": 0.1, "ang": 0.0}),
]


@pytest.mark.parametrize("key", list(P.CODECS))
@pytest.mark.parametrize("payload", BAD)
def test_garbage_is_rejected_on_every_key(key, payload):
    with pytest.raises(P.DecodeError):
        P.decode(key + "/a" if key in P.PER_FILTER else key, payload)


def _mutate(key: str, msg, field: str, value) -> bytes:
    d = msg.to_wire()
    d[field] = value
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize("key,msg", samples(), ids=lambda x: x if isinstance(x, str) else "")
def test_wrong_types_nan_and_huge_arrays_are_rejected(key, msg):
    d = msg.to_wire()
    for field, value in d.items():
        if field == "v":
            continue
        bads = [None, "x", {"a": 1}, True]
        if isinstance(value, float):
            bads += [math.nan, math.inf, [1.0]]
        if isinstance(value, list):
            bads += [[math.nan] * max(1, len(value)), list(range(P.MAX_ITEMS + 1)), value + [value[0]] if value else
                     [[1.0, math.nan]]]
        for b in bads:
            payload = _mutate(key, msg, field, b)
            try:
                P.decode(key, payload)
            except P.DecodeError:
                continue
            # The only acceptable success: an optional field that accepts this value by its schema.
            jsonschema.validate(wire_json(payload), schema_for(key))


def test_length_mismatch_reason_is_clear():
    d = samples()[2][1].to_wire()
    d["ranges"] = [1.0]
    with pytest.raises(P.DecodeError, match="length mismatch"):
        P.decode(P.MEAS, msgpack.packb(d))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_raise_anything_but_decode_error(data):
    for key in ("sim/cmd", "sim/meas", "sim/truth/pose", "filter/state/a", "sim/grid", "plan/goal"):
        try:
            P.decode(key, data)
        except P.DecodeError:
            pass


def test_namespaced():
    assert P.namespaced("", "sim/cmd") == "sim/cmd"
    assert P.namespaced("lab/a/", "sim/cmd") == "lab/a/sim/cmd"


_ELEMENTS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-3, 2**54), st.booleans(),
                      st.none(), st.text(max_size=2), st.lists(st.floats(), max_size=2))


@settings(max_examples=400, deadline=None)
@given(cmd=st.lists(_ELEMENTS, max_size=3), ids=st.lists(st.one_of(st.integers(-3, 2**54), _ELEMENTS), max_size=4),
       ranges=st.lists(st.one_of(st.floats(-1, 50), _ELEMENTS), max_size=4),
       bearings=st.lists(st.one_of(st.floats(-4, 4), _ELEMENTS), max_size=4))
def test_meas_fast_path_accepts_and_rejects_as_the_field_by_field_checks(cmd, ids, ranges, bearings):
    """Meas.from_wire checks a usual payload in one pass and hands anything else to the field-by-field
    checks: on every payload, valid or not, both give the same message or both reject it."""
    d = {"v": 1, "step": 3, "t": 0.15, "cmd": cmd, "ids": ids, "ranges": ranges, "bearings": bearings}
    n = min(len(ranges), len(bearings))
    fixed = {**d, "cmd": [0.1, 0.0], "ids": list(range(n)), "ranges": ranges[:n], "bearings": bearings[:n]}
    for trial in (d, {**d, "cmd": [0.1, 0.0]}, fixed):
        try:
            want = P.Meas._checked(trial)
        except (P.DecodeError, TypeError, ValueError, OverflowError):
            want = None
        try:
            got = P.Meas.from_wire(trial)
        except (P.DecodeError, TypeError, ValueError, OverflowError):
            got = None
        assert (got is None) == (want is None), trial
        if got is not None:
            assert got.cmd == want.cmd and got.step == want.step and got.run == want.run
            for a, b in ((got.ids, want.ids), (got.ranges, want.ranges), (got.bearings, want.bearings)):
                assert a.dtype == b.dtype and np.array_equal(a, b)


@pytest.mark.parametrize("token", ["", "a b", "x" * 65, 7, "ü", "a/b", "*"])
def test_a_goal_token_is_one_short_key_chunk(token):
    for key, extra in ((P.PLAN_GOAL, {}), (P.PLAN_GOAL_ACK, {"accepted": True, "reason": "accepted"})):
        with pytest.raises(P.DecodeError, match="token"):
            P.decode(key, msgpack.packb({"v": 1, "x": 1.0, "y": 2.0, "token": token, **extra}))


def test_a_goal_answer_needs_a_boolean_and_a_short_reason():
    base = {"v": 1, "x": 1.0, "y": 2.0}
    for bad, match in (({"accepted": 1, "reason": "accepted"}, "accepted"), ({"accepted": True}, "reason"),
                       ({"accepted": True, "reason": "r" * 301}, "reason")):
        with pytest.raises(P.DecodeError, match=match):
            P.decode(P.PLAN_GOAL_ACK, msgpack.packb({**base, **bad}))
