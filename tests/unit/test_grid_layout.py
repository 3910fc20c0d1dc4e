"""traffic.grid_layout: cells as segments on sites whose aisles are one robot wide (issue 11).

On MovingAI warehouse-10-20-10-2-1, seeded one-cell-aisle warehouses and random grids: the layout
builds, the rule picks it for them and lanes for the wide maps, and fleets of 30-100 perfect
agents run their missions on it through the unchanged dispatcher (in-process, `fleet_run`) and
the unchanged traffic core (`TrafficController`, 0.5 s headway), judged by the independent
validator: no conflict, separation margin >= 0.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from corridor.maps import load_workspace
from corridor.traffic.agent_types import BUILTIN_TYPES, AgentSpec
from corridor.traffic.controller import Layout, TrafficController
from corridor.traffic.dispatcher import Dispatch, MissionParams
from corridor.traffic.events import MissionStarted, PlanToSend, StateArrived, Tick
from corridor.traffic.fleet_run import run_fleet
from corridor.traffic.fleet_types import TypedLayout, build_typed_layout
from corridor.traffic.grid_layout import build_grid_layout, choose_layout_kind, layout_choice
from corridor.traffic.mapgen import aisle_warehouse, cave, floor_plan, movingai_warehouse, random_grid
from corridor.traffic.motion import trajectory_of
from corridor.traffic.task_sim import run_service

SIM = BUILTIN_TYPES["sim"]


def test_the_generated_movingai_warehouse_has_the_benchmark_shape() -> None:
    blocked = movingai_warehouse()
    assert blocked.shape == (63, 161) and blocked[2:4, 26:36].all() and not blocked[4, 26:36].any()
    assert not blocked[1:-1, 1:26].any() and blocked[:, 0].all() and blocked[-1, :].all()


def free_of(blocked_top_first: np.ndarray) -> np.ndarray:
    """corridor's grid layout (row 0 at the bottom, True = free) of a row-0-on-top blocked grid."""
    return np.ascontiguousarray(~blocked_top_first[::-1])


@cache
def typed(name: str, seed: int, n_agents: int, radius: str = "sim") -> TypedLayout:
    maps = {"warehouse": movingai_warehouse, "aisles": lambda: aisle_warehouse(seed=seed),
            "random": lambda: random_grid(seed=seed)}  # fmt: skip
    grid = free_of(maps[name]())
    return build_typed_layout(grid, resolution_m=1.0, specs=[BUILTIN_TYPES[radius]], n_agents=n_agents, planners=False)


def lane_starts(lanes_layout: TypedLayout | Layout, n_agents: int, seed: int) -> dict[str, tuple[float, float]]:
    """Distinct seeded start positions on lane cells (where `Dispatcher.start` puts agents)."""
    lanes = [s for s, seg in lanes_layout.lanes.segments.items() if seg.kind == "lane"]
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(lanes), size=n_agents, replace=False)
    return {f"r{i + 1}": lanes_layout.lanes.midpoint(lanes[int(k)]) for i, k in enumerate(picks)}


# --- the layout ----------------------------------------------------------------------------------


def test_the_benchmark_warehouse_gets_a_grid_layout_with_docks_off_the_aisles() -> None:
    blocked = movingai_warehouse()
    assert blocked.shape == (63, 161) and int((~blocked).sum()) == 5699
    layout = typed("warehouse", 0, 100)
    assert layout.layout_kind == "grid" and layout.choice is not None and layout.choice.kind == "grid"
    lanes = layout.lanes
    assert len(lanes.segments) == 5699  # every free cell carries the robot (r + e <= 0.5 m)
    assert len(layout.docks) == 202  # 2n + 2, like the lane layout's docks
    free = free_of(blocked)
    for dock in layout.docks:
        (nxt,) = lanes.successors(dock)  # a spur: one way in and out, never a through route
        assert dock in lanes.successors(nxt)
        ((x, y),) = lanes.segments[dock].polyline_m
        col, row = int(x), int(y)
        assert free[row - 1 : row + 2, col - 1 : col + 2].all()  # open floor, not an aisle
    # one-cell aisles are lane cells (the dispatcher's start cells), both ways
    assert lanes.segments["c30_1"].kind == "lane"  # bottom row of the map, beside the first shelf
    assert set(lanes.successors("c30_1")) == {"c29_1", "c31_1"}
    aisle_cells = [s for s, seg in lanes.segments.items() if seg.kind == "lane"]
    assert len(aisle_cells) >= 2000
    # with every dock taken, the other cells are still connected
    through = [s for s in lanes.segments if s not in set(layout.docks)]
    seen, frontier = {through[0]}, [through[0]]
    while frontier:
        for nxt in lanes.successors(frontier.pop()):
            if nxt not in seen and nxt not in set(layout.docks):
                seen.add(nxt)
                frontier.append(nxt)
    assert len(seen) == len(through)
    assert all(not lanes.conflicting(s) for s in lanes.segments)  # 2r = 0.5 <= 1/sqrt(2): none needed


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seeded_one_cell_aisle_warehouses_and_random_grids_build(seed: int) -> None:
    for name in ("aisles", "random"):
        layout = typed(name, seed, 30)
        assert layout.layout_kind == "grid"
        assert len(layout.docks) == 62
        kinds = {seg.kind for seg in layout.lanes.segments.values()}
        assert kinds == {"lane", "junction"}
        assert sum(seg.kind == "lane" for seg in layout.lanes.segments.values()) >= 30


