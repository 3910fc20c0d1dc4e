"""Lanes on hand-made roadmaps (the traffic.roadmap format) and planning on them."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest

from corridor.traffic.lanes import LaneError, Segment, build_lanes, corridor_densities, lane_width
from corridor.traffic.occupancy import OccupancyTable, Reservation
from corridor.traffic.planner import Request, plan_prioritized, plan_sipp
from corridor.traffic.validate import Trajectory, validate

DIAMETER_M, ERROR_M = 0.5, 0.25  # lane width 1.0 m


def _edge(graph: nx.Graph, a: str, b: str, clearance_m: float) -> None:
    pa, pb = np.array(graph.nodes[a]["xy"]), np.array(graph.nodes[b]["xy"])
    polyline = np.linspace(pa, pb, 5)
    graph.add_edge(a, b, polyline=polyline, length_m=float(np.hypot(*(pb - pa))), min_clearance_m=clearance_m, u=a)


def _straight(clearance_m: float) -> nx.Graph:
    graph = nx.Graph()
    graph.add_node("A", xy=(0.0, 0.0), kind="end")
    graph.add_node("B", xy=(20.0, 0.0), kind="end")
    _edge(graph, "A", "B", clearance_m)
    return graph


def _one_lane_with_pockets() -> nx.Graph:
    graph = nx.Graph()
    for name, xy, kind in [
        ("a1", (0.0, 3.0), "end"), ("a2", (0.0, -3.0), "end"), ("J1", (3.0, 0.0), "junction"),
        ("J2", (23.0, 0.0), "junction"), ("b1", (26.0, 3.0), "end"), ("b2", (26.0, -3.0), "end"),
    ]:  # fmt: skip
        graph.add_node(name, xy=xy, kind=kind)
    for a, b in [("a1", "J1"), ("a2", "J1"), ("J1", "J2"), ("J2", "b1"), ("J2", "b2")]:
        _edge(graph, a, b, 0.6)  # 1.2 m wide: one lane
    return graph


def test_lane_count_width_direction_and_segment_lengths() -> None:
    assert lane_width(DIAMETER_M, ERROR_M) == 1.0
    lanes = build_lanes(_straight(2.0), agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)
    assert [lanes.lanes[k].direction for k in lanes.edge_lanes[("A", "B")]] == [
        "forward",
        "forward",
        "backward",
        "backward",
    ]
    offsets = [lanes.lanes[k].offset_m for k in lanes.edge_lanes[("A", "B")]]
    assert offsets == pytest.approx([-1.5, -0.5, 0.5, 1.5])
    # Junction radius = max(w, 4 lanes * 1 m / 2) = 2 m at both ends: 16 m left, 8 segments of 2 m.
    lane = lanes.lanes[lanes.edge_lanes[("A", "B")][0]]
    assert len(lane.segment_ids) == 8
    assert all(lanes.segments[s].length_m == pytest.approx(2.0) for s in lane.segment_ids)
    first = lanes.segments[lane.segment_ids[0]].polyline_m
    assert first[0] == pytest.approx([2.0, -1.5]) and first[-1] == pytest.approx([4.0, -1.5])
    three = build_lanes(_straight(1.6), agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)
    assert [three.lanes[k].direction for k in three.edge_lanes[("A", "B")]] == ["forward", "both", "backward"]
    one = build_lanes(_straight(0.6), agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)
    assert [one.lanes[k].direction for k in one.edge_lanes[("A", "B")]] == ["both"]


def test_transitions_follow_lane_directions_and_strategy() -> None:
    fixed = build_lanes(
        _straight(2.0),
        agent_diameter_m=DIAMETER_M,
        navigation_error_m=ERROR_M,
        segment_length_m=2.0,
        strategy=1,
    )
    changes = build_lanes(
        _straight(2.0),
        agent_diameter_m=DIAMETER_M,
        navigation_error_m=ERROR_M,
        segment_length_m=2.0,
        strategy=2,
    )
    forward = fixed.lanes["A-B/0"].segment_ids
    backward = fixed.lanes["A-B/3"].segment_ids
    assert fixed.successors(forward[0]) == [forward[1]]
    assert fixed.successors(forward[-1]) == ["j:B"]
    assert fixed.successors(backward[0]) == ["j:A"] and fixed.successors(backward[1]) == [backward[0]]
    assert set(fixed.successors("j:A")) == {forward[0], fixed.lanes["A-B/1"].segment_ids[0]}
    assert set(changes.successors(forward[0])) == {forward[1], changes.lanes["A-B/1"].segment_ids[1]}
    # No lane change into the opposite direction.
    assert all(not str(s).startswith("A-B/2") for s in changes.successors("A-B/1/3"))
    with pytest.raises(LaneError):
        build_lanes(
            _straight(2.0),
            agent_diameter_m=DIAMETER_M,
            navigation_error_m=ERROR_M,
            segment_length_m=2.0,
            strategy=3,
        )
    broken = _straight(2.0)
    del broken.edges["A", "B"]["min_clearance_m"]
    with pytest.raises(LaneError, match="min_clearance_m"):
        build_lanes(broken, agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)


def test_two_lane_corridor_lets_opposite_traffic_pass_without_waiting() -> None:
    lanes = build_lanes(_straight(1.0), agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)
    table = OccupancyTable()
    requests = [
        Request(agent_id="east", start="j:A", goal="j:B", speed=1.0),
        Request(agent_id="west", start="j:B", goal="j:A", speed=1.5),
    ]
    result = plan_prioritized(lanes, table, requests, time_limit_s=5.0)
    assert result.solved
    for request in requests:
        plan = result.plans[request.agent_id]
        free_flow = lanes.heuristic_s(request.goal, request.speed)[request.start]
        assert plan.arrival_s == pytest.approx(free_flow)  # nobody waited
    assert validate(table.reservations()) == []
    radii = {"east": DIAMETER_M / 2, "west": DIAMETER_M / 2}
    trajectories = {}
    for request in requests:
        t, xy = lanes.trajectory(result.plans[request.agent_id].windows, request.speed)
        trajectories[request.agent_id] = Trajectory(t_s=t, xy_m=xy)
    assert validate(table.reservations(), trajectories=trajectories, radii_m=radii) == []


def test_head_on_in_a_one_lane_corridor_is_resolved_by_waiting() -> None:
    lanes = build_lanes(
        _one_lane_with_pockets(),
        agent_diameter_m=DIAMETER_M,
        navigation_error_m=ERROR_M,
        segment_length_m=2.0,
    )
    assert [lanes.lanes[k].direction for k in lanes.edge_lanes[("J1", "J2")]] == ["both"]
    table = OccupancyTable(headway_s=0.5)
    requests = [
        Request(agent_id="east", start="j:a1", goal="j:b1"),
        Request(agent_id="west", start="j:b2", goal="j:a2"),
    ]
    result = plan_prioritized(lanes, table, requests, time_limit_s=5.0)
    assert result.solved
    delays = {
        r.agent_id: result.plans[r.agent_id].arrival_s - lanes.heuristic_s(r.goal, r.speed)[r.start] for r in requests
    }
    assert min(delays.values()) == pytest.approx(0.0)
    assert max(delays.values()) > 10.0  # the second waited for the first to clear the 18 m corridor
    assert validate(table.reservations(), headway_s=0.5) == []
    # Without waiting both would be in the corridor at once: the validator sees that.
    free = [
        plan_sipp(lanes, OccupancyTable(), agent_id=r.agent_id, start=r.start, goal=r.goal, t_start_s=0.0, speed=1.0)
        for r in requests
    ]
    rows = [
        Reservation(segment_id=s, agent_id=p.agent_id, plan_id=p.plan_id, t_in_s=a, t_out_s=b)
        for p in free
        if p is not None
        for s, a, b in p.windows
    ]
    assert any(c.kind in ("overlap", "swap") for c in validate(rows))


def test_lane_change_passes_a_parked_agent_only_with_strategy_2() -> None:
    for strategy, expect_plan in ((1, False), (2, True)):
        lanes = build_lanes(
            _straight(1.0),
            agent_diameter_m=DIAMETER_M,
            navigation_error_m=ERROR_M,
            segment_length_m=2.0,
            strategy=strategy,
        )
        assert len(lanes.edge_lanes[("A", "B")]) == 2  # 2 m wide: one lane each way, no same-direction pair
        four = build_lanes(
            _straight(2.0),
            agent_diameter_m=DIAMETER_M,
            navigation_error_m=ERROR_M,
            segment_length_m=2.0,
            strategy=strategy,
        )
        table = OccupancyTable()
        table.reserve_plan("broken", "broken", [("A-B/0/4", 0.0, math.inf)])
        plan = plan_sipp(four, table, agent_id="a", start="A-B/0/0", goal="A-B/0/7", t_start_s=0.0, speed=1.0)
        assert (plan is not None) == expect_plan
        if plan is not None:
            assert "A-B/0/4" not in plan.segments and any(str(s).startswith("A-B/1/") for s in plan.segments)


def test_corridor_density_from_the_table_goes_onto_the_roadmap() -> None:
    roadmap = _straight(0.6)
    lanes = build_lanes(roadmap, agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)
    segments = lanes.lanes[lanes.edge_lanes[("A", "B")][0]].segment_ids
    table = OccupancyTable()
    table.reserve_plan("a", "a", [(segments[0], 0.0, 5.0), (segments[1], 5.0, 10.0)])
    density = corridor_densities(roadmap, lanes, table, 0.0, 10.0)
    # 10 s of 9 segments x 10 s
    assert density[("A", "B")] == pytest.approx(10.0 / (len(segments) * 10.0))
    assert roadmap.edges["A", "B"]["traffic_density"] == pytest.approx(density[("A", "B")])


def test_lanes_on_a_real_safe_roadmap_plan_without_conflicts() -> None:
    from corridor.maps import load_workspace
    from corridor.traffic.navarea import AgentType, area_from_workspace
    from corridor.traffic.roadmap import build_safe_roadmap

    agent = AgentType()
    roadmap = build_safe_roadmap(area_from_workspace(load_workspace("warehouse"), agent))
    lanes = build_lanes(
        roadmap,
        agent_diameter_m=2 * agent.radius_m,
        navigation_error_m=agent.absolute_error_m,
        segment_length_m=2.0,
    )
    assert all(len(ids) >= 1 for ids in lanes.edge_lanes.values() if ids)
    for key, lane_ids in lanes.edge_lanes.items():  # lanes fit in the corridor's clearance
        clearance = roadmap.edges[key]["min_clearance_m"]
        if len(lane_ids) > 1:
            assert len(lane_ids) * lanes.lane_width_m <= 2 * clearance + 1e-9
    rng = np.random.default_rng(0)
    lane_segments = [s for s, seg in lanes.segments.items() if seg.kind == "lane"]
    picks = rng.choice(len(lane_segments), 24, replace=False)
    requests = [
        Request(
            agent_id=f"r{k}",
            start=lane_segments[picks[2 * k]],
            goal=lane_segments[picks[2 * k + 1]],
            speed=float(rng.uniform(0.8, 1.5)),
        )  # fmt: skip
        for k in range(12)
    ]
    table = OccupancyTable(headway_s=0.5)
    result = plan_prioritized(lanes, table, requests, time_limit_s=10.0)
    assert result.solved
    trajectories = {}
    for request in requests:
        t, xy = lanes.trajectory(result.plans[request.agent_id].windows, request.speed)
        trajectories[request.agent_id] = Trajectory(t_s=t, xy_m=xy)
    radii = {r.agent_id: agent.radius_m for r in requests}
    assert validate(table.reservations(), headway_s=0.5, trajectories=trajectories, radii_m=radii) == []


@pytest.mark.parametrize("strategy", [1, 2])
def test_seeded_lane_instances_keep_separation_with_lane_changes(strategy: int) -> None:
    graph = nx.Graph()
    graph.add_node("A", xy=(0.0, 0.0), kind="end")
    graph.add_node("B", xy=(40.0, 0.0), kind="end")
    _edge(graph, "A", "B", 2.0)  # 4 lanes: two each way, lane changes with strategy 2
    lanes = build_lanes(
        graph, agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0, strategy=strategy
    )
    lane_segments = [s for s, seg in lanes.segments.items() if seg.kind == "lane"]
    rng = np.random.default_rng(strategy)
    for _ in range(6):
        picks = rng.choice(len(lane_segments), 20, replace=False)
        requests = [
            Request(
                agent_id=f"r{k}",
                start=lane_segments[picks[2 * k]],
                goal=lane_segments[picks[2 * k + 1]],
                speed=float(rng.uniform(0.5, 2.0)),
                t_start_s=float(rng.uniform(0.0, 10.0)),
                park_at_goal=False,
            )  # fmt: skip
            for k in range(10)
        ]
        table = OccupancyTable(headway_s=0.3)
        result = plan_prioritized(lanes, table, requests, time_limit_s=10.0)
        assert result.solved
        trajectories = {}
        for request in requests:
            t, xy = lanes.trajectory(result.plans[request.agent_id].windows, request.speed)
            trajectories[request.agent_id] = Trajectory(t_s=t, xy_m=xy, parked=False, waiting_before=False)
            assert np.all(np.diff(t) >= 0)
        radii = {r.agent_id: DIAMETER_M / 2 for r in requests}
        conflicts = validate(
            table.reservations(), headway_s=0.3, conflicting=lanes.conflicting, trajectories=trajectories, radii_m=radii
        )
        assert conflicts == []


def test_corridors_meeting_at_an_acute_angle_get_geometric_conflicts() -> None:
    graph = nx.Graph()
    graph.add_node("J", xy=(0.0, 0.0), kind="junction")
    graph.add_node("E1", xy=(20.0, 0.0), kind="end")
    graph.add_node("E2", xy=(20.0 * math.cos(0.08), 20.0 * math.sin(0.08)), kind="end")  # 4.6 degrees apart
    _edge(graph, "J", "E1", 0.6)
    _edge(graph, "J", "E2", 0.6)
    lanes = build_lanes(graph, agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)
    first_1 = lanes.lanes["J-E1/0"].segment_ids[0]
    first_2 = lanes.lanes["J-E2/0"].segment_ids[0]
    last_1 = lanes.lanes["J-E1/0"].segment_ids[-1]
    assert first_2 in lanes.conflicting(first_1) and first_1 in lanes.conflicting(first_2)
    assert all(not str(s).startswith("J-E2") for s in lanes.conflicting(last_1))  # 1.5 m apart there
    # an agent stepping aside into either first segment waits at its end by the junction, beside
    # the crossing to the other corridor: the junction is held with them too
    assert "j:J" in lanes.conflicting(first_1) and "j:J" in lanes.conflicting(first_2)
    # The planner treats them as one: two agents never hold both at once.
    table = OccupancyTable()
    table.reserve_plan("x", "x", [(first_1, 10.0, 50.0)])
    plan = plan_sipp(lanes, table, agent_id="a", start="j:J", goal="j:E2", t_start_s=0.0, speed=1.0)
    assert plan is not None
    assert all(t_out <= 10.0 or t_in >= 50.0 for s, t_in, t_out in plan.windows if s in (first_2, "j:J"))


def test_crossing_legs_run_from_the_node_to_every_lane_end_touching_it() -> None:
    lanes = build_lanes(
        _one_lane_with_pockets(), agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0
    )
    assert lanes.agent_diameter_m == DIAMETER_M
    for junction in ("j:J1", "j:J2", "j:a1"):
        node = lanes.segments[junction].polyline_m[0]
        beside = {str(s) for s in lanes.successors(junction)} | {
            str(s) for s in lanes.segment_ids() if junction in lanes.successors(s)
        }
        ends = [lanes.segments[s].polyline_m[[0, -1]] for s in beside]
        legs = lanes.crossing_legs(junction)
        assert len(legs) == len(beside) == (3 if junction != "j:a1" else 1)  # one two-way lane per corridor
        for leg in legs:
            assert leg.shape == (2, 2) and np.allclose(leg[0], node)
            assert any(np.allclose(leg[1], end) for pair in ends for end in pair)
            # the near end: the crossing stays inside the junction zone
            assert float(np.hypot(*(leg[1] - node))) <= lanes.segments[junction].length_m / 2.0 + 1e-9
    assert lanes.crossing_legs(lanes.lanes["J1-J2/0"].segment_ids[0]) == ()


def test_a_dock_added_off_the_lane_is_planned_to() -> None:
    lanes = build_lanes(_straight(0.6), agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)
    lane = lanes.lanes["A-B/0"].segment_ids
    dock = Segment(segment_id="dock:1", kind="lane", length_m=1.0, polyline_m=np.array([[9.0, 1.0], [9.0, 2.0]]))
    lanes.add_segment(dock, successors=[lane[4]], predecessors=[lane[3]], conflicting=[lane[4]])
    assert "dock:1" in lanes.successors(lane[3]) and lane[3] not in lanes.conflicting("dock:1")
    assert "dock:1" in lanes.conflicting(lane[4])
    plan = plan_sipp(lanes, OccupancyTable(), agent_id="a", start="j:A", goal="dock:1", t_start_s=0.0, speed=1.0)
    assert plan is not None and plan.segments[-2:] == [lane[3], "dock:1"]
    with pytest.raises(LaneError):
        lanes.add_segment(dock)


@pytest.mark.parametrize("name", ["hall", "rooms"])
@pytest.mark.parametrize("strategy", [1, 2])
def test_seeded_instances_on_real_roadmaps_keep_separation(name: str, strategy: int) -> None:
    from corridor.maps import load_workspace
    from corridor.traffic.navarea import AgentType, area_from_workspace
    from corridor.traffic.roadmap import build_safe_roadmap

    agent = AgentType()
    roadmap = build_safe_roadmap(area_from_workspace(load_workspace(name), agent))
    lanes = build_lanes(
        roadmap, agent_diameter_m=2 * agent.radius_m, navigation_error_m=agent.absolute_error_m,
        segment_length_m=2.0, strategy=strategy,
    )  # fmt: skip
    lane_segments = [s for s, seg in lanes.segments.items() if seg.kind == "lane"]
    rng = np.random.default_rng(11)
    solved = 0
    for _ in range(5):
        picks = rng.choice(len(lane_segments), 24, replace=False)
        requests = [
            Request(
                agent_id=f"r{k}",
                start=lane_segments[picks[2 * k]],
                goal=lane_segments[picks[2 * k + 1]],
                speed=float(rng.uniform(0.5, 2.0)),
                t_start_s=float(rng.uniform(0.0, 10.0)),
                park_at_goal=False,
            )  # fmt: skip
            for k in range(12)
        ]
        table = OccupancyTable(headway_s=0.3)
        result = plan_prioritized(lanes, table, requests, time_limit_s=10.0)
        if not result.solved:
            continue
        solved += 1
        trajectories = {}
        for request in requests:
            t, xy = lanes.trajectory(result.plans[request.agent_id].windows, request.speed)
            trajectories[request.agent_id] = Trajectory(t_s=t, xy_m=xy, parked=False, waiting_before=False)
        radii = {r.agent_id: agent.radius_m for r in requests}
        conflicts = validate(
            table.reservations(), headway_s=0.3, conflicting=lanes.conflicting, trajectories=trajectories, radii_m=radii
        )
        assert conflicts == []
    assert solved >= 4


def test_lanes_and_crossings_that_do_not_fit_are_left_out_and_named() -> None:
    # A roadmap not drawn on the AN (the safe roadmap keeps r + e(x) by construction): a one-lane
    # corridor through a block, and a crossing (J's node → the lane's end) past a post the lane
    # itself is clear of.
    from corridor.traffic.navarea import AgentType, area_of_navigation

    free = np.ones((50, 100), dtype=np.bool_)  # 10 m × 5 m of 0.1 m cells
    free[20:30, 45:55] = False  # a block x in [4.5, 5.5], y in [2, 3]
    free[22:23, 21:22] = False  # a post x in [2.1, 2.2], y in [2.2, 2.3]
    an = area_of_navigation(
        free, resolution_m=0.1, agent_type=AgentType(radius_m=0.1, absolute_error_m=0.02, relative_error=0.0)
    )
    graph = nx.Graph()
    for name, xy in [("J", (2.0, 2.0)), ("K", (8.0, 3.6)), ("A", (1.0, 2.5)), ("B", (9.0, 2.5))]:
        graph.add_node(name, xy=xy, kind="end")
    bend = np.array([[2.0, 2.0], [2.0, 3.6], [8.0, 3.6]])  # up from J, then along y = 3.6 to K
    graph.add_edge("J", "K", polyline=bend, length_m=7.6, min_clearance_m=0.6, u="J")
    _edge(graph, "A", "B", 0.6)  # straight through the block
    lanes = build_lanes(
        graph, agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0,
        lane_fits=lambda points: an.keeps_margin(points, 0.1),
    )  # fmt: skip
    assert lanes.edge_lanes[("A", "B")] == []
    assert "j:B" not in lanes.successors("j:A") and "j:A" not in lanes.successors("j:B")
    assert len(lanes.edge_lanes[("J", "K")]) == 1  # the lane itself keeps the margin ...
    first, *_, last = lanes.lanes[lanes.edge_lanes[("J", "K")][0]].segment_ids
    assert an.keeps_margin(lanes.segments[first].polyline_m, 0.1)
    assert lanes.successors("j:J") == [] and "j:J" not in lanes.successors(first)  # ... not J's crossing
    assert lanes.crossing_legs("j:J") == ()
    assert "j:K" in lanes.successors(last) and lanes.crossing_legs("j:K")
    assert len(lanes.unfit) == 2
    assert any(line.startswith("corridor A-B") for line in lanes.unfit)
    assert any(line.startswith("junction j:J") for line in lanes.unfit)
    # without the check, both are built
    unchecked = build_lanes(graph, agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)
    assert unchecked.edge_lanes[("A", "B")] and unchecked.successors("j:J") and not unchecked.unfit
