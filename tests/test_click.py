"""Click-to-goal: Rerun's own viewer events -> plan/goal, in-process and over the bus."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import rerun as rr
from conftest import wait_for
from rerun.notebook import (
    EntitySelectionItem,
    SelectionChangeEvent,
    TimeUpdateEvent,
    ViewSelectionItem,
    _viewer_event_from_json_str,
)

from lmsim_zenoh.core.options import from_table
from lmsim_zenoh.nodes.click_goal import NODE, ClickGoalLogic, ClickGoalOptions
from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.runtime.node import LocalBus
from lmsim_zenoh.runtime.registry import definition
from lmsim_zenoh.tools.goal_click import MapArea, click_from_event, view_to_world
from lmsim_zenoh.tools.rerun_log import WORLD_VIEW, SimViewer
from lmsim_zenoh.wire import protocol as P

# What the notebook viewer's front end sent for a click in the lower-left room of the building map
# (recorded in headless Chromium: a 2D view reports [x, y, null] in the view's y-down space).
RECORDED = json.dumps({
    "type": "selection_change", "application_id": "lmsim", "recording_id": "f03d51b36eb74a9cbe59a7c750f19f31",
    "items": [{"type": "entity", "entity_path": "/world/grid", "view_name": WORLD_VIEW,
               "position": [-6.0450974, 5.7807207, None]}]})


def selection(path: str, position, view: str = WORLD_VIEW) -> SelectionChangeEvent:
    return SelectionChangeEvent(application_id="lmsim", recording_id="r", segment_id=None,
                                items=[EntitySelectionItem(entity_path=path, view_name=view, position=position)])


def test_a_recorded_click_becomes_the_world_point_under_the_cursor():
    ev = _viewer_event_from_json_str(RECORDED)  # Rerun's own parser, as Viewer.on_event delivers it
    c = click_from_event(ev, MapArea(bound=10.0))
    assert c.goal == pytest.approx((-6.0450974, -5.7807207)) and c.reason == ""
    assert c.entity == "/world/grid"


def test_view_to_world_inverts_the_transform_the_viewer_logs(tmp_path):
    """The viewer's `world` entity scale, read back from a recording, maps world points into the view; the
    click conversion must be its inverse."""
    path = tmp_path / "v.rrd"
    rec = rr.RecordingStream("lmsim-test")
    rec.save(str(path))
    SimViewer(rec).start()
    rec.flush(timeout_sec=5.0)
    rec.disconnect()
    from rerun.chunk import RrdReader

    chunks = [c for c in RrdReader(str(path)).stream().to_chunks() if c.entity_path == "/world"]
    cols = [n for c in chunks for n in c.to_record_batch().schema.names if n.endswith(":scale")]
    assert cols, "the viewer logs no scale on /world"
    scale = np.asarray(chunks[0].to_record_batch().column(cols[0]).to_pylist()[0], dtype=float).ravel()[:2]
    for world in ((3.0, -7.0), (-6.5, 2.25), (0.0, 0.0)):
        in_view = np.asarray(world) * scale
        assert view_to_world([*in_view, None]) == pytest.approx(world)


def test_clicks_off_the_map_or_off_the_world_make_no_goal():
    grid = OccupancyGrid.blank(10.0)
    area = MapArea(grid, 10.0)
    off = click_from_event(selection("/world/grid", [12.5, -3.0, None]), area)
    assert off.goal is None and "off the map" in off.reason
    assert click_from_event(selection("/world/grid", [1.0, 2.0, None]), None).reason.startswith("no map yet")
    assert click_from_event(selection("/world/truth/pose", None), area).goal is None  # no position given
    for bad in ([float("nan"), 1.0, None], ["a", "b"], [1.0], "xy", 5):
        c = click_from_event(selection("/world/grid", bad), area)
        assert c.goal is None and c.reason, bad
    # Not clicks on the world: plots, views, other event types, a deselection.
    assert click_from_event(selection("/errors/position/ekf_slam", [10.0, 0.2, None]), area) is None
    view = SelectionChangeEvent("lmsim", "r", None, [ViewSelectionItem(view_id="v", view_name=WORLD_VIEW)])
    assert click_from_event(view, area) is None
    assert click_from_event(TimeUpdateEvent("lmsim", "r", None, time=5.0), area) is None
    assert click_from_event(SelectionChangeEvent("lmsim", "r", None, []), area) is None


def test_click_to_goal_in_process_drives_the_planner_there():
    """sim + EKF-SLAM + planner (goal mode) + the click node on a LocalBus: the recorded click's event goes in,
    plan/goal comes out with the clicked point, and the planner reaches it."""
    ticks = itertools.count()
    # The planner in real time on a clock that moves 1 ms a look: a LocalBus ticks its nodes (the click node
    # reads its events in tick) only when no message is queued, which a closed loop going flat out never leaves it.
    bus = LocalBus(clock=lambda: next(ticks) * 1e-3)
    goals: list[P.PlanGoal] = []
    truth: list[P.TruthPose] = []
    paths: list[P.PlanPath] = []
    bus.taps.append(lambda k, m: goals.append(m) if k == P.PLAN_GOAL else None)
    bus.taps.append(lambda k, m: truth.append(m) if k == P.TRUTH_POSE else None)
    bus.taps.append(lambda k, m: paths.append(m) if k == P.PLAN_PATH else None)
    for command, table in (("sim", {"scenario": "scenarios/building.toml", "seed": 0}),
                           ("filter", {"type": "ekf_slam"}),
                           ("planner", {"plan_mode": "goal", "filter": "ekf_slam", "steps": 900})):
        d = definition(command)
        bus.add_node(d, from_table(d.options_type(table), table))
    click = bus.add(ClickGoalLogic(ClickGoalOptions()), NODE.inputs(None), "click-goal")
    bus.run(until=lambda: len(truth) >= 20)
    click.on_event(_viewer_event_from_json_str(RECORDED))
    click.on_event(_viewer_event_from_json_str(RECORDED))  # the viewer repeating a selection is one click
    bus.run(until=lambda: bool(paths) and paths[-1].goals_reached == 1)
    assert [(g.x, g.y, g.id) for g in goals] == [(-6.0450974, -5.7807207, 1)]
    last = truth[-1].pose
    assert np.hypot(last[0] + 6.0450974, last[1] + 5.7807207) < 0.5
    assert click.status().startswith("1 clicks, 1 goals, 1 sent, 1 taken, 0 rejected, 0 dropped")
    assert [(a.accepted, a.reason, a.id, a.token) for a in click.answers] == [(True, "accepted", 1, goals[0].token)]
    assert any(p.goal is not None and tuple(p.goal) == pytest.approx((-6.0450974, -5.7807207)) for p in paths)


def test_a_click_goes_out_on_plan_goal_over_the_bus(procs, router, tmp_path):
    """The notebook helper on the bus: a click event in, `lmsim echo plan/goal` prints the goal; a click off
    the map sends nothing."""
    from lmsim_zenoh.tools.notebook import ClickToGoal

    procs.start("sim", "--connect", router, "--scenario", "scenarios/building.toml")
    echo = procs.start("echo", "plan/goal", "-n", "1", "--connect", router)
    with ClickToGoal(router, timeout=20.0) as ctg:
        wait_for(lambda: ctg.logic.area is not None and ctg.logic.area.grid is not None, 20,
                 "the map (sim/truth/init and sim/grid)")
        assert ctg.logic.area.bound == 10.0
        ctg.on_event(selection("/world/grid", [25.0, 0.0, None]))  # off the map: no goal
        ctg.on_event(_viewer_event_from_json_str(RECORDED))
        wait_for(lambda: echo.poll() is not None, 30, "lmsim echo to print the goal")
        line = json.loads(procs.log(echo).strip().splitlines()[-1])
        assert (line["key"], line["x"], line["y"], line["id"]) == ("plan/goal", -6.0450974, -5.7807207, 1)
        assert [c.goal is None for c in ctg.clicks] == [True, False] and "off the map" in ctg.clicks[0].reason
        assert ctg.status().startswith("2 clicks, 1 goals, 1 sent")


def test_the_notebook_viewer_hands_its_events_to_the_click_node():
    """rerun.notebook.Viewer (the widget that runs in Jupyter) delivers the front end's JSON message through
    on_event to the click node: the path a browser click takes, short of the browser."""
    pytest.importorskip("rerun_notebook")
    from lmsim_zenoh.tools.notebook import ClickToGoal

    ctg = ClickToGoal.__new__(ClickToGoal)  # no bus: only the viewer's wiring is under test here
    ctg.logic = ClickGoalLogic(ClickGoalOptions())
    v = ctg.viewer("rerun+http://127.0.0.1:9/proxy")
    v._viewer._handle_custom_msg(RECORDED, [])  # what the widget's comm does with a message from the page
    (ev,) = list(ctg.logic._events)
    assert isinstance(ev, SelectionChangeEvent) and ev.items[0].position[:2] == [-6.0450974, 5.7807207]
