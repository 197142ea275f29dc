"""The planner as a process: closed loop through sim and filter, goals from the command line."""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for

from lmsim_zenoh.core.config import ConfigError
from lmsim_zenoh.core.options import from_table
from lmsim_zenoh.runtime.journal import PlannerJournal
from lmsim_zenoh.runtime.node import LocalBus, Port, host_chunk
from lmsim_zenoh.runtime.registry import definition
from lmsim_zenoh.wire import protocol as P


def test_goal_demo_reaches_a_goal_through_doorways(tmp_path):
    out = tmp_path / "goal"
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "demo", "--config", "goal_demo.toml", "--headless",
                        "--goal", "3", "-7", "--steps", "700", "--seed", "1", "--out", str(out)],
                       capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["goals_reached"] == 1 and s["collisions"] == 0
    assert s["final_goal_dist"] <= 0.2
    # The run ends at the step the planner reached its (last) goal: no standing-still steps in the averages.
    assert s["goals_done_step"] == s["steps"] < 700 and s["filters"]["ekf_slam"]["steps"] == s["steps"]


def test_lmsim_goal_is_accepted_or_rejected_with_a_reason(procs, router):
    common = ["--connect", router]
    procs.start("sim", *common, "--scenario", "scenarios/building.toml")
    procs.start("filter", *common, "--type", "ekf_slam")
    planner = procs.start("planner", *common, "--plan-mode", "goal")
    goal = lambda *xy: subprocess.run([sys.executable, "-m", "lmsim_zenoh", "goal", *xy, *common],  # noqa: E731
                                      capture_output=True, text=True, timeout=30)
    wait_for(lambda: "following filter/state/ekf_slam" in procs.log(planner) or "idle" in procs.log(planner), 20,
             "planner running")
    off, wall, ok = goal("50", "0"), goal("-3", "1.2"), goal("3", "-7")  # -3, 1.2: on the corridor wall
    errors = lambda r: [ln.split("lmsim.goal: ", 1)[1] for ln in r.stderr.splitlines() if " ERROR " in ln]  # noqa: E731
    assert off.returncode == 1 and errors(off) == [
        "the planner rejected the goal: goal (50.00, 0.00) is off the map (+-10 m)"], off.stderr
    assert wall.returncode == 1 and errors(wall) == [
        "the planner rejected the goal: goal (-3.00, 1.20) is inside an obstacle"], wall.stderr
    assert ok.returncode == 0 and "the planner took goal (3.00, -7.00): accepted" in ok.stderr, ok.stderr
    wait_for(lambda: "goal reached" in procs.log(planner), 120, "the planner to reach the goal")
    log = procs.log(planner)
    assert "goal (50.00, 0.00) rejected: goal (50.00, 0.00) is off the map" in log
    assert "goal (-3.00, 1.20) rejected: goal (-3.00, 1.20) is inside an obstacle" in log
    assert planner.poll() is None


def test_lmsim_goal_heard_only_by_a_recorder_says_no_planner_answered(procs, router):
    """Something listens on plan/goal, but not a planner: the goal is not reported as delivered."""
    procs.start("echo", "plan/goal", "--connect", router)
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "goal", "1", "2", "--connect", router, "--timeout",
                        "3"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1, r.stderr
    assert [ln for ln in r.stderr.splitlines() if " ERROR " in ln][0].endswith(
        "goal (1.00, 2.00): no planner answered on plan/goal_ack within 3 s (what listens on plan/goal is not a "
        "planner, or one that does not answer)"), r.stderr


