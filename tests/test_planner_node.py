"""The planner as a process: closed loop through sim and filter, goals from the command line."""

from __future__ import annotations

import json
import subprocess
import sys

from conftest import wait_for


def test_goal_demo_reaches_a_goal_through_doorways(tmp_path):
    out = tmp_path / "goal"
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--config", "goal_demo.toml", "--headless",
                        "--goal", "3", "-7", "--steps", "700", "--seed", "1", "--out", str(out)],
                       capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["goals_reached"] == 1 and s["collisions"] == 0
    assert s["final_goal_dist"] <= 0.2
    assert s["steps"] == 700 and s["filters"]["ekf_slam"]["steps"] == 700


def test_lmsim_goal_is_accepted_or_rejected_with_a_reason(procs, router):
    common = ["--connect", router]
    procs.start("sim", *common, "--scenario", "scenarios/building.toml")
    procs.start("filter", *common, "--type", "ekf_slam")
    planner = procs.start("planner", *common, "--plan-mode", "goal")
    goal = lambda *xy: subprocess.run([sys.executable, "-m", "lmsim_zenoh", "goal", *xy, *common],  # noqa: E731
                                      capture_output=True, text=True, timeout=30)
    wait_for(lambda: "following filter/state/ekf_slam" in procs.log(planner) or "idle" in procs.log(planner), 20,
             "planner running")
    assert goal("50", "0").returncode == 0
    assert goal("-3", "1.2").returncode == 0  # on the corridor wall
    assert goal("3", "-7").returncode == 0
    wait_for(lambda: "goal reached" in procs.log(planner), 120, "the planner to reach the goal")
    log = procs.log(planner)
    assert "goal (50.00, 0.00) rejected: goal (50.00, 0.00) is off the map" in log
    assert "goal (-3.00, 1.20) rejected: goal (-3.00, 1.20) is inside an obstacle" in log
    assert planner.poll() is None


def test_lmsim_goal_without_planner_fails_clearly(router):
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "goal", "1", "2", "--connect", router, "--timeout",
                        "1"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "no planner is listening" in r.stderr
