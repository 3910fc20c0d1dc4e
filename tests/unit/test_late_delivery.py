"""Plans that reach their robots late (a busy host at time scale 20, a slow link), issue 9/11.

Measured cause of the service rows' conflicts with real processes: a re-plan keeps the way an
agent has driven (its prefix), so its motion began long ago; the agent took the whole prefix for
delay and drove it again from the start (a jump back, then a robot late by tens of seconds), and
a robot late by up to the 3 s slack was inside its follower's window 0.5 s behind. Now a robot on
the new plan's path goes on from where it is, the table keeps the slack between windows on top
of the headway, and the start margin follows the host's measured turn-around and late starts.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from corridor.traffic.controller import Layout, TrafficController
from corridor.traffic.dispatcher import MAX_START_MARGIN_S, START_HEADROOM, START_SAMPLES, MissionParams
from corridor.traffic.execution import start_offset_s
from corridor.traffic.mapgen import aisle_warehouse, as_workspace
from corridor.traffic.task_sim import run_service

from .test_agent_presence import runtime
from .test_tasks import hall_layout

TIMES = np.array([0.0, 2.0, 12.0])
POINTS = np.array([[0.0, 0.0], [0.0, 0.0], [10.0, 0.0]])  # waits 2 s at the head, then 1 m/s


def two_robots_started() -> tuple[Layout, TrafficController, list[object]]:
    """The hall's lanes, a core for r1 and r2 with one mission each, and what it said at the start."""
    from corridor.traffic.events import MissionStarted
    from corridor.traffic.task_sim import start_positions

    layout = hall_layout()
    core = TrafficController(
        layout=layout, agent_ids=["r1", "r2"], robot_radius_m=0.25, params=MissionParams(missions_per_agent=1, seed=3)
    )  # fmt: skip
    positions = {f"r{i}": xy for i, xy in enumerate(start_positions(layout, 2, 3).values(), start=1)}
    return layout, core, list(core.handle(MissionStarted(positions=positions, now_s=0.0)))


def test_a_robot_on_a_kept_prefix_goes_on_from_where_it_is() -> None:
    # at t = 9 the robot stands at x = 4 (scheduled at t = 6): late by 3 s, not by 9 - 2 = 7
    assert start_offset_s(TIMES, POINTS, (4.0, 0.0), 9.0, 2.0) == pytest.approx(3.0)
    # on time on the prefix: no delay at all
    assert start_offset_s(TIMES, POINTS, (7.0, 0.0), 9.0, 2.0) == pytest.approx(0.0)


def test_a_robot_near_the_head_sets_off_late_by_the_delay_and_a_plan_in_time_is_on_time() -> None:
    assert start_offset_s(TIMES, POINTS, (0.0, 0.0), 1.5, 2.0) == 0.0  # the head's wait is cut short
    assert start_offset_s(TIMES, POINTS, (0.0, 0.0), 3.0, 2.0) == pytest.approx(1.0)  # at the head, 1 s late
    # a step short of the head: it closes it while it waits; after the motion began, late by the delay
    assert start_offset_s(TIMES, POINTS, (0.0, 0.2), 1.5, 2.0) == 0.0
    assert start_offset_s(TIMES, POINTS, (-0.2, 0.1), 3.0, 2.0) == pytest.approx(1.0)
    # 0.2 m beside the path: it steps onto the nearest point and goes on from there
    assert start_offset_s(TIMES, POINTS, (4.0, 0.2), 9.0, 2.0) == pytest.approx(3.0)


def test_a_robot_that_cannot_join_a_plan_with_a_short_step_stops_where_it_is() -> None:
    assert start_offset_s(TIMES, POINTS, (3.0, 5.0), 9.0, 2.0) is None  # far off the path
    assert start_offset_s(TIMES, POINTS, (0.0, 1.0), 1.5, 2.0) is None  # 1 m from the head, before it sets off
    # on the path but ahead of the plan (it would go back 6 m to where the plan is now)
    assert start_offset_s(TIMES, POINTS, (9.0, 0.0), 5.0, 2.0) is None
    # past the end of a stop plan (the plan came after it had passed the stop): not back to its head
    assert start_offset_s(TIMES, POINTS, (11.0, 0.0), 13.0, 2.0) is None