def test_lmsim_goal_without_planner_fails_clearly(router):
    r = subprocess.run([sys.executable, "-m", "lmsim_zenoh", "goal", "1", "2", "--connect", router, "--timeout",
                        "1"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "no planner is listening" in r.stderr


class GoalAt:
    """Sends ``goal`` on plan/goal once the command of ``step`` went out (a user's goal during the run)."""

    finished, exit_code = False, 0

    def __init__(self, step: int, goal: tuple[float, float]) -> None:
        self.step, self.goal = step, goal

    def start(self, ctx, now):
        return []

    def handle(self, key, msg, now):
        return [(P.PLAN_GOAL, P.PlanGoal(*self.goal, token="user-1"))] if msg.step == self.step else []

    def tick(self, now):
        return []

    def deadline(self):
        return math.inf


def closed_loop(tmp: Path, steps: int, stop_at: int | None = None) -> list[str]:
    """sim, ekf_slam and a goal planner (each with its journal in ``tmp``) by direct calls, a second goal sent
    at step 150; ``stop_at``: everything is dropped once the planner has sent that many commands (a crash).
    Returns the commands the sim's journal holds."""
    bus = LocalBus()
    tables = (("sim", {"seed": 2, "scenario": "scenarios/building.toml", "journal": str(tmp / "sim.journal")}),
              ("filter", {"type": "ekf_slam"}),
              ("planner", {"steps": steps, "fast": True, "plan_mode": "goal", "goal": ((-4.0, 0.0),),
                           "journal": str(tmp / "planner.journal")}))
    logics = {}
    for command, table in tables:
        d = definition(command)
        logics[command] = bus.add_node(d, from_table(d.options_type(table), table))
    bus.add(GoalAt(150, (8.0, -8.0)), (Port(P.CMD),), "goal")
    bus.run(until=(lambda: logics["planner"].sent >= stop_at) if stop_at else None)
    bus.close()
    return (tmp / "sim.journal").read_text().splitlines()[1:]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> list[str]:
    """The commands of the uninterrupted 600-step run, which every crash is compared with."""
    return closed_loop(tmp_path_factory.mktemp("clean"), 600)


@pytest.mark.parametrize("stop_at", [1, 149, 150, 400])
def test_a_planner_restarted_on_its_journal_continues_the_same_run(tmp_path, stop_at, uninterrupted):
    """The whole loop crashes after ``stop_at`` commands and starts again on its journals (sim and planner):
    the commands executed equal an uninterrupted run's, with the goal given at step 150 and the goal
    reached before it (not pursued twice)."""
    (tmp_path / "b").mkdir()
    clean = uninterrupted
    closed_loop(tmp_path / "b", 600, stop_at=stop_at)
    resumed = closed_loop(tmp_path / "b", 600)
    assert len(clean) == 600 and resumed == clean
    goals = [ln for ln in (tmp_path / "b" / "planner.journal").read_text().splitlines() if ln.startswith("g ")]
    assert goals == ["g -4.0 0.0", "g 8.0 -8.0 user-1"]


def test_a_planner_journal_of_other_options_is_refused_and_another_runs_is_replaced(tmp_path):
    j = tmp_path / "p.journal"
    d = definition("planner")
    mk = lambda **kw: d.options_type({})(**kw)  # noqa: E731
    first = PlannerJournal(j, mk(plan_mode="goal").digest())
    first.begin("run-a")
    first.goal(1.0, 2.0)
    first.state(0, 0.0, 0.0, 0.0)
    first.close()
    assert PlannerJournal(j, mk(plan_mode="goal", steps=5, fast=True).digest()).records  # pacing is not replayed
    with pytest.raises(ConfigError, match="other options"):
        PlannerJournal(j, mk(plan_mode="auto").digest())
    again = PlannerJournal(j, mk(plan_mode="goal").digest())
    assert again.begin("run-b") == []  # another run: afresh
    again.close()
    assert PlannerJournal(j, mk(plan_mode="goal").digest()).records == []
    with open(j, "a") as fh:
        fh.write("s 3 1.0")  # cut short by a crash
    assert PlannerJournal(j, mk(plan_mode="goal").digest()).records == []
    assert j.read_text().endswith("\n")
    j.write_text('{"planner_journal": 1, "ru')  # killed while writing its header
    assert PlannerJournal(j, mk(plan_mode="goal").digest()).records == []


class _Ctx:
    """A logic's context off any bus: everything matches."""

    log = logging.getLogger("lmsim.test")

    def matched(self, key):
        return True

    def warn(self, topic, msg):
        self.log.warning("%s", msg)

    def decode_errors(self):
        return {}


def test_a_goal_without_an_answer_is_sent_again_with_its_token_until_one_comes():
    from lmsim_zenoh.nodes.goal import GoalLogic, GoalOptions

    g = GoalLogic(GoalOptions(3.0, -7.0, timeout=5.0))
    assert g.start(_Ctx(), 0.0) == []  # nothing before the answers' subscription is in place
    sent = [(t, out) for t in (0.0, 0.1, 0.5, 1.0, 1.5, 3.0, 3.5) for out in g.tick(t)]
    assert [t for t, _ in sent] == [0.0, 0.5, 1.5, 3.5]  # 0.5 s, then 1 s, then 2 s
    tokens = {m.token for _, (k, m) in sent}
    assert len(tokens) == 1 and all(k == P.PLAN_GOAL for _, (k, _) in sent)
    (token,) = tokens
    g.handle(P.PLAN_GOAL_ACK, P.PlanGoalAck(3.0, -7.0, True, "accepted", token="someone-else"), 3.6)
    assert not g.finished  # another sender's answer
    g.handle(P.PLAN_GOAL_ACK, P.PlanGoalAck(3.0, -7.0, True, "accepted", token=token, planner="p1"), 3.7)
    assert g.tick(3.8) == [] and not g.finished  # further answers (a forged one) are awaited a moment
    assert g.tick(4.1) == [] and g.finished and g.exit_code == 0 and g.tick(10.0) == []


def test_a_forged_answer_beside_the_planners_is_not_believed():
    """Anyone may answer with the goal's token (it is in the goal): two answers from different planners, one
    of them forged, make the goal's outcome unknown (exit 1), never a forged "taken"."""
    from lmsim_zenoh.nodes.goal import GoalLogic, GoalOptions

    g = GoalLogic(GoalOptions(50.0, 50.0, timeout=5.0))
    g.start(_Ctx(), 0.0)
    ((_, goal),) = g.tick(0.0)
    g.handle(P.PLAN_GOAL_ACK, P.PlanGoalAck(50.0, 50.0, True, "accepted", token=goal.token, planner="forger"), 0.01)
    g.handle(P.PLAN_GOAL_ACK, P.PlanGoalAck(50.0, 50.0, False, "off the map", token=goal.token, planner="p1"), 0.02)
    g.tick(0.5)
    assert g.finished and g.exit_code == 1 and not g.answers


def test_a_forged_answer_first_waits_for_every_live_planners_answer():
    """A forger answers at once; the planner of a busy machine answers later than SETTLE_S. While a planner
    process holds a node token, its answer is awaited (up to the timeout) and compared with the forged one;
    16 forged answers first do not crowd it out. Without an answer from it the outcome waits for the timeout."""
    from lmsim_zenoh.nodes.goal import SETTLE_S, GoalLogic, GoalOptions

    def forged(goal, n=16):
        return [P.PlanGoalAck(50.0, 50.0, True, "accepted", token=goal.token, planner=f"forger{i}",
                              host="evil", pid=i) for i in range(n)]

    g = GoalLogic(GoalOptions(50.0, 50.0, timeout=5.0))
    g.start(_Ctx(), 0.0)
    g.handle(f"{P.NODES}/planner/labpc/4242", True, 0.0)
    g.handle(f"{P.NODES}/filters/labpc/4243", True, 0.0)  # not a planner: not waited for
    ((_, goal),) = g.tick(0.0)
    for a in forged(goal):
        g.handle(P.PLAN_GOAL_ACK, a, 0.01)
    assert g.tick(0.01 + SETTLE_S + 0.5) == [] and not g.finished  # the live planner has not answered
    g.handle(P.PLAN_GOAL_ACK, P.PlanGoalAck(50.0, 50.0, False, "off the map", token=goal.token, planner="p1",
                                            host="labpc", pid=4242), 2.0)
    g.tick(2.01)
    assert g.finished and g.exit_code == 1 and not g.answers  # they disagree: none believed

    g = GoalLogic(GoalOptions(50.0, 50.0, timeout=5.0))  # the planner never answers: the timeout decides
    g.start(_Ctx(), 0.0)
    g.handle(f"{P.NODES}/planner/labpc/4242", True, 0.0)
    ((_, goal),) = g.tick(0.0)
    g.handle(P.PLAN_GOAL_ACK, forged(goal, 1)[0], 0.01)
    assert g.tick(4.9) == [] and not g.finished
    g.tick(5.1)
    assert g.finished

    g = GoalLogic(GoalOptions(50.0, 50.0, timeout=5.0))  # a planner that left is not waited for
    g.start(_Ctx(), 0.0)
    g.handle(f"{P.NODES}/planner/labpc/4242", True, 0.0)
    g.handle(f"{P.NODES}/planner/labpc/4242", False, 0.0)
    ((_, goal),) = g.tick(0.0)
    g.handle(P.PLAN_GOAL_ACK, P.PlanGoalAck(50.0, 50.0, False, "off the map", token=goal.token, planner="p2",
                                            host="labpc", pid=5000), 0.01)
    g.tick(0.01 + SETTLE_S + 0.01)
    assert g.finished and g.exit_code == 1


def test_one_sender_cannot_fill_the_planners_goal_queue():
    from lmsim_zenoh.nodes.planner import PER_SENDER

    planner = closed_loop_logic()
    flood = [planner.handle(P.PLAN_GOAL, P.PlanGoal(3.0, -7.0, token=f"flood-{i}"), 1.0)[0][1]
             for i in range(PER_SENDER + 50)]
    assert sum(a.accepted for a in flood) == PER_SENDER and "of this sender" in flood[-1].reason
    ((_, real),) = planner.handle(P.PLAN_GOAL, P.PlanGoal(3.0, -7.0, token="real-1"), 1.0)
    assert real.accepted and real.planner == planner.id == flood[0].planner


def test_the_planner_takes_a_token_once_and_answers_a_repeat_alike():
    planner = closed_loop_logic()
    goal = P.PlanGoal(3.0, -7.0, id=4, token="abc-1")
    first = planner.handle(P.PLAN_GOAL, goal, 1.0)
    again = planner.handle(P.PLAN_GOAL, goal, 1.5)
    # the answer names this process as its node token does (host, pid): senders wait for each live planner
    assert first == again == [(P.PLAN_GOAL_ACK, P.PlanGoalAck(3.0, -7.0, True, "accepted", 4, "abc-1", planner.id,
                                                              host_chunk(), os.getpid()))]
    assert list(planner.planner.queue) == [(3.0, -7.0)]
    other = planner.handle(P.PLAN_GOAL, P.PlanGoal(50.0, 0.0, token="abc-2"), 2.0)
    assert other[0][1].accepted is False and "off the map" in other[0][1].reason


def test_a_restarted_planner_still_knows_the_tokens_it_took(tmp_path):
    """A sender repeating a goal the dead planner took (its answer was lost with it) gets the same answer, and
    the goal is not queued twice."""
    goal = P.PlanGoal(3.0, -7.0, token="abc-1")
    first = closed_loop_logic(tmp_path)
    taken = first.handle(P.PLAN_GOAL, goal, 1.0)
    first.close()
    again = closed_loop_logic(tmp_path)  # the same run (the sim's journal keeps its run id): the journal replays
    assert list(again.planner.queue) == [(3.0, -7.0)]
    assert again.handle(P.PLAN_GOAL, goal, 2.0) == taken and list(again.planner.queue) == [(3.0, -7.0)]


def closed_loop_logic(journals: Path | None = None):
    """A goal-mode planner logic with its core built on the building's grid, from the sim's own messages;
    ``journals``: the directory of the sim's and the planner's journals."""
    sim_def, plan_def = definition("sim"), definition("planner")
    table = {"scenario": "scenarios/building.toml", **({"journal": str(journals / "sim.j")} if journals else {})}
    sim = sim_def.make(from_table(sim_def.options_type(table), table))
    outs = dict(sim.start(_Ctx(), 0.0))
    table = {"plan_mode": "goal", **({"journal": str(journals / "planner.j")} if journals else {})}
    planner = plan_def.make(from_table(plan_def.options_type(table), table))
    planner.start(_Ctx(), 0.0)
    planner.handle(P.TRUTH_INIT, outs[P.TRUTH_INIT], 0.0)
    planner.handle(P.GRID, outs[P.GRID], 0.0)
    assert planner.planner is not None
    return planner


def _state(planner, step: int, pose) -> P.FilterState:
    return P.FilterState(step, step * 0.05, "ekf_slam", np.asarray(pose, dtype=float), np.eye(3) * 1e-4,
                         np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2, 2)), run=planner.init.run)