def test_a_map_that_cannot_carry_the_fleet_says_so() -> None:
    room = np.ones((7, 7), dtype=np.bool_)
    room[1:-1, 1:-1] = False  # a 5 x 5 room
    with pytest.raises(ValueError, match=r"room for \d+ grid docks.*a fleet of 30 needs 31"):
        build_grid_layout(free_of(room), resolution_m=1.0, robot_radius_m=0.25, navigation_error_m=0.1, n_agents=30)
    with pytest.raises(ValueError, match="does not fit a cell"):  # 0.5 m cells for a 0.25 m robot
        hall = load_workspace("hall")
        build_grid_layout(hall.free, resolution_m=0.5, robot_radius_m=0.25, navigation_error_m=0.05, n_agents=3)
    with pytest.raises(ValueError, match="layout_kind"):
        build_typed_layout(free_of(room), resolution_m=1.0, specs=[SIM], n_agents=1, layout_kind="cells")  # type: ignore[arg-type]


def test_the_lanes_flag_keeps_the_lane_layout_and_its_error() -> None:
    blocked = aisle_warehouse(seed=0, shelf_columns=4, shelf_rows=8, margin_cells=4)
    grid = free_of(blocked)
    # bays beside two-way lanes only (16 measured; was 0 before those): still too few for 20 agents
    with pytest.raises(ValueError, match=r"the map has room for 1?\d docks, a fleet of 20 needs 21"):
        build_typed_layout(grid, resolution_m=1.0, specs=[SIM], n_agents=20, planners=False, layout_kind="lanes")
    auto = build_typed_layout(grid, resolution_m=1.0, specs=[SIM], n_agents=20, planners=False)
    assert auto.layout_kind == "grid" and len(auto.docks) >= 21
    hall = load_workspace("hall")
    lanes = build_typed_layout(hall.free, resolution_m=0.5, specs=[SIM], n_agents=3, planners=False)
    flagged = build_typed_layout(
        hall.free, resolution_m=0.5, specs=[SIM], n_agents=3, planners=False, layout_kind="lanes"
    )
    assert lanes.layout_kind == flagged.layout_kind == "lanes"
    assert set(lanes.lanes.segments) == set(flagged.lanes.segments) and lanes.docks == flagged.docks


# --- the rule ------------------------------------------------------------------------------------


def test_the_rule_picks_grid_for_one_cell_aisles_and_lanes_for_wide_maps() -> None:
    grid_maps = {"warehouse-10-20-10-2-1": movingai_warehouse()}
    grid_maps |= {f"aisle_warehouse seed {s}": aisle_warehouse(seed=s) for s in (0, 1, 2)}
    grid_maps |= {f"random_grid seed {s}": random_grid(seed=s) for s in (0, 1)}
    for name, blocked in grid_maps.items():
        choice = layout_choice(free_of(blocked), resolution_m=1.0, spec=SIM)
        assert choice.kind == "grid" and choice.grid_fits and choice.narrow_share > 0.9, (name, choice)
    lane_maps = {
        "aisle_warehouse, 3-cell aisles": (
            aisle_warehouse(seed=0, shelf_columns=5, shelf_length=6, aisle_cells=3),
            1.0,
        ),
        "cave": (cave(seed=1), 1.0),
        "floor_plan": (floor_plan(seed=1), 1.0),
    }
    for name in ("hall", "rooms", "warehouse"):  # 0.5 m cells: a one-cell aisle holds no robot
        workspace = load_workspace(name)
        lane_maps[name] = (workspace.occupied[::-1], workspace.resolution_m)
    for name, (blocked, res) in lane_maps.items():
        for spec in (SIM, BUILTIN_TYPES["large"]):
            assert choose_layout_kind(free_of(blocked), resolution_m=res, spec=spec) == "lanes", (name, spec.name)


