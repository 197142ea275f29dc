"""The contract every registered filter keeps, checked for each kind in the registry (a new filter
gets these tests without edits): declared options, estimate shapes, SPD covariance, a state payload
that validates against the schema, empty and malformed readings."""

from __future__ import annotations

import dataclasses
import inspect
import re
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from conftest import ROOT, schema_for
from filter_sim import run_filter, simulate

from lmsim_zenoh.core.options import specs
from lmsim_zenoh.filters import FILTERS, Filter, make_filter, noise_covariances
from lmsim_zenoh.filters.registry import BUILTIN
from lmsim_zenoh.nodes.filter import FilterOptions, options_for
from lmsim_zenoh.wire import protocol as P

KINDS = sorted(FILTERS)
V, W = noise_covariances(P.NoiseProfile())


@pytest.fixture(scope="module")
def run():
    return simulate(seed=3, steps=150)


def _make(kind: str, run) -> Filter:
    f = make_filter(kind, run.poses[0], V, W)
    if f.needs_truth_landmarks:
        f.set_true_landmarks(run.world.ids, run.world.xy)
    return f


@pytest.mark.parametrize("kind", KINDS)
def test_declared_options_are_the_constructor_keywords(kind):
    """Every option is a keyword of the constructor whose default is the one in ``Options``: a built-in kind
    declares none of them itself (their one default is in ``Options``); a plug-in that does must agree."""
    cls = FILTERS[kind]
    assert issubclass(cls, Filter) and cls.name == kind
    params = inspect.signature(cls.__init__).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    for s in specs(cls.Options):
        assert s.help, f"{kind}.{s.name} has no help"
        if cls in BUILTIN:
            assert s.name not in params, f"{kind}.__init__ has a second default for {s.name}"
        if s.name in params:
            assert params[s.name].default == s.default, s.name
        else:
            assert takes_any, f"{kind}.__init__ does not take {s.name}"
    if cls in BUILTIN:
        assert make_filter(kind, np.zeros(3), V, W).options == cls.Options()  # every field its Options default
    # The filter node exposes exactly these options for this kind.
    node_opts = {f.name for f in dataclasses.fields(options_for(["--type", kind]))}
    base = {f.name for f in dataclasses.fields(FilterOptions)}
    assert node_opts - base == {s.name for s in specs(cls.Options)}


@pytest.mark.parametrize("cls", BUILTIN, ids=lambda c: c.name)
def test_a_builtin_takes_its_options_as_an_instance_or_as_keywords(cls):
    """``cls(pose, V, W, options, **given)``: the instance's fields, replaced by the keywords given."""
    other = {s.name: _another_value(s) for s in specs(cls.Options)}
    assert cls(np.zeros(3), V, W, **other).options == cls.Options(**other)
    assert cls(np.zeros(3), V, W, cls.Options(**other)).options == cls.Options(**other)
    for s in specs(cls.Options):  # a keyword replaces that field of the instance, and only that one
        given = cls(np.zeros(3), V, W, cls.Options(**other), **{s.name: s.default}).options
        assert given == dataclasses.replace(cls.Options(**other), **{s.name: s.default}), s.name
    with pytest.raises(TypeError, match="no option"):
        cls(np.zeros(3), V, W, no_such_option=1)
    wrong = next(c for c in BUILTIN if c.Options is not cls.Options)
    with pytest.raises(TypeError):
        cls(np.zeros(3), V, W, wrong.Options())


def _another_value(s):
    """A valid value of option ``s`` other than its default."""
    if s.choices:
        return next(c for c in s.choices if c != s.default)
    if s.default is None:
        return 50.0
    return s.default * 2 if s.type is not bool else not s.default


def test_an_option_shared_by_kinds_has_one_type():
    seen: dict[str, type] = {}
    for kind in KINDS:
        for s in specs(FILTERS[kind].Options):
            assert seen.setdefault(s.name, s.type) is s.type, (kind, s.name)