def test_a_forged_first_state_ahead_of_the_sim_delays_the_planner_never_stops_it():
    """The first state is believed whatever its step (a planner restarted without its journal resumes from the
    newest); one forged ahead of the sim is never answered: after FIRST_RESENDS re-sends the planner starts
    again from the initial pose, with the core as it was, so its command is a clean planner's."""
    from lmsim_zenoh.nodes.planner import FIRST_RESENDS, RESEND_S

    clean = closed_loop_logic()
    (key, want), *_ = [o for o in clean.handle(f"{P.FILTER_STATE}/ekf_slam", _state(clean, 0, clean.init.pose), 1.0)
                       if o[0] == P.CMD]
    p = closed_loop_logic()
    out = p.handle(f"{P.FILTER_STATE}/ekf_slam", _state(p, 500, [1.0, 1.0, 0.3]), 1.0)
    assert [o[1].step for o in out if o[0] == P.CMD] == [501]
    now, sent = 1.0, []
    for _ in range(FIRST_RESENDS + 1):
        now += RESEND_S + 0.01
        sent += [o[1] for o in p.tick(now) if o[0] == P.CMD]
    assert [c.step for c in sent] == [501] * FIRST_RESENDS + [1]
    assert (sent[-1].fwd, sent[-1].ang) == (want.fwd, want.ang)  # bit for bit a clean planner's first command
    # and it goes on: the state of step 1 is answered with the command of step 2
    assert [o[1].step for o in p.handle(f"{P.FILTER_STATE}/ekf_slam", _state(p, 1, p.init.pose), now)
            if o[0] == P.CMD] == [2]