def test_the_agent_process_does_not_jump_back_on_a_replan_that_keeps_its_prefix() -> None:
    from corridor.protocol.messages import PlanCommand

    agent, _ = runtime()
    epoch = time.time_ns() - int(9.0e9 / 10.0)  # mission time 9 s now, at time scale 10
    x0, y0 = agent.pose.x_m, agent.pose.y_m

    def plan(plan_id: str, end_x: float, end_t: float) -> PlanCommand:
        return PlanCommand(
            agent_id="r1", seq=1, stamp_ns=epoch, incarnation=epoch, plan_id=plan_id, mission_index=0,
            epoch_ns=epoch, time_scale=10.0, times_s=(0.0, 2.0, end_t), xs_m=(x0, x0, x0 + end_x),
            ys_m=(y0, y0, y0), segment_ids=(), t_in_s=(), t_out_s=(),
        )  # fmt: skip

    agent._on_plan(plan("p1", 1.0, 12.0))  # reached it at t = 9: 7 s after its motion began
    assert agent._time_offset_s == pytest.approx(7.0, abs=0.05)
    agent._state_tick()
    at = agent.pose.x_m - x0
    agent._on_plan(plan("p2", 2.0, 22.0))  # the same way, longer: the host's re-plan with the prefix
    agent._state_tick()
    assert agent.pose.x_m - x0 == pytest.approx(at, abs=0.05)  # no jump back to the plan's start
    assert agent._time_offset_s == pytest.approx(7.0, abs=0.1)  # as late as it was, not 9 s


def test_the_agent_process_stops_where_it_is_on_a_plan_it_cannot_join_and_goes_on_from_there() -> None:
    from corridor.protocol.codec import decode
    from corridor.protocol.messages import AgentState, PlanCommand

    agent, bus = runtime()
    epoch = time.time_ns() - int(9.0e9 / 10.0)  # mission time 9 s now, at time scale 10
    x0, y0 = agent.pose.x_m, agent.pose.y_m

    def plan(plan_id: str, xs: tuple[float, ...], times: tuple[float, ...]) -> PlanCommand:
        return PlanCommand(
            agent_id="r1", seq=1, stamp_ns=epoch, incarnation=epoch, plan_id=plan_id, mission_index=0,
            epoch_ns=epoch, time_scale=10.0, times_s=times, xs_m=tuple(x0 + x for x in xs),
            ys_m=(y0,) * len(xs), segment_ids=(), t_in_s=(), t_out_s=(),
        )  # fmt: skip

    agent._on_plan(plan("p1", (0.0, 0.0, 10.0), (0.0, 1.0, 11.0)))
    agent._time_offset_s = 0.0  # as if it had reached it in time: at t = 9 it is 8 m along
    agent._state_tick()
    passed = agent.pose.x_m - x0
    assert passed > 7.5
    # the host's stop plan 3 m along, on the same way, reaches it after it has passed the stop
    agent._on_plan(plan("p2", (0.0, 0.0, 3.0), (0.0, 1.0, 4.0)))
    for _ in range(3):
        agent._state_tick()
        assert agent.pose.x_m - x0 == pytest.approx(passed, abs=0.2)  # stopped, not back to the stop or the head
    state = decode(bus.sent[-1][1], expect=AgentState)
    assert (state.plan_id, state.mode, state.speed_mps) == ("p2", "executing", 0.0)
    assert state.note == "off its plan: stopped"
    # the host plans it again from where it stands: it goes on from there
    here = agent.pose.x_m - x0
    agent._on_plan(plan("p3", (here, here, here + 5.0), (0.0, 12.0, 17.0)))
    assert agent._standing_at is None
    agent._state_tick()
    assert agent.pose.x_m - x0 == pytest.approx(here, abs=0.05)


