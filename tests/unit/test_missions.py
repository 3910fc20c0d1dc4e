"""traffic.missions: docks off the through lanes, dispatch on the occupancy table, re-planning on
delay and loss — executed in-process with perfect agents, checked by the independent validator."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
import shapely

from corridor.maps import load_workspace
from corridor.traffic.execution import ON_PLAN_M, match_on_plan
from corridor.traffic.lanes import LaneGraph, build_lanes
from corridor.traffic.missions import Dispatch, Dispatcher, MissionParams, add_docks, trajectory_of
from corridor.traffic.navarea import AgentType, AreaOfNavigation, area_from_workspace
from corridor.traffic.occupancy import OccupancyTable
from corridor.traffic.roadmap import build_safe_roadmap
from corridor.traffic.robot import start_poses
from corridor.traffic.validate import Trajectory, validate

RADIUS_M = 0.25


@cache
def hall_area() -> AreaOfNavigation:
    return area_from_workspace(load_workspace("hall"), AgentType(radius_m=RADIUS_M))


def hall_lanes() -> tuple[LaneGraph, list[str]]:
    an = hall_area()
    lanes = build_lanes(
        build_safe_roadmap(an), agent_diameter_m=2 * RADIUS_M, navigation_error_m=0.1, segment_length_m=1.0
    )
    return lanes, add_docks(lanes, count=12, inside=an.contains)


def make_dispatcher(n_agents: int, missions: int) -> tuple[Dispatcher, dict[str, tuple[float, float]]]:
    lanes, docks = hall_lanes()
    ids = [f"r{i + 1}" for i in range(n_agents)]
    poses = start_poses(load_workspace("hall"), n_agents=n_agents, seed=0, radius_m=RADIUS_M)
    dispatcher = Dispatcher(
        lanes=lanes, table=OccupancyTable(), docks=docks, agent_ids=ids,
        params=MissionParams(missions_per_agent=missions, seed=1),
    )  # fmt: skip
    return dispatcher, {a: (p.x_m, p.y_m) for a, p in zip(ids, poses, strict=True)}


def position(dispatch: Dispatch, t_s: float) -> tuple[float, float]:
    return (
        float(np.interp(t_s, dispatch.times_s, dispatch.points_m[:, 0])),
        float(np.interp(t_s, dispatch.times_s, dispatch.points_m[:, 1])),
    )


def run(dispatcher: Dispatcher, plans: dict[str, Dispatch], *, until_s: float, step_s: float = 0.5, hook=None) -> float:  # type: ignore[no-untyped-def]
    now = 0.0
    while not dispatcher.finished and now < until_s:
        now += step_s
        if hook is not None:
            for d in hook(now, plans):
                plans[d.agent_id] = d
        for agent_id, d in list(plans.items()):
            parked = math.isinf(d.windows[-1][2]) and str(d.windows[-1][0]) == d.goal
            if parked and now >= d.times_s[-1]:
                for new in dispatcher.on_arrived(agent_id, d.plan_id, now):
                    plans[new.agent_id] = new
        for new in dispatcher.retry(now):
            plans[new.agent_id] = new
    return now


def assert_no_conflict(dispatcher: Dispatcher, now_s: float) -> None:
    tracks = dispatcher.executed_tracks(now_s)
    trajectories = {a: Trajectory(t_s=t, xy_m=p) for a, (t, p) in tracks.items()}
    conflicts = validate(
        dispatcher.executed_windows(now_s),
        conflicting=dispatcher.lanes.conflicting,
        trajectories=trajectories,
        radii_m={a: RADIUS_M for a in tracks},
    )
    assert conflicts == []


def test_docks_are_spurs_off_the_through_lanes() -> None:
    lanes, docks = hall_lanes()
    an = hall_area()
    assert len(docks) == 12
    for dock in docks:
        ((x, y),) = lanes.segments[dock].polyline_m
        assert an.contains(float(x), float(y))
        # the bay is reached only through its gate, the gate only from the lane before, and the
        # gate leads on only to the lane after: no through transition passes a bay
        (gate,) = lanes.successors(dock)
        assert str(gate).startswith("gate:")
        assert [s for s in lanes.segment_ids() if dock in lanes.successors(s)] == [gate]
        after = [s for s in lanes.successors(gate) if s != dock]
        before = [s for s in lanes.segment_ids() if gate in lanes.successors(s) and s != dock]
        assert len(after) == 1 and len(before) == 1 and lanes.segments[str(after[0])].kind == "lane"
        assert set(lanes.conflicting(gate)) == {before[0], after[0], dock}  # the way in and out is near both
        assert lanes.conflicting(dock) == (gate,)  # a parked agent blocks only its own gate
        # who waits in the gate (on its node) would stand closer than a diameter to who parks in the bay
        assert math.dist(lanes.segments[gate].polyline_m[0], lanes.segments[dock].polyline_m[0]) < 2 * RADIUS_M
    points = [lanes.segments[d].polyline_m[0] for d in docks]
    gaps = [math.dist(a, b) for i, a in enumerate(points) for b in points[i + 1 :]]
    assert min(gaps) >= 2 * lanes.lane_width_m - 1e-9


def test_all_missions_complete_without_conflict() -> None:
    dispatcher, positions = make_dispatcher(6, 3)
    plans = {d.agent_id: d for d in dispatcher.start(positions, 0.0)}
    assert len(plans) >= 4  # the others wait for their way and are retried
    now = run(dispatcher, plans, until_s=2000)
    assert dispatcher.finished and dispatcher.missions_completed == 18
    assert dispatcher.replans == 0
    assert_no_conflict(dispatcher, now)
    # every agent ends parked on a distinct dock, held to infinity
    parked = {r.segment_id for r in dispatcher.table.reservations() if math.isinf(r.t_out_s)}
    assert len(parked) == 6 and parked <= set(dispatcher.docks)


def test_late_agent_is_replanned_and_the_run_stays_conflict_free() -> None:
    dispatcher, positions = make_dispatcher(6, 2)
    plans = {d.agent_id: d for d in dispatcher.start(positions, 0.0)}
    delayed = {"done": False}

    def delay(now: float, current: dict[str, Dispatch]) -> list[Dispatch]:
        d = current["r2"]
        if delayed["done"] or now < d.times_s[0] + 8.0:  # 8 s into the plan it is on (a first
            return []  # mission may end at a dock beside its start)
        delayed["done"] = True
        where = position(d, now - 6.0)  # r2 is 6 s behind its schedule
        assert dispatcher.lateness_s("r2", where, now) == pytest.approx(6.0, abs=0.6)
        replanned = dispatcher.on_late("r2", where, now)
        assert replanned[0].agent_id == "r2" and replanned[0].plan_id != d.plan_id
        assert replanned[0].times_s[0] == now and tuple(replanned[0].points_m[0]) == where
        return replanned

    now = run(dispatcher, plans, until_s=2000, hook=delay)
    assert delayed["done"] and dispatcher.replans >= 1
    assert dispatcher.missions_completed == 12
    assert_no_conflict(dispatcher, now)


def test_a_late_robot_keeps_the_way_it_drives_until_its_new_plan_can_reach_it() -> None:
    """Measured with 300 robots at a start margin of 40-60 s: re-planned from where it was, the
    late robot drove on along its late plan (those windows let go of) until the new plan reached
    it, was then off the new plan's path and set off again from its head. Its new plan now is the
    late plan as late as it is up to the first segment it enters after the start margin: the robot
    is on it, on time, wherever it is when the plan reaches it in that margin."""
    dispatcher, positions = make_dispatcher(6, 2)
    plans = {d.agent_id: d for d in dispatcher.start(positions, 0.0)}
    seen: dict[str, Dispatch] = {}

    def delay(now: float, current: dict[str, Dispatch]) -> list[Dispatch]:
        d = current["r2"]
        if seen or now < d.times_s[0] + 8.0 or now > d.times_s[-1] - 10.0:
            return []
        where = position(d, now - 6.0)  # r2 is 6 s behind its schedule, and drives on so
        late = dispatcher.lateness_s("r2", where, now)
        assert late == pytest.approx(6.0, abs=0.6)
        margin = dispatcher.start_margin_s
        sent = dispatcher.on_late("r2", where, now, lateness_s=late)
        (new,) = [s for s in sent if s.agent_id == "r2"]
        assert new.plan_id != d.plan_id and new.times_s[0] == now
        for t in np.linspace(now, now + margin, 9):  # where it drives, late, is where the new plan has it
            assert math.dist(position(new, t), position(d, t - late)) < 1e-6
            held = {str(r.segment_id) for r in dispatcher.table.reservations(agent_id="r2")
                    if r.t_in_s <= t < r.t_out_s}  # fmt: skip
            on = {str(w[0]) for w in new.windows if w[1] <= t < w[2]}
            assert on and on <= held  # the table holds the way it drives
        seen.update(new=new)
        return sent

    now = run(dispatcher, plans, until_s=2000, hook=delay)
    assert seen and dispatcher.missions_completed == 12
    assert_no_conflict(dispatcher, now)


def test_a_late_agent_that_cannot_be_replanned_is_stopped_on_the_segment_it_holds() -> None:
    """Measured in process (30 agents, plans up to 2 s late): a late robot whose re-plan failed got
    no plan, drove its late plan on to that plan's dock (its windows released) while the host
    took it for standing on its segment, and another robot was sent into that dock's gate."""
    dispatcher, positions = make_dispatcher(6, 2)
    plans = {d.agent_id: d for d in dispatcher.start(positions, 0.0)}
    seen: dict[str, object] = {}

    def delay(now: float, current: dict[str, Dispatch]) -> list[Dispatch]:
        d = current["r2"]
        if seen or now < d.times_s[0] + 8.0:
            return []
        where = position(d, now - 6.0)  # 6 s behind its schedule
        dispatcher.lateness_s("r2", where, now)
        real_plan = dispatcher._plan
        dispatcher._plan = lambda *a, **k: None  # type: ignore[method-assign]  # no way out now
        try:
            sent = dispatcher.on_late("r2", where, now)
        finally:
            dispatcher._plan = real_plan  # type: ignore[method-assign]
        (stop,) = [s for s in sent if s.agent_id == "r2"]
        segment = str(stop.windows[-1][0])
        holds = [r for r in dispatcher.table.reservations(agent_id="r2") if math.isinf(r.t_out_s)]
        assert [r.segment_id for r in holds] == [segment] and math.isinf(stop.windows[-1][2])
        # it follows the late plan (no jump) and stops on the segment it holds, not at the late goal
        assert math.dist(stop.points_m[-1], d.points_m[-1]) > 1.0
        line = dispatcher.lanes.segments[segment].polyline_m
        on = shapely.LineString(line) if len(line) > 1 else shapely.Point(line[0])
        assert on.distance(shapely.Point(stop.points_m[-1])) < 1e-6
        late_path = shapely.LineString(d.points_m)
        assert max(late_path.distance(shapely.Point(p)) for p in stop.points_m) < 1e-6
        seen.update(stop=stop)
        return sent

    now = run(dispatcher, plans, until_s=2000, hook=delay)
    assert seen and dispatcher.missions_completed == 12  # retried from where it stopped
    assert_no_conflict(dispatcher, now)


