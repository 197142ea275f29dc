"""A goal run whose metrics would mean nothing is refused before it starts, and a headless goal run ends at
its last goal (or runs on when asked, with the two parts apart in summary.json)."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import pytest

from lmsim_zenoh.core.options import UsageError
from lmsim_zenoh.launch.headless import plan_run, run_inproc
from lmsim_zenoh.launch.launchfile import RunRequest

GOAL = RunRequest("goal_demo.toml", headless=True, steps=3000, seed=0, goal=((3.0, -7.0),))


@pytest.mark.parametrize("goal,why", [((300.0, -7.0), "is off the map"), ((-3.0, -6.0), "inside an obstacle"),
                                      ((-3.0, 1.2), "obstacle")])
def test_a_goal_off_the_map_or_in_an_obstacle_is_refused(tmp_path, goal, why):
    with pytest.raises(UsageError, match=why) as e:
        plan_run(replace(GOAL, goal=(goal,)), tmp_path)
    assert "building.png" in str(e.value)  # the map it was judged on


def test_a_headless_goal_run_without_goals_says_how_to_give_them(tmp_path):
    with pytest.raises(UsageError, match=r"--goal X Y .*plan_mode=auto.*--after-goals run"):
        plan_run(replace(GOAL, goal=()), tmp_path)
    assert plan_run(replace(GOAL, goal=(), headless=False), tmp_path).goals == 0  # live: goals come from lmsim goal
    assert plan_run(replace(GOAL, goal=(), after_goals="run"), tmp_path).goals == 0


def test_a_goal_for_a_planner_that_chooses_its_own_is_refused(tmp_path):
    with pytest.raises(UsageError, match=r"chooses its own goals \(auto mode\)"):
        plan_run(RunRequest("auto_demo.toml", headless=True, steps=10, goal=((3.0, -7.0),)), tmp_path)
    assert plan_run(RunRequest("auto_demo.toml", headless=True, steps=10), tmp_path).goals == 0


def test_the_cli_says_it_in_one_line_with_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--headless", "--config", "goal_demo.toml",
                        "--goal", "300", "-7", "--steps", "100", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "off the map" in r.stderr, r.stderr
    assert not (tmp_path / "o" / "summary.json").exists()


def test_a_headless_goal_run_ends_at_its_last_goal_or_runs_on_apart(tmp_path):
    stop = run_inproc(plan_run(GOAL, tmp_path / "stop"), png=False)
    end = stop["goals_done_step"]
    assert stop["goals_reached"] == stop["goals_given"] == 1 and 0 < end < 3000
    assert stop["steps"] == end and stop["filters"]["ekf_slam"]["steps"] == end
    assert "after_goals" not in stop["filters"]["ekf_slam"]
    assert len((tmp_path / "stop" / "truth.tum").read_text().splitlines()) == end

    on = run_inproc(plan_run(replace(GOAL, steps=end + 100, after_goals="run"), tmp_path / "on"), png=False)
    f, g = on["filters"]["ekf_slam"], stop["filters"]["ekf_slam"]
    assert on["steps"] == end + 100 and on["goals_done_step"] == end
    # The goal part is the same run as the one that stopped; the standing-still part is summed apart.
    assert f["steps"] == end and f["ate_rmse"] == g["ate_rmse"] and f["missing_steps"] == 0
    assert f["after_goals"]["steps"] == 100 and f["after_goals"]["ate_rmse"] > 0


@pytest.mark.parametrize("engine", ["inproc", "bus"])
def test_a_batch_row_with_a_goal_off_the_map_fails_with_the_reason(engine):
    from lmsim_zenoh.sweeps.engines import execute
    from lmsim_zenoh.sweeps.sweep import RunSpec

    res = execute(RunSpec("g", "goal_demo.toml", None, None, 0, 100, goal=((300.0, -7.0),)), engine)
    assert res.status == "failed" and "is off the map" in res.error and not res.files, res