@pytest.mark.parametrize("kind", KINDS)
def test_estimate_shapes_spd_and_schema(kind, run):
    f = _make(kind, run)
    res = run_filter(f, run)
    est = res.final
    n = len(est.ids)
    assert est.pose.shape == (3,) and est.pose_cov.shape == (3, 3)
    assert est.landmarks.shape == (n, 2) and est.landmark_cov.shape == (n, 2, 2)
    assert est.ids.dtype == np.int64 and len(set(est.ids.tolist())) == n
    assert np.all(np.isfinite(est.pose)) and np.all(np.isfinite(est.pose_cov))
    assert np.allclose(est.pose_cov, est.pose_cov.T)
    assert np.linalg.eigvalsh(est.pose_cov).min() >= -1e-12
    for c in est.landmark_cov:
        assert np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() > 0
    assert np.nanmedian(res.pos_err) < 1.0  # on the true path's scale, not lost
    payload = P.encode(est.to_filter_state(150, 7.5, kind))
    jsonschema.validate(P.to_json_compatible(msgpack.unpackb(payload, raw=False)), schema_for(f"filter/state/{kind}"))
    assert P.encode(P.decode(f"filter/state/{kind}", payload)) == payload


@pytest.mark.parametrize("kind", KINDS)
def test_an_empty_update_is_a_no_op(kind, run):
    empty = (np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    f, g = _make(kind, run), _make(kind, run)
    for _ in range(5):
        for h in (f, g):
            h.predict(0.1, 0.01)
            h.update(*empty)
        g.update(*empty)  # a second empty update in the same step
    a, b = f.estimate(), g.estimate()
    assert np.allclose(a.pose, b.pose, rtol=0, atol=1e-12) and np.allclose(a.pose_cov, b.pose_cov, rtol=1e-9, atol=0)


@pytest.mark.parametrize("kind", KINDS)
def test_malformed_readings_raise_and_leave_the_state(kind, run):
    f = _make(kind, run)
    f.predict(0.1, 0.0)
    before = f.estimate()
    with pytest.raises(ValueError):
        f.update(np.array([1, 2]), np.array([1.0]), np.array([0.1, 0.2]))  # lengths differ
    after = f.estimate()
    assert np.array_equal(before.pose, after.pose) and np.array_equal(before.pose_cov, after.pose_cov)


def test_docs_list_the_registered_kinds():
    """README's and docs/filters.md's filter tables name exactly the built-in kinds (a plug-in's are its own)."""
    from lmsim_zenoh.filters.registry import BUILTIN

    for doc in (ROOT / "README.md", ROOT / "docs" / "filters.md"):
        rows = re.findall(r"^\| `([a-z_]+)` +\|", Path(doc).read_text(), flags=re.M)
        assert sorted(rows) == sorted(cls.name for cls in BUILTIN), doc


# Commands the simulator clips to (0, 0): a stop. The vehicle stands still, without process noise
# (lmsim_zenoh.core.motion.is_stop), and sim/meas carries the clipped command, so a filter sees (0.0, 0.0).
STOPS = [(0.0, 0.0), (-0.05, 0.0), (-1.0, -0.0), (0.0, -0.0)]


@pytest.mark.parametrize("kind", KINDS)
def test_a_stop_is_not_predicted(kind, run):
    """The stop rule: predict on a command that clips to (0, 0) leaves the estimate as it was, mean and
    covariance (no motion, no added uncertainty, no new pose), however many stops come in a row."""
    from lmsim_zenoh.core import motion

    f = _make(kind, run)
    for k in range(60):  # part of the run first: a pose covariance that is not zero, landmarks in the state
        f.predict(float(run.cmds[k, 0]), float(run.cmds[k, 1]))
        if f.needs_truth_pose:
            f.set_true_pose(run.poses[k + 1])
        f.update(*run.meas[k])
    before = f.estimate()
    assert np.array_equal(before.pose_cov, f.estimate().pose_cov)  # estimate() itself changes nothing
    limits = motion.Constraints()
    for raw in STOPS:
        fwd, ang = limits.clip(*raw)
        assert motion.is_stop(fwd, ang), raw
        f.predict(fwd, ang)
        after = f.estimate()
        for field in ("pose", "pose_cov", "ids", "landmarks", "landmark_cov"):
            assert np.array_equal(getattr(before, field), getattr(after, field)), (kind, raw, field)