# --- the motion model on cells -------------------------------------------------------------------


def test_a_step_aside_into_an_aisle_cell_stays_in_the_cells_of_its_windows() -> None:
    layout = typed("warehouse", 0, 100)
    lanes = layout.lanes
    junction, lane = "c36_1", "c36_2"  # an aisle crossing on the bottom row, the vertical aisle above it
    assert lanes.segments[junction].kind == "junction" and lanes.segments[lane].kind == "lane"
    windows = [
        ("c35_1", 0.0, 1.0),
        (junction, 1.0, 2.0),
        (lane, 2.0, 4.0),
        (junction, 4.0, 5.0),
        ("c37_1", 5.0, math.inf),
    ]
    times, points = trajectory_of(lanes, windows, 1.0)
    for segment, t_in, t_out in windows:
        (cx, cy) = lanes.midpoint(segment)
        inside = (times > t_in + 1e-6) & (times < min(t_out, times[-1] + 1.0) - 1e-6)
        assert inside.any()
        gap = np.abs(points[inside] - [cx, cy])
        assert (gap <= 0.5 + 1e-9).all(), (segment, points[inside])  # within the cell
        assert (gap.min(axis=1) <= 1e-9).all()  # and on its cross (centre to face midpoints)
    in_lane = points[(times > 2.0) & (times < 4.0)]
    assert 2.3 <= in_lane[:, 1].max() <= 2.5  # it steps into the aisle cell and back (was: across it)


# --- fleets --------------------------------------------------------------------------------------


def test_one_hundred_agents_on_the_benchmark_warehouse() -> None:
    layout = typed("warehouse", 0, 100)
    positions = lane_starts(layout, 100, seed=3)
    run = run_fleet(layout, type_of=dict.fromkeys(positions, "sim"), positions=positions, missions_per_agent=1)
    assert run.failure is None, run.failure
    assert run.missions_completed == 100 and run.conflicts == 0
    assert run.min_separation_margin_m >= 0.0


@pytest.mark.parametrize(("name", "seed", "n_agents"), [("aisles", 0, 60), ("aisles", 1, 60), ("random", 2, 50)])
def test_fleets_on_seeded_grids(name: str, seed: int, n_agents: int) -> None:
    layout = typed(name, seed, n_agents)
    positions = lane_starts(layout, n_agents, seed=seed)
    run = run_fleet(
        layout, type_of=dict.fromkeys(positions, "sim"), positions=positions, missions_per_agent=2, seed=seed
    )
    assert run.failure is None, run.failure
    assert run.missions_completed == 2 * n_agents and run.conflicts == 0
    assert run.min_separation_margin_m >= 0.0


def test_large_agents_on_one_cell_aisles() -> None:
    layout = typed("aisles", 2, 40, "large")  # r = 0.3 m: 2r <= 1/sqrt(2), still no conflicts between cells
    positions = lane_starts(layout, 40, seed=5)
    run = run_fleet(layout, type_of=dict.fromkeys(positions, "large"), positions=positions, missions_per_agent=2)
    assert run.failure is None and run.conflicts == 0 and run.min_separation_margin_m >= 0.0


def test_robots_too_big_for_neighbouring_cells_get_conflicts_and_keep_apart() -> None:
    grid = free_of(aisle_warehouse(seed=1))
    layout = build_grid_layout(grid, resolution_m=1.0, robot_radius_m=0.4, navigation_error_m=0.04, n_agents=20,
                               planner=False)  # fmt: skip
    lanes = layout.lanes
    assert set(lanes.conflicting("c1_1")) >= {"c2_1", "c2_2", "c1_2"}  # neighbours and diagonals
    typed_like = TypedLayout(
        specs={"big": AgentSpec(name="big", radius_m=0.4)}, areas={}, shrink={}, planners={},
        shared_an=layout.an, shared_planner=layout.planner, lanes=lanes, lane_error_m=0.04, docks=layout.docks,
        grid=grid.astype(np.int8), accessibility={}, layout_kind="grid",
    )  # fmt: skip
    positions = lane_starts(layout, 20, seed=1)
    run = run_fleet(typed_like, type_of=dict.fromkeys(positions, "big"), positions=positions, missions_per_agent=2)
    assert run.failure is None, run.failure
    assert run.conflicts == 0 and run.min_separation_margin_m >= 0.0