def test_a_lost_state_is_fetched_from_the_filters_history_not_waited_for_for_ever():
    """The state answering the last command was lost (a link closed under load): re-sending the command does
    not bring it (the sim drops a step it executed), so the planner asks the filter's history for that state,
    once at a time, and answers it as if it had come live, bit for bit as a planner that got it."""
    from lmsim_zenoh.nodes.planner import RESEND_S

    live, p = closed_loop_logic(), closed_loop_logic()
    key = f"{P.FILTER_STATE}/ekf_slam"
    pose1 = [p.init.pose[0] + 0.01, p.init.pose[1], p.init.pose[2]]
    s0, s1 = _state(p, 0, p.init.pose), _state(p, 1, pose1)
    assert [o[1].step for o in live.handle(key, _state(live, 0, p.init.pose), 1.0) if o[0] == P.CMD] == [1]
    (want,) = [o[1] for o in live.handle(key, _state(live, 1, pose1), 1.1) if o[0] == P.CMD]
    assert [o[1].step for o in p.handle(key, s0, 1.0) if o[0] == P.CMD] == [1]
    out = p.tick(1.0 + RESEND_S + 0.01)  # state 1 never came
    assert [o[1].step for o in out if o[0] == P.CMD] == [1]
    assert [o[1] for o in out if o[0] == P.FETCH] == [P.Fetch(key, 1, 1, p.init.run)]
    assert not [o for o in p.tick(1.0 + 2 * RESEND_S + 0.02) if o[0] == P.FETCH]  # one query at a time
    (got,) = [o[1] for o in p.handle(key, s1, 1.6) if o[0] == P.CMD]  # the history's answer, as an input
    assert p.on_fetched(key, P.Fetched(1, 1, 1), 1.6) == [] and "1 state(s) from the filter's history" in p.status()
    assert (got.step, got.fwd, got.ang) == (want.step, want.fwd, want.ang)