def test_a_stop_plan_ends_where_the_robot_can_still_be_when_it_gets_it() -> None:
    """Measured in process (30 agents, plans up to 2 s late): a victim was told to stop at its
    pivot's waiting point 0.8 s ahead; the plan reached it 1 s later, past that point, off the new
    path, and it set off again from the plan's head: back to the dock it had left, where another
    robot had just parked. The stop now lies where the robot is when the plan can reach it at the
    earliest (on its own path, never more than half-way from the waiting point to the exit)."""
    dispatcher, positions = make_dispatcher(6, 2)
    plans = dispatcher.start(positions, 0.0)
    lanes = dispatcher.lanes
    speed = dispatcher.params.speed_mps
    found = [
        (d, k)
        for d in plans
        for k, (segment, _, _) in enumerate(d.windows)
        if 0 < k < len(d.windows) - 1 and lanes.segments[str(segment)].kind == "lane"
    ]
    assert found
    for followed, k in found[:6]:
        segment, t_in, t_out = followed.windows[k]
        hold = (*followed.windows[:k], (segment, t_in, math.inf))
        waiting_s = float(trajectory_of(lanes, hold, speed)[0][-1])
        half_s = waiting_s + 0.5 * (t_out - waiting_s)
        here = position(followed, t_in)
        path = shapely.LineString(followed.points_m)
        for reaches_s, expect_s in [(-math.inf, waiting_s), (waiting_s + 0.1 * (t_out - waiting_s), None),
                                    (t_out + 5.0, half_s)]:  # fmt: skip
            times, points = dispatcher._stopped(followed, hold, t_in, here, not_before_s=reaches_s)
            stop_s = float(times[-1])
            assert stop_s == pytest.approx(reaches_s if expect_s is None else expect_s, abs=1e-6)
            assert path.distance(shapely.Point(points[-1])) < 1e-6  # on its own path, no jump
            assert np.all(np.diff(times) > 0)
            if math.isfinite(reaches_s) and reaches_s < t_out:  # where the robot is then: on the new path
                match = match_on_plan(times, points, position(followed, reaches_s), reaches_s, window=len(times))
                assert match.distance_m <= ON_PLAN_M
        # the old stop at the waiting point: the robot there a little later is off it
        times, points = dispatcher._stopped(followed, hold, t_in, here)
        later = waiting_s + 0.3 * (t_out - waiting_s)
        if math.dist(position(followed, later), points[-1]) > ON_PLAN_M:
            match = match_on_plan(times, points, position(followed, later), later, window=len(times))
            assert match.distance_m > ON_PLAN_M


