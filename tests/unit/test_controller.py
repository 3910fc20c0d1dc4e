"""traffic.controller: the traffic core driven with inputs as values, no process, no clock, no
socket; perfect agents report states at a given rate; the validator judges every run."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from corridor.maps import load_workspace
from corridor.traffic.controller import Layout, TrafficController, build_layout
from corridor.traffic.dispatcher import AgentStatus, Dispatch, MissionParams
from corridor.traffic.events import (
    AgentLost,
    HistoryAppended,
    MissionFinished,
    MissionStarted,
    Note,
    Output,
    PlanToSend,
    ReservationsAnswer,
    ReservationsQuery,
    StateArrived,
    StateChanged,
    Tick,
)
from corridor.traffic.execution import executed_motion
from corridor.traffic.motion import MERGE_TOL_S, max_speed, trajectory_of
from corridor.traffic.robot import start_poses
from corridor.traffic.validate import Trajectory, validate

RADIUS_M = 0.25


@cache
def layout(name: str, n_agents: int) -> Layout:
    workspace = load_workspace(name)
    grid = np.where(workspace.free, 1, -1).astype(np.int8)
    return build_layout(
        grid, resolution_m=workspace.resolution_m, robot_radius_m=RADIUS_M, navigation_error_m=0.1,
        segment_length_m=1.0, n_agents=n_agents,
    )  # fmt: skip


def core(
    name: str, n_agents: int, missions: int, seed: int = 1
) -> tuple[TrafficController, dict[str, tuple[float, float]]]:
    ids = [f"r{i + 1}" for i in range(n_agents)]
    poses = start_poses(load_workspace(name), n_agents=n_agents, seed=seed, radius_m=RADIUS_M)
    controller = TrafficController(
        layout=layout(name, n_agents), agent_ids=ids,
        params=MissionParams(missions_per_agent=missions, seed=seed), robot_radius_m=RADIUS_M,
    )  # fmt: skip
    return controller, {a: (p.x_m, p.y_m) for a, p in zip(ids, poses, strict=True)}


def plans_in(outputs: list[Output]) -> list[Dispatch]:
    return [o.dispatch for o in outputs if isinstance(o, PlanToSend)]


def drive(
    controller: TrafficController,
    positions: dict[str, tuple[float, float]],
    *,
    report_every_s: float,
    until_s: float,
    backlog_s: float = 0.0,
    delay: tuple[str, float, float] | None = None,
) -> list[Output]:
    """Perfect agents on their plans, a state each `report_every_s` of mission time, processed
    `backlog_s` after it was taken; `delay` = (agent, at_s, for_s) freezes one agent."""
    outputs = controller.handle(MissionStarted(positions=positions, now_s=0.0))
    current = {d.agent_id: d for d in plans_in(outputs)}
    frozen_offset = dict.fromkeys(positions, 0.0)
    t = 0.0
    while t < until_s and not controller.finished:
        t += report_every_s
        for agent_id in sorted(positions):
            d = current.get(agent_id)
            if d is None:
                continue
            if delay is not None and agent_id == delay[0] and delay[1] <= t < delay[1] + delay[2]:
                frozen_offset[agent_id] += report_every_s
            follow = t - frozen_offset[agent_id]
            x = float(np.interp(follow, d.times_s, d.points_m[:, 0]))
            y = float(np.interp(follow, d.times_s, d.points_m[:, 1]))
            parked = follow >= d.times_s[-1] and math.isinf(d.windows[-1][2])
            state = StateArrived(
                agent_id=agent_id, t_s=t, now_s=t + backlog_s, x_m=x, y_m=y,
                mode="parked" if parked else "executing", plan_id=d.plan_id,
            )  # fmt: skip
            out = controller.handle(state)
            outputs += out
            for new in plans_in(out):
                current[new.agent_id] = new
                frozen_offset[new.agent_id] = 0.0
        out = controller.handle(Tick(now_s=t + backlog_s))
        outputs += out
        for new in plans_in(out):
            current[new.agent_id] = new
            frozen_offset[new.agent_id] = 0.0
    return outputs


@pytest.mark.parametrize("report_every_s", [0.1, 2.0])  # 10 Hz at time scale 1 and at 20
def test_hall_missions_complete_with_no_conflict_at_any_report_rate(report_every_s: float) -> None:
    controller, positions = core("hall", 3, 3, seed=1)
    outputs = drive(controller, positions, report_every_s=report_every_s, until_s=2000.0)
    summary = controller.summary(2000.0)
    assert summary.missions_completed == 9 and summary.agents_unfinished == ()
    assert summary.conflicts == 0 and summary.min_separation_margin_m >= 0.0
    assert summary.replans == 0
    assert any(isinstance(o, MissionFinished) for o in outputs)
    assert any(isinstance(o, StateChanged) for o in outputs)


def test_a_backlog_in_the_host_is_not_lateness() -> None:
    # every state is processed 5 s (mission time) after it was taken: above the 3 s slack
    controller, positions = core("hall", 3, 2, seed=4)
    drive(controller, positions, report_every_s=0.5, until_s=2000.0, backlog_s=5.0)
    summary = controller.summary(2000.0)
    assert summary.replans == 0
    assert summary.missions_completed == 6 and summary.conflicts == 0


def test_a_really_late_agent_is_replanned_and_the_run_stays_conflict_free() -> None:
    controller, positions = core("hall", 6, 2, seed=1)
    outputs = drive(controller, positions, report_every_s=0.5, until_s=3000.0, delay=("r2", 6.0, 8.0))
    summary = controller.summary(3000.0)
    assert summary.replans >= 1
    assert any(isinstance(o, Note) and o.level == "WARN" and "r2 is" in o.text for o in outputs)
    assert summary.missions_completed == 12 and summary.conflicts == 0


def test_lost_agent_becomes_an_obstacle_and_is_reported() -> None:
    controller, positions = core("hall", 4, 1, seed=2)
    controller.handle(MissionStarted(positions=positions, now_s=0.0))
    out = controller.handle(AgentLost(agent_id="r3", now_s=1.0))
    assert controller.dispatcher.agents["r3"].status == AgentStatus.LOST
    assert any(isinstance(o, Note) and o.level == "ERROR" for o in out)
    held = [r for r in controller.dispatcher.table.reservations(agent_id="r3") if math.isinf(r.t_out_s)]
    assert len(held) == 1
    assert controller.handle(AgentLost(agent_id="r3", now_s=2.0)) == []  # once only


def test_history_is_appended_once_and_past_windows_expire() -> None:
    controller, positions = core("hall", 3, 2, seed=3)
    outputs = drive(controller, positions, report_every_s=0.5, until_s=2000.0)
    rows = [r for o in outputs if isinstance(o, HistoryAppended) for r in o.rows]
    assert rows and len(rows) == len(controller.dispatcher.history)
    assert len({(r.segment_id, r.agent_id, r.plan_id, r.t_in_s) for r in rows}) == len(rows)
    end = max(r.t_out_s for r in rows)
    controller.handle(Tick(now_s=end + 1000.0))
    table = controller.dispatcher.table
    assert all(math.isinf(r.t_out_s) or r.t_out_s > end for r in table.reservations())
    assert table.changes_since(table.version) == []  # the log is trimmed
    assert "history" not in controller.export()["dispatcher"] or controller.export()["dispatcher"]["history"] == []


def test_reservations_query_answers_from_the_table() -> None:
    controller, positions = core("hall", 3, 1)
    controller.handle(MissionStarted(positions=positions, now_s=0.0))
    (answer,) = controller.handle(ReservationsQuery(t_from_s=0.0, agent_id="r1"))
    assert isinstance(answer, ReservationsAnswer)
    assert answer.rows and {r.agent_id for r in answer.rows} == {"r1"}


def test_states_of_unknown_agents_and_old_states_change_nothing() -> None:
    controller, positions = core("hall", 3, 1)
    controller.handle(MissionStarted(positions=positions, now_s=0.0))
    assert (
        controller.handle(StateArrived(agent_id="x9", t_s=1.0, now_s=1.0, x_m=0, y_m=0, mode="idle", plan_id="")) == []
    )
    state = StateArrived(agent_id="r1", t_s=1.0, now_s=1.0, x_m=1.0, y_m=1.0, mode="idle", plan_id="")
    controller.handle(state)
    controller.handle(state)
    assert controller.reported["r1"].t_s == [1.0]


@pytest.mark.parametrize("name", ["hall", "warehouse"])
def test_mission_motion_keeps_its_contract(name: str) -> None:
    """Every plan of a run: times strictly increasing (by at least the merge tolerance), never
    faster than the plan speed, every sample inside the area of navigation (clearance)."""
    controller, positions = core(name, 6, 2, seed=5)
    outputs = drive(controller, positions, report_every_s=0.5, until_s=3000.0)
    dispatches = plans_in(outputs)
    assert dispatches
    an = controller.layout.an
    for d in dispatches:
        t = d.times_s
        assert np.all(np.diff(t) >= MERGE_TOL_S), d.plan_id
        assert max_speed(t, d.points_m) <= controller.params.speed_mps * (1 + 1e-6), (
            d.plan_id,
            max_speed(t, d.points_m),
        )
        # in the area of navigation: every sample keeps radius + navigation error from the
        # obstacles (outermost lanes run on that boundary; the AN polygon itself is drawn on cells)
        clearance = an.clearance_points(d.points_m)
        assert float(np.min(clearance)) >= RADIUS_M + 0.1 - 1e-3, (d.plan_id, float(np.min(clearance)))
    assert controller.summary(3000.0).conflicts == 0


def test_trajectory_times_are_strictly_increasing_even_for_float_ties() -> None:
    lanes = layout("hall", 3).lanes
    lane = next(s for s, seg in lanes.segments.items() if seg.kind == "lane")
    nxt = str(lanes.successors(lane)[0])
    t_boundary = 54.806913061924455
    windows = [(lane, 53.0, t_boundary), (nxt, 54.80691306192429 + 1e-13, math.inf)]
    t, _ = trajectory_of(lanes, windows, 1.0)
    assert np.all(np.diff(t) > 0)


def test_executed_motion_follows_the_plan_between_sparse_reports() -> None:
    # an L-shaped plan, reported only at its ends: the motion goes round the corner, not across it
    times = np.array([0.0, 1.0, 2.0])
    points = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    t, p = executed_motion(
        np.array([0.0, 2.0]),
        np.array([[0.0, 0.0], [1.0, 1.0]]),
        np.array([0.0, 2.0]),
        ["a", "a"],
        {"a": (times, points)},
    )
    assert list(t) == [0.0, 1.0, 2.0]
    assert np.allclose(p[1], [1.0, 0.0])
    # reports on two different plans: the straight line between them
    t2, _ = executed_motion(
        np.array([0.0, 2.0]),
        np.array([[0.0, 0.0], [1.0, 1.0]]),
        np.array([0.0, 2.0]),
        ["a", "b"],
        {"a": (times, points)},
    )
    assert list(t2) == [0.0, 2.0]


def _at_time(t: np.ndarray, p: np.ndarray, when: float) -> tuple[float, float]:
    return float(np.interp(when, t, p[:, 0])), float(np.interp(when, t, p[:, 1]))


def test_executed_motion_across_a_gap_to_a_parked_report_follows_the_plan_to_its_end() -> None:
    # Measured at 300 agents: best-effort state reports went missing for 2-4 s under load, and
    # the last report before a gap was joined to the "parked" report after it by a chord across a
    # corner, through the cell a neighbour stood in (a conflict that never happened). The robot
    # goes on as late as it was, reaches the end and stands there.
    times = np.array([0.0, 2.0, 4.0])
    points = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    # 1 s late at the first report (tau 0 at t 1); parked at t 6, its plan-time unknown (NaN)
    t, p = executed_motion(
        np.array([1.0, 6.0]), np.array([[0.0, 0.0], [2.0, 2.0]]), np.array([0.0, math.nan]), ["a", "a"],
        {"a": (times, points)},
    )
    assert _at_time(t, p, 3.0) == pytest.approx((2.0, 0.0))  # the corner, 1 s late (the chord: (0.8, 0.8))
    assert _at_time(t, p, 5.0) == pytest.approx((2.0, 2.0))  # arrived at 5 and stood
    assert np.all(np.diff(t) > 0)
    # a neighbour standing 1 m beside the corner's first leg is never within 0.5 m of it
    neighbour = Trajectory(t_s=np.array([0.0, 7.0]), xy_m=np.array([[1.0, 1.0], [1.0, 1.0]]), parked=False,
                           waiting_before=False)  # fmt: skip
    real = Trajectory(t_s=t, xy_m=p, parked=False, waiting_before=False)
    assert validate([], trajectories={"a": real, "b": neighbour}, radii_m={"a": 0.25, "b": 0.25}) == []
    chord = Trajectory(t_s=np.array([1.0, 6.0]), xy_m=np.array([[0.0, 0.0], [2.0, 2.0]]), parked=False,
                       waiting_before=False)  # fmt: skip
    assert validate([], trajectories={"a": chord, "b": neighbour}, radii_m={"a": 0.25, "b": 0.25})  # the old line


def test_executed_motion_waits_at_the_head_of_a_plan_that_has_not_begun() -> None:
    # a plan received at 2 s that begins at 10 s: the report at 2 s stands at its head and was
    # matched to plan time 10 (ahead of its own time); with the next report 8.5 s later the
    # motion was stretched over both and the robot left 8 s early (a conflict that never was)
    times = np.array([10.0, 11.0])
    points = np.array([[0.0, 0.0], [1.0, 0.0]])
    t, p = executed_motion(
        np.array([2.0, 10.5]), np.array([[0.0, 0.0], [0.5, 0.0]]), np.array([10.0, 10.5]), ["a", "a"],
        {"a": (times, points)},
    )
    assert _at_time(t, p, 9.0) == pytest.approx((0.0, 0.0))
    assert _at_time(t, p, 10.25) == pytest.approx((0.25, 0.0))


def test_executed_motion_onto_a_new_plan_stands_then_follows_it() -> None:
    # parked at the end of plan a at (0, 0); plan b starts there from rest, leaves at 3 s
    a = (np.array([0.0, 1.0]), np.array([[-1.0, 0.0], [0.0, 0.0]]))
    b = (np.array([0.0, 3.0, 4.0, 5.0]), np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]))
    t, p = executed_motion(
        np.array([1.5, 4.5]), np.array([[0.0, 0.0], [1.0, 0.5]]), np.array([math.nan, 4.5]), ["a", "b"],
        {"a": a, "b": b},
    )
    assert _at_time(t, p, 2.9) == pytest.approx((0.0, 0.0))  # still standing (the line: (0.47, 0.23))
    assert _at_time(t, p, 4.0) == pytest.approx((1.0, 0.0))  # plan b's corner
    # the next report parked at plan b's end, 3 s after it: it left on time, not 3 s late
    t3, p3 = executed_motion(
        np.array([1.5, 8.0]), np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([math.nan, math.nan]), ["a", "b"],
        {"a": a, "b": b},
    )
    assert _at_time(t3, p3, 4.0) == pytest.approx((1.0, 0.0)) and _at_time(t3, p3, 6.0) == pytest.approx((1.0, 1.0))
    # a report off the new plan's path: nothing is assumed, the straight line
    t2, _ = executed_motion(
        np.array([1.5, 4.5]), np.array([[5.0, 5.0], [1.0, 0.5]]), np.array([math.nan, 4.5]), ["a", "b"],
        {"a": a, "b": b},
    )
    assert list(t2) == [1.5, 4.5]