def test_the_start_margin_follows_the_turnaround_and_late_starts() -> None:
    core = TrafficController(
        layout=hall_layout(), agent_ids=["r1"], robot_radius_m=0.25,
        params=MissionParams(missions_per_agent=0, start_margin_s=1.0, slack_s=0.5),
    )  # fmt: skip
    d = core.dispatcher
    assert d.table.headway_s == pytest.approx(0.5 + 0.5)  # the slack on top of the bodies' headway
    assert d.start_margin_s == 1.0
    d.observe_turnaround(2.0)
    assert d.start_margin_s == pytest.approx(1.0 + START_HEADROOM * 2.0)
    d.observe_start(4.0, 3.5)  # a plan made with a 3.5 s margin arrived 4 s after its motion began
    d.observe_start(4.0, 3.5)  # another of the same turn: no compounding
    assert d.start_margin_s == pytest.approx(START_HEADROOM * (3.5 + 4.0))
    d.observe_turnaround(math.inf)
    d.observe_start(1e9, 1.0)
    assert d.start_margin_s == MAX_START_MARGIN_S
    for _ in range(START_SAMPLES):  # plans in time: the spike leaves the window
        d.observe_start(0.0, MAX_START_MARGIN_S)
    assert d.start_margin_s == pytest.approx(1.0 + START_HEADROOM * 2.0)


@pytest.mark.parametrize(
    ("family", "withhold"), [("hall", False), ("aisle_warehouse", False), ("warehouse", True)],
)
def test_a_service_whose_plans_arrive_up_to_3_s_late_has_no_conflict(family: str, withhold: bool) -> None:
    """`withhold`: plans from rest that would arrive late are held back, as the host does (a held
    agent whose segment was not kept had 3 conflicts at distance 0 on the warehouse)."""
    if family == "hall":
        layout, n = hall_layout(), 6
    elif family == "warehouse":
        from corridor.maps import load_workspace
        from corridor.traffic.controller import build_layout

        workspace = load_workspace("warehouse")
        layout = build_layout(
            np.where(workspace.free, 1, -1).astype(np.int8), resolution_m=workspace.resolution_m,
            robot_radius_m=0.25, navigation_error_m=0.1, segment_length_m=1.0, n_agents=30,
        )  # fmt: skip
        n = 30
    else:
        from corridor.traffic.controller import build_layout

        blocked = aisle_warehouse(seed=2, aisle_cells=4, shelf_columns=4, shelf_rows=3)
        workspace = as_workspace(blocked, name="aisles-2", resolution_m=1.0)
        free = np.where(workspace.free, 1, -1).astype(np.int8)
        layout = build_layout(
            free, resolution_m=1.0, robot_radius_m=0.25, navigation_error_m=0.1, segment_length_m=1.0,
            n_agents=8, docks_required=False,
        )  # fmt: skip
        n = min(8, max(1, len(layout.docks) - 1))
    duration = 300.0 if family == "warehouse" else 600.0
    run = run_service(
        layout, n_agents=n, rate_per_min=12.0 if n < 30 else 30.0, duration_s=duration, seed=1, delivery_delay_s=3.0,
        withhold=withhold,
    )  # fmt: skip
    assert run.done > 0
    assert run.conflicts == 0 and run.min_separation_margin_m >= 0.0, run


