"""Traffic density TrD (eq 19) from the occupancy table, and SIPP with the density penalty."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest

from corridor.traffic.density import (
    DensityTracker,
    busy_time_s,
    group_densities,
    lane_groups,
    segment_densities,
    trd_penalties,
)
from corridor.traffic.grid import GridGraph, random_tasks
from corridor.traffic.lanes import LaneGraph, build_lanes
from corridor.traffic.mapgen import FAMILIES, generate
from corridor.traffic.occupancy import OccupancyTable
from corridor.traffic.planner import Plan, plan_sipp

DIAMETER_M, ERROR_M = 0.5, 0.25  # lane width 1.0 m


def _edge(graph: nx.Graph, a: str, b: str) -> None:
    pa, pb = np.array(graph.nodes[a]["xy"]), np.array(graph.nodes[b]["xy"])
    polyline = np.linspace(pa, pb, 5)
    length = float(np.hypot(*(pb - pa)))
    graph.add_edge(a, b, polyline=polyline, length_m=length, min_clearance_m=0.6, u=a)  # one two-way lane


def _two_corridors() -> LaneGraph:
    """A ─ J1 ═ J2 ─ B with two parallel one-lane corridors between J1 and J2: the straight one
    (20 m) and one over P (2 × 10.8 m = 21.5 m)."""
    roadmap = nx.Graph()
    for name, xy, kind in [
        ("A", (-6.0, 0.0), "end"), ("J1", (0.0, 0.0), "junction"), ("J2", (20.0, 0.0), "junction"),
        ("B", (26.0, 0.0), "end"), ("P", (10.0, 4.0), "junction"),
    ]:  # fmt: skip
        roadmap.add_node(name, xy=xy, kind=kind)
    for a, b in [("A", "J1"), ("J1", "J2"), ("J1", "P"), ("P", "J2"), ("J2", "B")]:
        _edge(roadmap, a, b)
    return build_lanes(roadmap, agent_diameter_m=DIAMETER_M, navigation_error_m=ERROR_M, segment_length_m=2.0)


def _corridor(lanes: LaneGraph, u: str, v: str) -> set[str]:
    return {s for path in lanes.lane_segments(u, v) for s in path}


def _load(table: OccupancyTable, lanes: LaneGraph, u: str, v: str, *, agents: int, t0_s: float) -> None:
    """`agents` others drive u → v one after another from t0 on (1 m/s), each 3 s behind the last."""
    path = lanes.lane_segments(u, v)[0]
    for k in range(agents):
        t = t0_s + 3.0 * k
        windows = []
        for s in path:
            tau = lanes.traversal_time_s(s, 1.0)
            windows.append((s, t, t + tau))
            t += tau
        table.reserve_plan(f"o{k}", f"o{k}", windows)


def _assert_free_flow(plan: Plan, graph: object, speed: float) -> None:
    """The plan's timing is that of its route with no wait: penalties never delay it."""
    for s, t_in, t_out in plan.windows[:-1]:
        assert t_out - t_in == pytest.approx(graph.traversal_time_s(s, speed))  # type: ignore[attr-defined]


def _flat(graph: GridGraph, x: int, y: int) -> int:
    """The segment id of free cell (x, y)."""
    return int(graph.flat_of_cell[graph.cell(x, y)])


def _penalty_of(plan: Plan, extra: dict) -> float:
    return sum(extra.get(s, 0.0) for s in plan.segments[1:])


