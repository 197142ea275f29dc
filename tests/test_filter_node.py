"""The filter node's step ordering: in order, early steps held briefly, gaps logged, never mis-paired."""

from __future__ import annotations

import numpy as np
import pytest

from lmsim_zenoh import protocol as P
from nodes.filter import REORDER_WAIT_S, FilterOptions, FilterRunner


def _args() -> FilterOptions:
    return FilterOptions(type="naive")


def _meas(step: int, fwd: float = 0.1) -> P.Meas:
    return P.Meas(step, step * 0.05, (fwd, 0.0), np.zeros(0, int), np.zeros(0), np.zeros(0))


def test_steps_in_order_gap_logged_stale_dropped():
    r = FilterRunner(_args(), P.TruthInit(np.zeros(3), 0.05))
    gaps: list[str] = []
    for k in (2, 1, 4, 5):  # 2 arrives before 1; 3 never arrives
        assert r.add_meas(_meas(k)) is None
    assert [m.step for m in r.ready(0.0, gaps.append)] == [1, 2]
    assert r.ready(REORDER_WAIT_S / 2, gaps.append) == []  # 4 and 5 wait for 3
    assert [m.step for m in r.ready(REORDER_WAIT_S * 2, gaps.append)] == [4, 5]
    assert r.gaps == 1 and len(gaps) == 1 and "expected step 3" in gaps[0] and "1 step(s) missing" in gaps[0]
    assert "already processed" in r.add_meas(_meas(4))  # a duplicate is dropped with a reason
    assert r.next_step == 6


def test_each_step_is_predicted_with_its_own_command():
    r = FilterRunner(_args(), P.TruthInit(np.zeros(3), 0.05))
    for k, fwd in ((1, 0.1), (2, 0.05), (3, 0.02)):
        r.add_meas(_meas(k, fwd))
    for m in r.ready(0.0, lambda s: None):
        r.process(m)
    (_, st), = r.states(3, 0.15)
    assert st.pose[0] == pytest.approx(0.17, abs=1e-12)