def test_a_plan_from_rest_held_back_by_the_shell_is_made_again_with_a_larger_margin() -> None:
    from corridor.traffic.events import PlanToSend, PlanWithheld
    from corridor.traffic.motion import motion_start_s

    layout, core, started = two_robots_started()
    first = [o.dispatch for o in started if isinstance(o, PlanToSend)]
    assert first and all(d.from_rest for d in first)
    d = first[0]
    start = motion_start_s(d.times_s, d.points_m)
    now = start + 1.0
    out = core.handle(PlanWithheld(agent_id=d.agent_id, plan_id=d.plan_id, late_s=2.0, now_s=now))
    margin = core.dispatcher.start_margin_s
    assert margin >= START_HEADROOM * 2.0
    again = [o.dispatch for o in out if isinstance(o, PlanToSend) and o.dispatch.agent_id == d.agent_id]
    assert len(again) == 1 and again[0].plan_id != d.plan_id and again[0].from_rest  # made again, checked again
    assert np.allclose(again[0].points_m[0], d.points_m[0])  # from where it stands
    assert motion_start_s(again[0].times_s, again[0].points_m) >= now + margin - 1e-6
    # it kept its segment: nobody else holds it from now until its new plan leaves it
    segment = again[0].windows[0][0]
    others = [r for r in core.dispatcher.table.reservations(agent_id=None) if r.segment_id == segment]
    assert all(r.agent_id == d.agent_id or r.t_in_s >= again[0].windows[0][2] for r in others if r.t_out_s > now)
    # the plan it replaced (or one not from rest) is never held back again
    assert core.dispatcher.withhold(d.agent_id, d.plan_id, now + 1.0) is None


def test_a_plan_is_held_back_only_from_an_agent_that_stands_where_it_begins() -> None:
    from corridor.traffic.events import MissionStarted, PlanToSend, PlanWithheld, StateArrived
    from corridor.traffic.task_sim import start_positions

    layout = hall_layout()
    core = TrafficController(
        layout=layout, agent_ids=["r1"], robot_radius_m=0.25, params=MissionParams(missions_per_agent=1, seed=3)
    )  # fmt: skip
    positions = {"r1": next(iter(start_positions(layout, 1, 3).values()))}
    started = core.handle(MissionStarted(positions=positions, now_s=0.0))
    (d,) = [o.dispatch for o in started if isinstance(o, PlanToSend)]
    far = (float(d.points_m[0, 0]) + 2.0, float(d.points_m[0, 1]))  # its last report: 2 m away
    core.handle(StateArrived(agent_id="r1", t_s=0.5, now_s=0.5, x_m=far[0], y_m=far[1], mode="idle", plan_id=""))
    out = core.handle(PlanWithheld(agent_id="r1", plan_id=d.plan_id, late_s=1.0, now_s=30.0))
    sent = [o for o in out if isinstance(o, PlanToSend)]
    assert len(sent) == 1 and sent[0].as_is and sent[0].dispatch.plan_id == d.plan_id  # sent as it is
    assert core.withheld == 0


@pytest.mark.parametrize("seed", [3, 4])
def test_every_plan_one_turn_held_back_stands_back_before_any_is_planned_again(seed: int) -> None:
    """Measured with 300 robots on a one-cell-aisle grid: two plans of one turn were held back; the
    first robot, planned again alone, could not hold the dock it stood on (the second robot's plan,
    not sent either, had reserved it after the first one's departure); it stood there unheld and a
    third robot was later sent in. Now every robot of the turn stands back first: each holds the
    cell it stands on, and what is recorded of it is that stand, not the way it did not drive."""
    from corridor.traffic.events import MissionStarted, PlansWithheld, PlanToSend, PlanWithheld
    from corridor.traffic.grid_layout import build_grid_layout
    from corridor.traffic.motion import motion_start_s
    from corridor.traffic.task_sim import start_positions

    free = np.ascontiguousarray(~aisle_warehouse(seed=seed)[::-1])
    layout = build_grid_layout(free, resolution_m=1.0, robot_radius_m=0.25, navigation_error_m=0.1, n_agents=30,
                               planner=False)  # fmt: skip
    ids = [f"r{i}" for i in range(1, 31)]
    core = TrafficController(
        layout=layout, agent_ids=ids, robot_radius_m=0.25, params=MissionParams(missions_per_agent=1, seed=seed)
    )  # fmt: skip
    positions = dict(zip(ids, start_positions(layout, len(ids), seed).values(), strict=True))
    plans = {o.dispatch.agent_id: o.dispatch for o in core.handle(MissionStarted(positions=positions, now_s=0.0))
             if isinstance(o, PlanToSend)}  # fmt: skip
    d = core.dispatcher
    stands = {a: str(p.windows[0][0]) for a, p in plans.items()}
    # the case measured: a plan of the turn goes through where another robot of it stands now
    through = [(a, b) for a in plans for b, p in plans.items() if b != a and any(
        str(s) in d._zone(stands[a]) for s, _, _ in p.windows[1:])]  # fmt: skip
    assert through, "no plan goes where another robot stands: the case is not made"
    now = max(motion_start_s(p.times_s, p.points_m) for p in plans.values()) + 1.0
    withheld = tuple(PlanWithheld(agent_id=a, plan_id=p.plan_id, late_s=1.0, now_s=now) for a, p in plans.items())
    out = core.handle(PlansWithheld(plans=withheld))
    again = {o.dispatch.agent_id: o.dispatch for o in out if isinstance(o, PlanToSend)}
    assert core.withheld == len(plans)
    for a, stand in stands.items():
        held = [r for r in d.table.reservations(agent_id=a) if r.segment_id == stand and r.t_in_s <= now < r.t_out_s]
        assert held, f"{a} does not hold {stand}, where it stands"
        assert again[a].plan_id != plans[a].plan_id and np.allclose(again[a].points_m[0], plans[a].points_m[0])
        assert {r.segment_id for r in d.history if r.agent_id == a} == {stand}  # it stood there, and only there
    assert d.table.version > 0 and core.dispatcher.stuck == []