def test_the_traffic_core_runs_a_grid_layout_with_its_headway() -> None:
    """The real core (`TrafficController`: 0.5 s headway, lateness, executed motion from reports)
    on a `build_grid_layout` Layout, perfect agents reporting every second."""
    grid = free_of(aisle_warehouse(seed=4))
    layout = build_grid_layout(grid, resolution_m=1.0, robot_radius_m=0.25, navigation_error_m=0.1, n_agents=30,
                               planner=False)  # fmt: skip
    assert layout.planner.plan((3.5, 3.5), (119.5, 50.5), mode="safe").report.length_m > 100
    positions = lane_starts(layout, 30, seed=4)
    controller = TrafficController(
        layout=layout, agent_ids=sorted(positions), params=MissionParams(missions_per_agent=2, seed=4),
        robot_radius_m=0.25,
    )  # fmt: skip
    current: dict[str, Dispatch] = {}

    def take(outputs: list[object]) -> None:
        current.update({o.dispatch.agent_id: o.dispatch for o in outputs if isinstance(o, PlanToSend)})

    take(controller.handle(MissionStarted(positions=positions, now_s=0.0)))
    t = 0.0
    while t < 2000.0 and not controller.finished:
        t += 1.0
        for agent_id, d in sorted(current.items()):
            x = float(np.interp(t, d.times_s, d.points_m[:, 0]))
            y = float(np.interp(t, d.times_s, d.points_m[:, 1]))
            parked = t >= d.times_s[-1] and math.isinf(d.windows[-1][2])
            state = StateArrived(
                agent_id=agent_id, t_s=t, now_s=t, x_m=x, y_m=y, mode="parked" if parked else "executing",
                plan_id=d.plan_id,
            )  # fmt: skip
            take(controller.handle(state))
        take(controller.handle(Tick(now_s=t)))
    summary = controller.summary(t)
    assert summary.missions_completed == 60 and summary.agents_unfinished == () and summary.agents_stuck == ()
    assert summary.conflicts == 0 and summary.min_separation_margin_m >= 0.0


def test_agents_on_junction_and_dock_cells_start_from_their_own_cell() -> None:
    # 300 robots on the benchmark warehouse: start poses fill junction and dock cells too, and the
    # core held each one's nearest *lane* cell instead, so its first plan began a cell away from it
    # (the simulated robot jumped 1 m onto it; a real one would drive there unplanned)
    grid = free_of(aisle_warehouse(seed=4))
    layout = build_grid_layout(grid, resolution_m=1.0, robot_radius_m=0.25, navigation_error_m=0.1, n_agents=12,
                               planner=False)  # fmt: skip
    kinds = {"junction": [], "dock": [], "lane": []}
    for segment_id, segment in layout.lanes.segments.items():
        kind = "dock" if str(segment_id).startswith("dock:") else segment.kind
        kinds[kind].append(segment_id)
    rng = np.random.default_rng(4)
    chosen = [str(s) for kind in ("junction", "dock", "lane") for s in rng.choice(kinds[kind], 4, replace=False)]
    positions = {f"r{i + 1}": layout.lanes.midpoint(s) for i, s in enumerate(chosen)}
    controller = TrafficController(
        layout=layout, agent_ids=sorted(positions), params=MissionParams(missions_per_agent=1, seed=4),
        robot_radius_m=0.25,
    )  # fmt: skip
    controller.handle(MissionStarted(positions=positions, now_s=0.0))
    for agent_id, segment in zip(positions, chosen, strict=True):
        agent = controller.dispatcher.agents[agent_id]
        assert agent.segment == segment or agent.dispatch is not None
        held = {str(r.segment_id) for r in controller.dispatcher.table.reservations(agent_id=agent_id)}
        assert segment in held, (agent_id, segment, sorted(held)[:3])
        if agent.dispatch is not None:
            assert np.allclose(agent.dispatch.points_m[0], positions[agent_id]), agent_id