def test_with_one_corridor_loaded_trd_takes_the_other_and_without_it_the_shorter() -> None:
    lanes = _two_corridors()
    straight, over_p = _corridor(lanes, "J1", "J2"), _corridor(lanes, "J1", "P") | _corridor(lanes, "P", "J2")
    start, goal = lanes.lane_segments("A", "J1")[0][0], lanes.lane_segments("J2", "B")[0][-1]
    table = OccupancyTable()
    # Traffic through the straight corridor after our agent would have passed it: no conflict for
    # SIPP, so the earliest-arrival plan ignores it; TrD over the next 60 s sees it.
    _load(table, lanes, "J1", "J2", agents=6, t0_s=25.0)
    plain = plan_sipp(lanes, table, agent_id="me", start=start, goal=goal, t_start_s=0.0, speed=1.0)
    assert plain is not None and set(plain.segments) & straight and not set(plain.segments) & over_p
    extra = trd_penalties(
        lanes, table, t0_s=0.0, horizon_s=60.0, speed=1.0, weight=1.0, groups=lane_groups(lanes), ignore_agent="me"
    )
    assert set(extra) >= straight and not set(extra) & over_p
    spread = plan_sipp(
        lanes, table, agent_id="me", start=start, goal=goal, t_start_s=0.0, speed=1.0, extra_cost_s=extra
    )
    assert spread is not None and set(spread.segments) & over_p and not set(spread.segments) & straight
    assert spread.penalty_s == pytest.approx(_penalty_of(spread, extra)) and plain.penalty_s == 0.0
    assert spread.arrival_s > plain.arrival_s  # the longer corridor, at its real speed ...
    _assert_free_flow(spread, lanes, 1.0)  # ... with no penalty in the timing
    assert spread.arrival_s + spread.penalty_s < plain.arrival_s + _penalty_of(plain, extra)
    table.reserve_plan("me", "me", spread.windows)  # a valid plan against the table
    # A weight too small for the 1.5 m detour keeps the straight corridor.
    small = trd_penalties(lanes, table, t0_s=0.0, horizon_s=60.0, speed=1.0, weight=0.05, groups=lane_groups(lanes))
    table.release_agent("me")
    stay = plan_sipp(lanes, table, agent_id="me", start=start, goal=goal, t_start_s=0.0, speed=1.0, extra_cost_s=small)
    assert stay is not None and stay.segments == plain.segments


def test_both_corridors_equally_loaded_keep_the_shorter_one() -> None:
    lanes = _two_corridors()
    start, goal = lanes.lane_segments("A", "J1")[0][0], lanes.lane_segments("J2", "B")[0][-1]
    table = OccupancyTable()
    _load(table, lanes, "J1", "J2", agents=4, t0_s=25.0)
    lanes_over_p = [lanes.lane_segments("J1", "P")[0] + lanes.lane_segments("P", "J2")[0]]
    for k in range(4):  # the same traffic over P
        t = 25.0 + 3.0 * k
        windows = []
        for s in lanes_over_p[0]:
            windows.append((s, t, t + lanes.traversal_time_s(s, 1.0)))
            t = windows[-1][2]
        table.reserve_plan(f"p{k}", f"p{k}", windows)
    plain = plan_sipp(lanes, table, agent_id="me", start=start, goal=goal, t_start_s=0.0, speed=1.0)
    extra = trd_penalties(lanes, table, t0_s=0.0, horizon_s=60.0, speed=1.0, weight=1.0, groups=lane_groups(lanes))
    both = plan_sipp(lanes, table, agent_id="me", start=start, goal=goal, t_start_s=0.0, speed=1.0, extra_cost_s=extra)
    assert plain is not None and both is not None and both.segments == plain.segments


def test_no_penalty_is_the_plain_search_exactly() -> None:
    lanes = _two_corridors()
    start, goal = lanes.lane_segments("A", "J1")[0][0], lanes.lane_segments("J2", "B")[0][-1]
    table = OccupancyTable()
    _load(table, lanes, "J1", "J2", agents=3, t0_s=0.0)  # conflicting traffic this time
    args = dict(agent_id="me", start=start, goal=goal, t_start_s=1.0, speed=1.3)
    plain = plan_sipp(lanes, table, **args)  # type: ignore[arg-type]
    for extra in ({}, {s: 0.0 for s in lanes.segment_ids()}):
        assert plan_sipp(lanes, table, **args, extra_cost_s=extra) == plain  # type: ignore[arg-type]
    assert trd_penalties(lanes, OccupancyTable(), t0_s=0.0, horizon_s=60.0, speed=1.0, weight=1.0) == {}
    assert trd_penalties(lanes, table, t0_s=0.0, horizon_s=60.0, speed=1.0, weight=0.0) == {}


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf, True, "1"])
def test_bad_penalties_are_refused(bad: object) -> None:
    graph = GridGraph(np.zeros((1, 4), dtype=np.bool_))
    with pytest.raises(ValueError, match="extra cost of segment 2"):
        plan_sipp(
            graph, OccupancyTable(), agent_id="a", start=0, goal=3, t_start_s=0.0, speed=1.0, extra_cost_s={2: bad}
        )  # type: ignore[dict-item]