def test_an_agent_that_stopped_off_its_plan_holds_where_it_stands_and_is_planned_from_there() -> None:
    """Two reports in a row at one place off the plan's path (the agent stopped there: a plan it
    could not join, `start_offset_s`): it is held on the segment it stands on, not the one its plan
    says, and its next plan begins where it stands. One such report alone changes nothing."""
    from corridor.traffic.events import PlanToSend, StateArrived
    from corridor.traffic.motion import motion_start_s

    layout, core, started = two_robots_started()
    d = next(o.dispatch for o in started if isinstance(o, PlanToSend) and o.dispatch.agent_id == "r1")
    now = motion_start_s(d.times_s, d.points_m) + 2.0
    # it stands 3 m beside where its plan has it now: on another segment than its plan's
    planned = (float(np.interp(now, d.times_s, d.points_m[:, 0])), float(np.interp(now, d.times_s, d.points_m[:, 1])))
    lanes = layout.lanes
    here = next(
        lanes.midpoint(s) for s in sorted(lanes.segments)
        if lanes.segments[s].kind == "lane" and 2.0 < math.dist(lanes.midpoint(s), planned) < 4.0
    )  # fmt: skip
    stands_on = lanes.segment_at(*here)
    dispatcher = core.dispatcher

    def report(t: float) -> list[object]:
        return core.handle(StateArrived(agent_id="r1", t_s=t, now_s=t, x_m=here[0], y_m=here[1], mode="executing",
                                        plan_id=d.plan_id))  # fmt: skip

    assert not [o for o in report(now) if isinstance(o, PlanToSend)]
    assert dispatcher.agents["r1"].dispatch is d  # one report alone: nothing changed
    out = report(now + 1.0)
    stand = next(o.dispatch for o in out if isinstance(o, PlanToSend) and o.dispatch.agent_id == "r1")
    assert core.stopped_off == 1
    assert stand.windows[0][0] == stands_on and np.allclose(stand.points_m[0], here)
    held = {(r.segment_id, r.t_out_s) for r in dispatcher.table.reservations(agent_id="r1")}
    assert (stands_on, math.inf) in held
    zone = {stands_on, *map(str, lanes.conflicting(stands_on))}  # nobody else is let in there
    assert not [r for s in zone for r in dispatcher.table.reservations(s) if r.agent_id != "r1" and r.t_out_s > now + 1]
    again = [d2 for d2 in dispatcher.retry(now + 2.0) if d2.agent_id == "r1"]
    assert again and np.allclose(again[0].points_m[0], here)  # planned from where it stands