def test_a_stop_on_windows_that_are_not_the_followed_plan_s_is_made_from_the_windows() -> None:
    """Measured in process: a victim re-planned in a cascade and cut again was stopped on the
    re-plan's pivot along its first plan's samples; it drove that plan to its end and then
    straight across the map to the pivot. A hold that is not a prefix of the plan followed is
    timed from its own windows (and the cascade follows the re-plan it cuts)."""
    dispatcher, positions = make_dispatcher(6, 2)
    plans = dispatcher.start(positions, 0.0)
    lanes, speed = dispatcher.lanes, dispatcher.params.speed_mps
    first, other = [d for d in plans if len(d.windows) > 3][:2]
    segment, t_in, _ = other.windows[2]
    hold = (*other.windows[:2], (segment, t_in, math.inf))
    times, points = dispatcher._stopped(first, hold, t_in, position(other, t_in), not_before_s=t_in + 1.0)
    expected_t, expected_xy = trajectory_of(lanes, hold, speed)
    assert np.array_equal(times, expected_t) and np.array_equal(points, expected_xy)
    path = shapely.LineString(first.points_m)
    assert path.distance(shapely.Point(points[-1])) > 0.05  # none of `first`'s samples in it


def test_lost_agent_holds_its_segment_forever_and_nobody_crosses_it() -> None:
    dispatcher, positions = make_dispatcher(6, 2)
    plans = {d.agent_id: d for d in dispatcher.start(positions, 0.0)}
    lost: dict[str, object] = {}

    def kill(now: float, current: dict[str, Dispatch]) -> list[Dispatch]:
        if lost or now < 6.0:
            return []
        d = current["r3"]
        dispatcher.lateness_s("r3", position(d, now), now)
        replanned = dispatcher.on_lost("r3", now)
        holds = [r for r in dispatcher.table.reservations(agent_id="r3") if math.isinf(r.t_out_s)]
        assert len(holds) == 1
        lost.update(segment=holds[0].segment_id, t=now)
        del current["r3"]
        return replanned

    now = run(dispatcher, plans, until_s=3000, hook=kill)
    assert dispatcher.finished
    assert dispatcher.agents["r3"].status == "lost"
    for agent_id, agent in dispatcher.agents.items():
        if agent_id == "r3":
            continue
        assert agent.status in ("done", "stuck")
        if agent.status == "stuck":  # walled in by the lost agent: no free dock is reachable
            reachable = dispatcher._reachable(agent, agent.segment)
            assert not set(dispatcher._free_docks(agent)) & reachable
        else:
            assert agent.completed == 2
    segment, t_lost = lost["segment"], float(lost["t"])  # type: ignore[arg-type]
    crossing = [
        r
        for r in dispatcher.executed_windows(now)
        if r.segment_id == segment and r.agent_id != "r3" and r.t_out_s > t_lost
    ]
    assert crossing == []
    assert_no_conflict(dispatcher, now)