def test_densities_from_the_table() -> None:
    table = OccupancyTable()
    table.reserve_plan("a", "pa", [("s1", 0.0, 5.0), ("s2", 5.0, 10.0), ("s3", 10.0, math.inf)])
    table.reserve_plan("b", "pb", [("s1", 20.0, 30.0)])
    # window [4, 24): s1 has 1 s of a and 4 s of b, s2 5 s, s3 (parked from 10) 14 s
    assert busy_time_s(table, t0_s=4.0, horizon_s=20.0) == pytest.approx({"s1": 5.0, "s2": 5.0, "s3": 14.0})
    assert busy_time_s(table, t0_s=4.0, horizon_s=20.0, ignore_agent="a") == pytest.approx({"s1": 4.0})
    dens = segment_densities(table, ["s1", "s2", "s3", "s4"], t0_s=4.0, horizon_s=20.0)
    assert dens == pytest.approx({"s1": 0.25, "s2": 0.25, "s3": 0.7, "s4": 0.0})
    groups = {"g": ("s1", "s2", "s3", "s4"), "empty": ()}
    found = group_densities(table, groups, t0_s=4.0, horizon_s=20.0)
    assert found["g"] == pytest.approx(table.density(groups["g"], 4.0, 24.0)) and found["empty"] == 0.0
    for t0, horizon in [(math.nan, 1.0), (0.0, 0.0), (0.0, math.inf), (0.0, -2.0)]:
        with pytest.raises(ValueError, match="density"):
            busy_time_s(table, t0_s=t0, horizon_s=horizon)


def test_penalties_follow_the_groups_and_traversal_times() -> None:
    lanes = _two_corridors()
    table = OccupancyTable()
    _load(table, lanes, "J1", "J2", agents=2, t0_s=0.0)
    table.reserve_plan("x", "x", [(lanes.junction_of("P"), 5.0, 8.0)])
    by_lane = lane_groups(lanes)
    by_corridor = lane_groups(lanes, by="corridor")
    assert set(by_corridor) == set(lanes.edge_lanes)
    straight = by_corridor[("J1", "J2")] if ("J1", "J2") in by_corridor else by_corridor[("J2", "J1")]
    rho = group_densities(table, {"c": straight}, t0_s=0.0, horizon_s=30.0)["c"]
    extra = trd_penalties(lanes, table, t0_s=0.0, horizon_s=30.0, speed=2.0, weight=1.5, groups=by_corridor)
    for s in straight:
        assert extra[s] == pytest.approx(1.5 * rho * lanes.traversal_time_s(s, 2.0))
    junctions = {s for s in extra if lanes.segments[s].kind == "junction"}
    assert junctions == {lanes.junction_of("P")}  # a junction is in no group: a density of its own
    for s in junctions:
        alone = segment_densities(table, [s], t0_s=0.0, horizon_s=30.0)[s]
        assert extra[s] == pytest.approx(1.5 * alone * lanes.traversal_time_s(s, 2.0))
    assert set(by_lane) == set(lanes.lanes)
    with pytest.raises(ValueError, match="grouping"):
        lane_groups(lanes, by="edge")  # type: ignore[arg-type]
    for kwargs in ({"weight": -1.0}, {"weight": math.nan}, {"speed": 0.0}):
        with pytest.raises(ValueError):
            trd_penalties(lanes, table, **{"t0_s": 0.0, "horizon_s": 30.0, "speed": 1.0, "weight": 1.0, **kwargs})  # type: ignore[arg-type]


