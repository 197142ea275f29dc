"""graph_slam's smoothed trajectory: filter/smoothed/<name> after the run's last step, scored by the recorder."""

from __future__ import annotations

import json

import numpy as np

from lmsim_zenoh.core.options import from_table
from lmsim_zenoh.runtime.node import LocalBus
from lmsim_zenoh.runtime.registry import definition
from lmsim_zenoh.tools.scoring import Recorder
from lmsim_zenoh.wire import protocol as P


def run_inproc(out, steps: int, filter_table: dict, expect: tuple[str, ...]) -> tuple[Recorder, list[str]]:
    """sim, filter and trajectory in one process; every message crosses the wire codec on its way to the recorder."""
    bus = LocalBus()
    rec = Recorder(out, steps, expect)
    keys: list[str] = []

    def tap(key: str, msg) -> None:
        keys.append(key)
        rec.on_message(key, P.decode(key, P.encode(msg)))

    bus.taps.append(tap)
    for command, table in (("sim", {"seed": 3, "noise": "high"}), ("filter", filter_table),
                           ("trajectory", {"steps": steps, "seed": 3, "fast": True})):
        d = definition(command)
        bus.add_node(d, from_table(d.options_type(table), table))
    bus.run()
    rec.write(out, steps, 3)
    return rec, keys


def test_smoothed_trajectory_is_published_once_at_the_last_step_and_scored(tmp_path):
    steps = 120
    rec, keys = run_inproc(tmp_path, steps, {"type": "graph_slam,naive", "steps": steps}, ("graph_slam",))
    assert keys.count(f"{P.FILTER_SMOOTHED}/graph_slam") == 1
    assert not any(k == f"{P.FILTER_SMOOTHED}/naive" for k in keys)  # naive does not smooth
    assert rec.smoothed_missing() == []
    summary = json.loads((tmp_path / "summary.json").read_text())
    g = summary["filters"]["graph_slam"]
    assert g["smoothed"] == "received" and g["smoothed_steps"] == steps
    assert "smoothed" not in summary["filters"]["naive"]
    lines = (tmp_path / "graph_slam_smoothed.tum").read_text().splitlines()
    assert len(lines) == steps
    sm = np.array([[float(v) for v in ln.split()] for ln in lines])
    truth = np.array([[float(v) for v in ln.split()] for ln in (tmp_path / "truth.tum").read_text().splitlines()])
    np.testing.assert_array_equal(sm[:, 0], truth[:, 0])  # same time stamps as the truth
    err = np.hypot(*(sm[:, 1:3] - truth[:, 1:3]).T)
    assert abs(float(np.sqrt(np.mean(err**2))) - g["smoothed_ate_rmse"]) < 1e-5  # TUM text has 6 decimals
    # The smoother uses all the data: never worse than the online estimate by much, here better.
    assert g["smoothed_ate_rmse"] < g["ate_rmse"]
    # The last smoothed pose is the batch solution at the last step: close to the online one.
    last = rec.smoothed["graph_slam"].poses[-1]
    assert np.hypot(*(last[:2] - rec.filters["graph_slam"].last.pose[:2])) < 0.05


def test_a_smoothed_trajectory_that_never_comes_is_missing_in_the_summary(tmp_path):
    steps = 40
    # Without --steps the filter does not know the run's last step, so it never sends one.
    rec, keys = run_inproc(tmp_path, steps, {"type": "graph_slam"}, ("graph_slam",))
    assert not any(k.startswith(P.FILTER_SMOOTHED) for k in keys)
    assert rec.smoothed_missing() == ["graph_slam"]
    g = json.loads((tmp_path / "summary.json").read_text())["filters"]["graph_slam"]
    assert g["smoothed"] == "missing" and g["smoothed_ate_rmse"] is None
    assert g["ate_rmse"] is not None  # the online states are scored as usual
    assert not (tmp_path / "graph_slam_smoothed.tum").exists()


def test_smoothed_of_another_run_is_ignored():
    rec = Recorder(None, 10, ("g",))
    rec.on_message(P.TRUTH_INIT, P.TruthInit(np.zeros(3), 0.05, run="aa"))
    rec.on_message(f"{P.FILTER_SMOOTHED}/g", P.FilterSmoothed(2, 0.1, "g", 1, np.zeros((2, 3)), run="bb"))
    assert rec.smoothed_missing() == ["g"]
    rec.on_message(f"{P.FILTER_SMOOTHED}/g", P.FilterSmoothed(2, 0.1, "g", 1, np.zeros((2, 3)), run="aa"))
    assert rec.smoothed_missing() == []