def test_export_restore_round_trip() -> None:
    dispatcher, positions = make_dispatcher(3, 2)
    plans = {d.agent_id: d for d in dispatcher.start(positions, 0.0)}
    run(dispatcher, plans, until_s=20)
    document = dispatcher.export()
    table = OccupancyTable.import_(dispatcher.table.export())
    lanes, docks = hall_lanes()
    twin = Dispatcher(lanes=lanes, table=table, docks=docks, agent_ids=["r1", "r2", "r3"], params=dispatcher.params)
    twin.restore(document)
    assert twin.export() == document
    assert table.reservations() == dispatcher.table.reservations()


def test_a_disconnected_agent_holds_its_segment_and_is_planned_again_when_back() -> None:
    """Issue 10: while r2 is silent its segment is held (others are re-planned around it) and it
    gets no plan; back, it is planned again from that segment; every mission completes, no conflict."""
    from corridor.traffic.dispatcher import AgentStatus

    dispatcher, positions = make_dispatcher(4, 2)
    plans = {d.agent_id: d for d in dispatcher.start(positions, 0.0)}
    events: dict[str, float] = {}

    def hook(now: float, current: dict[str, Dispatch]) -> list[Dispatch]:
        agent = dispatcher.agents["r2"]
        if "off" not in events and now >= 10.0 and agent.status == AgentStatus.MOVING:
            events["off"] = now
            sent = dispatcher.on_disconnected("r2", now)
            current.pop("r2", None)  # it follows nothing while silent
            held = dispatcher.table.reservations(agent_id="r2")
            assert len(held) == 1 and math.isinf(held[0].t_out_s)
            assert agent.status == AgentStatus.WAITING and "r2" in dispatcher.disconnected
            return sent
        if "off" in events and "on" not in events:
            retried = dispatcher.retry(now)
            assert all(d.agent_id != "r2" for d in retried)  # never planned while silent
            if now >= events["off"] + 20.0:
                events["on"] = now
                return [*retried, *dispatcher.on_reconnected("r2", now)]
            return retried
        return []

    now = run(dispatcher, plans, until_s=3000, hook=hook)
    assert "on" in events
    assert dispatcher.finished and dispatcher.missions_completed == 8 and not dispatcher.stuck
    assert_no_conflict(dispatcher, now)