def test_two_parallel_grid_aisles() -> None:
    """A grid: the top aisle is 2 steps shorter than the bottom one; load the top one."""
    blocked = np.zeros((4, 12), dtype=np.bool_)
    blocked[1:3, 1:11] = True  # a shelf block: aisles along row 0 and row 3, joined at x = 0 and x = 11
    graph = GridGraph(blocked)
    start, goal = _flat(graph, 0, 1), _flat(graph, 11, 1)
    top = {_flat(graph, x, 0) for x in range(1, 11)}
    bottom = {_flat(graph, x, 3) for x in range(1, 11)}
    table = OccupancyTable()
    for k in range(8):  # others run along the top aisle, one behind the other, after our agent is through
        t = 16.0 + k
        table.reserve_plan(f"o{k}", f"o{k}", [(s, t + i, t + i + 1.0) for i, s in enumerate(sorted(top))])
    plain = plan_sipp(graph, table, agent_id="me", start=start, goal=goal, t_start_s=0.0, speed=1.0)
    assert plain is not None and set(plain.segments) & top and not set(plain.segments) & bottom
    extra = trd_penalties(graph, table, t0_s=0.0, horizon_s=30.0, speed=1.0, weight=1.0, groups={"top": tuple(top)})
    assert sum(extra[s] for s in top) == pytest.approx(74.0 / 300.0 * 10.0)  # TrD 0.247 over 10 cells: 2.47 s > 2 s
    spread = plan_sipp(
        graph, table, agent_id="me", start=start, goal=goal, t_start_s=0.0, speed=1.0, extra_cost_s=extra
    )
    assert spread is not None and set(spread.segments) & bottom and not set(spread.segments) & top
    assert spread.arrival_s == plain.arrival_s + 2.0  # one step down and one up, nothing else
    _assert_free_flow(spread, graph, 1.0)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_penalised_plans_are_valid_and_optimal_for_their_cost_on_map_families(family: str) -> None:
    """Seeded instances on every map family: 12 agents reserved one by one, then 8 more planned
    with and without TrD. The TrD plan reserves without conflict, never arrives before the
    earliest-arrival plan, and costs (arrival + penalties) no more than it under the same penalties."""
    options = {"floor_plan": {"width_cells": 48, "height_cells": 36}, "cave": {"width_cells": 48, "height_cells": 32}}
    blocked = generate(family, seed=3, **options.get(family, {}))
    graph = GridGraph(blocked)
    tasks = random_tasks(blocked, 20, seed=5)
    table = OccupancyTable(headway_s=0.0)
    for k, task in enumerate(tasks[:12]):
        plan = plan_sipp(
            graph, table, agent_id=f"o{k}", start=_flat(graph, task.start_x, task.start_y),
            goal=_flat(graph, task.goal_x, task.goal_y), t_start_s=float(k), speed=1.0, park_at_goal=False,
        )  # fmt: skip
        if plan is not None:
            table.reserve_plan(plan.agent_id, plan.plan_id, plan.windows)
    changed = 0
    for k, task in enumerate(tasks[12:]):
        start, goal = _flat(graph, task.start_x, task.start_y), _flat(graph, task.goal_x, task.goal_y)
        args = dict(agent_id=f"n{k}", start=start, goal=goal, t_start_s=2.0, speed=1.0, park_at_goal=False)
        plain = plan_sipp(graph, table, **args)  # type: ignore[arg-type]
        extra = trd_penalties(graph, table, t0_s=2.0, horizon_s=60.0, speed=1.0, weight=3.0)
        spread = plan_sipp(graph, table, **args, extra_cost_s=extra)  # type: ignore[arg-type]
        assert (plain is None) == (spread is None)
        if plain is None or spread is None:
            continue
        assert spread.arrival_s >= plain.arrival_s - 1e-9
        assert spread.penalty_s == pytest.approx(_penalty_of(spread, extra))
        assert spread.arrival_s + spread.penalty_s <= plain.arrival_s + _penalty_of(plain, extra) + 1e-9
        assert all(a[2] == b[1] for a, b in zip(spread.windows, spread.windows[1:], strict=False))  # contiguous
        changed += spread.segments != plain.segments
        table.reserve_plan(spread.agent_id, spread.plan_id, spread.windows)  # raises on any conflict
        table.release_agent(spread.agent_id)
    assert changed >= 1  # the density term did change some routes