def test_a_site_of_aisles_only_gets_aisle_docks_that_keep_it_connected() -> None:
    # margins of two cells: no dead end, no open floor; the docks are aisle cells that cut no part off
    grid = free_of(aisle_warehouse(seed=0, shelf_columns=4, shelf_rows=8, margin_cells=2))
    layout = build_typed_layout(grid, resolution_m=1.0, specs=[SIM], n_agents=20, planners=False)
    assert layout.layout_kind == "grid" and len(layout.docks) == 21
    lanes, docks = layout.lanes, set(layout.docks)
    through = [s for s in lanes.segments if s not in docks]
    seen, frontier = {through[0]}, [through[0]]
    while frontier:
        for nxt in lanes.successors(frontier.pop()):
            if nxt not in seen and nxt not in docks:
                seen.add(nxt)
                frontier.append(nxt)
    assert len(seen) == len(through)
    positions = lane_starts(layout, 20, seed=6)
    run = run_fleet(layout, type_of=dict.fromkeys(positions, "sim"), positions=positions, missions_per_agent=2)
    assert run.failure is None, run.failure
    assert run.conflicts == 0 and run.min_separation_margin_m >= 0.0


def test_the_task_service_runs_on_a_grid_layout() -> None:
    """Serving mode (tasks of two dock stops, assignment by planned arrival, idle agents parked on
    free docks) on the unchanged core, in-process (`task_sim.run_service`)."""
    grid = free_of(aisle_warehouse(seed=3))
    layout = build_grid_layout(grid, resolution_m=1.0, robot_radius_m=0.25, navigation_error_m=0.1, n_agents=30,
                               planner=False)  # fmt: skip
    run = run_service(layout, n_agents=30, rate_per_min=20.0, duration_s=300.0, seed=3)
    assert run.failure is None, run.failure
    assert run.done >= 30 and run.failed == 0 and run.refused == 0
    assert run.conflicts == 0 and run.min_separation_margin_m >= 0.0


@pytest.mark.parametrize("seed", [1, 5])
def test_the_quick_reachability_check_agrees_with_a_full_graph_search(seed: int) -> None:
    """`Dispatcher._may_reach` (best first along the cached time to the goal) says a goal is
    reachable exactly when a plain search of the lane graph without the segments held to ∞ (and
    those in conflict with them) finds a way, on a one-cell-aisle warehouse with walls of parked
    agents."""
    import networkx as nx

    from corridor.traffic.dispatcher import Dispatcher
    from corridor.traffic.occupancy import OccupancyTable

    layout = build_grid_layout(free_of(aisle_warehouse(seed=seed)), resolution_m=1.0, robot_radius_m=0.25,
                               navigation_error_m=0.1, n_agents=8, planner=False)  # fmt: skip
    lanes = layout.lanes
    ids = sorted(lanes.segments)
    rng = np.random.default_rng(seed)
    agents = [f"p{k}" for k in range(len(lanes.segments) // 6)]
    params = MissionParams(seed=seed)
    d = Dispatcher(lanes=lanes, table=OccupancyTable(headway_s=params.table_headway_s), docks=list(layout.docks),
                   agent_ids=["a", *agents], params=params)  # fmt: skip
    walls = [ids[int(k)] for k in rng.choice(len(ids), size=len(agents), replace=False)]
    for agent_id, segment in zip(agents, walls, strict=True):
        d.table.reserve_plan(agent_id, f"{agent_id}.h", [(segment, 0.0, math.inf)])
    blocked = set(walls) | {str(c) for s in walls for c in lanes.conflicting(s)}
    graph = nx.DiGraph()
    graph.add_nodes_from(s for s in ids if s not in blocked)
    graph.add_edges_from((s, t) for s in ids for t in lanes.successor_ids(s) if s not in blocked and t not in blocked)
    agent = d.agents["a"]
    answers = []
    for _ in range(40):
        start, goal = (ids[int(k)] for k in rng.choice(len(ids), size=2, replace=False))
        agent.goal = goal
        expected = start in graph and goal in graph and nx.has_path(graph, start, goal)
        assert d._may_reach(agent, start, 10.0) == expected, (start, goal)
        answers.append(expected)
    assert any(answers) and not all(answers)  # both answers were asked for