def _reference_cost(
    graph: GridGraph, table: OccupancyTable, start: int, goal: int, extra: dict[int, float], horizon: int
) -> float | None:
    """Least arrival + penalties on the time-expanded grid (unit steps, integer reservations):
    Dijkstra over (cell, step); an independent check of the label search of plan_sipp."""
    import heapq

    held: dict[int, set[int]] = {}  # cell -> steps k with [k, k+1) held by another agent
    moves: dict[tuple[int, int], set[int]] = {}  # (from, to) -> steps at which another agent moves
    for r in table.reservations():
        end = horizon + 2 if math.isinf(r.t_out_s) else int(r.t_out_s)
        held.setdefault(int(r.segment_id), set()).update(range(int(r.t_in_s), end))
    for agent in {r.agent_id for r in table.reservations()}:
        rows = sorted(table.reservations(agent_id=agent), key=lambda r: r.t_in_s)
        for a, b in zip(rows, rows[1:], strict=False):
            moves.setdefault((int(a.segment_id), int(b.segment_id)), set()).add(int(b.t_in_s))
    free = lambda c, k: k not in held.get(c, ())  # noqa: E731
    if not free(start, 0):
        return None
    best: dict[tuple[int, int], float] = {(start, 0): 0.0}
    heap = [(0.0, start, 0)]
    while heap:
        cost, c, k = heapq.heappop(heap)
        if best[(c, k)] < cost:
            continue
        if c == goal:
            return cost  # cost counts steps, so it is arrival + penalties
        if k >= horizon:
            continue
        for v, step in [(c, 1.0)] + [(v, 1.0 + extra.get(v, 0.0)) for v in graph.successors(c)]:
            v = int(v)
            if not free(v, k + 1) or (v != c and k + 1 in moves.get((v, c), ())):
                continue  # v held during [k+1, k+2), or a swap with an agent going v -> c
            new = cost + step
            if new < best.get((v, k + 1), math.inf):
                best[(v, k + 1)] = new
                heapq.heappush(heap, (new, v, k + 1))
    return None


def test_the_penalised_search_is_optimal_against_a_time_expanded_reference() -> None:
    """Random small grids, other agents' plans in the table, random penalties on random cells:
    plan_sipp's arrival + penalties equals the time-expanded optimum on every instance."""
    rng = np.random.default_rng(7)
    checked = detours = 0
    for instance in range(40):
        blocked = generate("random_grid", seed=instance, width_cells=9, height_cells=7, density=0.2)
        graph = GridGraph(blocked)
        tasks = random_tasks(blocked, 7, seed=instance)
        table = OccupancyTable()
        for k, task in enumerate(tasks[1:]):
            other = plan_sipp(
                graph, table, agent_id=f"o{k}", start=_flat(graph, task.start_x, task.start_y),
                goal=_flat(graph, task.goal_x, task.goal_y), t_start_s=float(k % 3), speed=1.0, park_at_goal=False,
            )  # fmt: skip
            if other is not None:
                table.reserve_plan(other.agent_id, other.plan_id, other.windows)
        start, goal = _flat(graph, tasks[0].start_x, tasks[0].start_y), _flat(graph, tasks[0].goal_x, tasks[0].goal_y)
        ids = graph.segment_ids()
        extra = {int(s): float(rng.choice([0.5, 1.5, 4.0])) for s in rng.choice(ids, size=len(ids) // 3, replace=False)}
        args = dict(agent_id="me", start=start, goal=goal, t_start_s=0.0, speed=1.0, park_at_goal=False)
        plan = plan_sipp(graph, table, **args, extra_cost_s=extra)  # type: ignore[arg-type]
        expected = _reference_cost(graph, table, start, goal, extra, horizon=80)
        if expected is None:
            assert plan is None
            continue
        assert plan is not None
        assert plan.arrival_s + plan.penalty_s == pytest.approx(expected), instance
        checked += 1
        plain = plan_sipp(graph, table, **args)  # type: ignore[arg-type]
        detours += plain is not None and plain.segments != plan.segments
    assert checked >= 30 and detours >= 5


def test_the_tracker_follows_the_table_through_every_kind_of_change() -> None:
    """Random reserves, releases, expiries, a trimmed log and moving windows: the tracker's busy
    times equal a full read of the table every time, and it re-reads only when it must."""
    rng = np.random.default_rng(3)
    table = OccupancyTable(headway_s=0.0)
    tracker = DensityTracker(table, horizon_s=20.0, quantum_s=2.0)
    plans: list[str] = []
    now = 0.0
    for step in range(400):
        action = rng.choice(["reserve", "reserve", "release", "expire", "trim", "move", "query"])
        if action == "reserve":
            agent = f"a{int(rng.integers(0, 8))}"
            plan_id = f"p{step}"
            t, windows = now + float(rng.uniform(0.0, 15.0)), []
            for k in range(int(rng.integers(1, 6))):
                segment = int(rng.integers(0, 30)) * 10 + k  # distinct segments within a plan
                end = t + float(rng.uniform(0.5, 4.0))
                windows.append((segment, t, math.inf if k == 4 and rng.random() < 0.3 else end))
                t = end
            try:
                table.reserve_plan(agent, plan_id, windows)
                plans.append(plan_id)
            except Exception:  # a conflict: nothing was reserved
                pass
        elif action == "release" and plans:
            table.release_plan(plans.pop(int(rng.integers(0, len(plans)))))
        elif action == "expire":
            table.expire(now - 1.0)
        elif action == "trim":
            table.trim_log(table.version)
        elif action == "move":
            now += float(rng.uniform(0.0, 3.0))
        ignore = f"a{int(rng.integers(0, 8))}" if rng.random() < 0.5 else None
        got = tracker.busy(now, ignore_agent=ignore)
        expected = busy_time_s(table, t0_s=tracker.window_start(now), horizon_s=20.0, ignore_agent=ignore)
        expected = {s: v for s, v in expected.items() if v > 1e-9}
        assert set(got) == set(expected), step
        assert all(got[s] == pytest.approx(expected[s], abs=1e-6) for s in got), step
    assert 1 < tracker.rescans < 300  # re-reads on window moves and trimmed logs, not on every call
    graph = GridGraph(np.zeros((1, 300), dtype=np.bool_))
    lazy = trd_penalties(graph, table, t0_s=now, horizon_s=20.0, speed=1.0, weight=2.0, tracker=tracker)
    full = trd_penalties(graph, table, t0_s=tracker.window_start(now), horizon_s=20.0, speed=1.0, weight=2.0)
    assert dict(lazy) == pytest.approx(dict(full))
    with pytest.raises(ValueError, match="another table or horizon"):
        trd_penalties(graph, OccupancyTable(), t0_s=now, horizon_s=20.0, speed=1.0, weight=1.0, tracker=tracker)
    with pytest.raises(ValueError, match="quantum"):
        DensityTracker(table, horizon_s=20.0, quantum_s=30.0)


def test_penalties_are_computed_only_for_what_the_search_asks() -> None:
    """plan_sipp reads the lazy penalties with .get: a huge busy map costs only what is reached."""
    graph = GridGraph(np.zeros((1, 6), dtype=np.bool_))
    table = OccupancyTable()
    table.reserve_plan("o", "o", [(3, 10.0, 12.0)])
    extra = trd_penalties(graph, table, t0_s=0.0, horizon_s=20.0, speed=1.0, weight=1.0)
    assert dict(extra) == {3: pytest.approx(0.1)} and len(extra) == 1 and extra.density(4) == 0.0
    with pytest.raises(KeyError):
        extra[4]
    plan = plan_sipp(graph, table, agent_id="me", start=0, goal=5, t_start_s=0.0, speed=1.0, extra_cost_s=extra)
    assert plan is not None and plan.penalty_s == pytest.approx(0.1) and plan.arrival_s == 5.0
