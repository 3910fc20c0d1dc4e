"""traffic.docks: where bays go. Their ways (lane → gate → bay) keep the agents' clearance from the
true obstacles and one diameter from every segment the gate is not in conflict with, on the seeded
map families at 1 m cells (where the AN polygon and its clearance field are coarsest)."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import shapely

from corridor.traffic.agent_types import BUILTIN_TYPES
from corridor.traffic.docks import WAY_TOLERANCE_M, way_keeps_margin
from corridor.traffic.fleet_run import run_fleet
from corridor.traffic.fleet_types import TypedLayout, build_typed_layout
from corridor.traffic.geometry import densify
from corridor.traffic.mapgen import aisle_warehouse, as_workspace, generate
from corridor.traffic.navarea import AgentType, area_from_workspace
from corridor.traffic.obstacle_margin import distance_to_obstacles
from corridor.traffic.robot import start_poses
from corridor.traffic.world import Workspace

SIM = BUILTIN_TYPES["sim"]

# the 4 m-aisle warehouse of tests/integration/test_fleet_scale.py, smaller; and the map families
# (random_grid has no corridor of two lanes: its bays lie beside single two-way lanes)
WAREHOUSE_4M = dict(shelf_columns=4, shelf_rows=5, shelf_length=6, shelf_depth=2, aisle_cells=4, margin_cells=4)
CASES = [
    ("warehouse-4m", 0),
    ("warehouse-4m", 1),
    ("floor_plan", 1),
    ("floor_plan", 2),
    ("cave", 1),
    ("cave", 2),
    ("cave", 3),
    ("random_grid", 1),
    ("random_grid", 2),
]


# the default 1-cell aisles (1 m at 1 m cells), smaller; its lane layout ("auto" takes the grid)
WAREHOUSE_1CELL = dict(shelf_columns=4, shelf_rows=8)


@cache
def workspace(family: str, seed: int) -> Workspace:
    if family == "warehouse-4m":
        blocked = aisle_warehouse(seed=seed, **WAREHOUSE_4M)
    elif family == "warehouse-1cell":
        blocked = aisle_warehouse(seed=seed, **WAREHOUSE_1CELL)
    elif family == "floor_plan":
        blocked = generate(family, seed=seed, width_cells=80, height_cells=60)
    else:
        blocked = generate(family, seed=seed)
    return as_workspace(blocked, name=f"{family}-{seed}", resolution_m=1.0)


@cache
def layout(family: str, seed: int, n_agents: int = 6) -> TypedLayout:
    grid = np.where(workspace(family, seed).free, 1, -1).astype(np.int8)
    return build_typed_layout(
        grid, resolution_m=1.0, specs=[SIM], n_agents=n_agents, planners=False, docks_required=False,
        layout_kind="lanes",
    )  # fmt: skip


def ways(typed: TypedLayout) -> list[tuple[str, str, str, np.ndarray]]:
    """(gate, before, after, way (2, 2): the lane boundary → the bay) of every dock."""
    lanes = typed.lanes
    found = []
    for dock in typed.docks:
        (gate,) = lanes.successors(dock)
        # the lane segments beside it (both ways on a two-way lane), and its bay
        before, after = (s for s in lanes.conflicting(gate) if s != dock)
        assert set(lanes.successors(gate)) - {dock} <= {before, after}
        assert after in lanes.successors(gate) and gate in lanes.successors(before)
        a, b = lanes.segments[str(before)].polyline_m, lanes.segments[str(after)].polyline_m
        boundary = min((a[0], a[-1]), key=lambda end: min(np.hypot(*(end - b[0])), np.hypot(*(end - b[-1]))))
        found.append((str(gate), str(before), str(after), np.array([boundary, lanes.segments[dock].polyline_m[0]])))
    return found


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_dock_ways_keep_the_clearance_from_the_true_obstacles(family: str, seed: int) -> None:
    typed, truth = layout(family, seed), workspace(family, seed)
    assert typed.docks
    an = typed.shared_an
    for gate, _, _, way in ways(typed):
        dense = densify(way, step_m=0.05)
        # the way runs from the lane through the gate's node (its midpoint) to the bay
        assert np.allclose(typed.lanes.segments[gate].polyline_m[0], way.mean(axis=0))
        need = SIM.radius_m + an.error_points(dense) - WAY_TOLERANCE_M
        assert np.all(distance_to_obstacles(truth, dense) >= need), (gate, way.tolist())


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_dock_ways_keep_a_diameter_from_every_segment_the_gate_does_not_conflict_with(family: str, seed: int) -> None:
    typed = layout(family, seed)
    lanes = typed.lanes
    assert lanes.agent_diameter_m == 2 * SIM.radius_m
    geometry = {}
    for segment_id, segment in lanes.segments.items():
        if str(segment_id).startswith(("gate:", "dock:")):
            continue
        if segment.kind == "lane":
            geometry[segment_id] = shapely.LineString(segment.polyline_m)
        else:  # a junction: where its crossings run
            legs = lanes.crossing_legs(segment_id)
            geometry[segment_id] = shapely.MultiLineString(list(legs)) if legs else shapely.Point(segment.polyline_m[0])
    for gate, before, after, way in ways(typed):
        bays = {s for s in lanes.successors(gate) if str(s).startswith("dock:")}
        assert set(lanes.conflicting(gate)) == {before, after, *bays} and len(bays) == 1  # and its bay
        line = shapely.LineString(way)
        for segment_id, shape in geometry.items():
            if segment_id not in (before, after):
                assert line.distance(shape) >= lanes.agent_diameter_m - WAY_TOLERANCE_M, (gate, segment_id)


def test_the_exact_way_check_rejects_a_bay_beside_a_shelf_end_that_the_an_polygon_admits() -> None:
    # The measured case of the 4 m-aisle warehouse: 1 m cells, a bay 0.17 m from a shelf's end face
    # at a cell-centre row. The AN polygon holds it; the true distance is 0.17 m < r.
    occupied = np.zeros((12, 12), dtype=np.bool_)
    occupied[5:7, 6:10] = True  # a shelf: x in [6, 10], y in [5, 7]
    truth = Workspace(name="shelf", occupied=occupied, resolution_m=1.0)
    kind = AgentType(radius_m=0.25, absolute_error_m=0.03, relative_error=0.0, corner_error_m=0.0)
    an = area_from_workspace(truth, kind)
    way = np.array([[5.83, 7.53], [5.83, 5.5]])  # from a lane above the shelf down beside its end
    bay = way[-1:]
    assert float(distance_to_obstacles(truth, bay)[0]) == pytest.approx(0.17)
    assert an.contains(5.83, 5.5)  # the AN polygon reaches the obstacle's face on 1 m cells
    # the AN's clearance is exact (the field interpolated between cell centres read >= r + e here)
    assert float(an.clearance_points(bay)[0]) == pytest.approx(0.17)
    assert not an.keeps_margin(way, 0.25)
    assert not way_keeps_margin(an, 0.25)(way)
    assert way_keeps_margin(an, 0.25)(way - np.array([0.5, 0.0]))  # 0.67 m from the face: clear


def test_fifty_agents_on_a_4m_aisle_warehouse_keep_the_true_obstacles_away() -> None:
    # issue 14's check in process (tests/integration/test_fleet_scale.py runs it over Zenoh): was
    # 50/50 missions, 0 conflicts, obstacle margin -0.083 m (bays beside shelf ends)
    blocked = aisle_warehouse(
        seed=0, shelf_columns=5, shelf_rows=11, shelf_length=6, shelf_depth=2, aisle_cells=4, margin_cells=4
    )
    truth = as_workspace(blocked, name="warehouse-4m-aisles", resolution_m=1.0)
    grid = np.where(truth.free, 1, -1).astype(np.int8)
    typed = build_typed_layout(grid, resolution_m=1.0, specs=[SIM], n_agents=50, planners=False)
    ids = [f"r{i + 1}" for i in range(50)]
    poses = start_poses(truth, n_agents=50, seed=0, radius_m=SIM.radius_m)
    positions = {a: (p.x_m, p.y_m) for a, p in zip(ids, poses, strict=True)}
    run = run_fleet(typed, type_of=dict.fromkeys(ids, "sim"), positions=positions, missions_per_agent=1, truth=truth)
    assert run.failure is None, run.failure
    assert run.missions_completed == 50 and run.conflicts == 0
    assert run.obstacle is not None and run.obstacle.min_margin_m >= 0.0
    assert run.min_separation_margin_m >= 0.0


@pytest.mark.parametrize(("family", "seed"), [*CASES, ("warehouse-1cell", 1)])
def test_lanes_and_crossing_legs_keep_the_clearance_from_the_true_obstacles(family: str, seed: int) -> None:
    # Everything else an agent drives (lane lines, lane changes' sideways steps lie between them,
    # junction crossings through the node): radius + e(x) from the true obstacles. Was (README,
    # 'Known defects'): single lanes 0.234 m (floor_plan seed 2) and 0.25 m (through a shelf corner
    # of the 1-cell-aisle warehouse) inside the radius, a crossing leg of cave seed 1 0.242 m.
    typed, truth = layout(family, seed), workspace(family, seed)
    an, lanes = typed.shared_an, typed.lanes
    assert not lanes.unfit
    pieces = [s.polyline_m for s in lanes.segments.values() if s.kind == "lane"]
    legs = [leg for s in lanes.segment_ids() for leg in lanes.crossing_legs(str(s))]
    assert any(len(lanes.crossing_legs(str(s))) >= 3 for s in lanes.segment_ids())
    for points in pieces + legs:
        dense = densify(points, step_m=0.05)
        need = SIM.radius_m + an.error_points(dense) - WAY_TOLERANCE_M
        assert np.all(distance_to_obstacles(truth, dense) >= need), points.tolist()


@pytest.mark.parametrize(("family", "seed"), [("warehouse-1cell", 1), ("cave", 1), ("random_grid", 2)])
def test_fleets_on_1m_cell_maps_keep_the_true_obstacles_away(family: str, seed: int) -> None:
    # was: the 1-cell-aisle warehouse seed 1, 4 agents: "r1 came 0.250 m into a true obstacle";
    # cave seed 1, 6 agents: 0.019 m. random_grid: its bays beside two-way lanes (seed 1 is not
    # here: 1 conflict away from the docks, two agents crossing one lane end at j:0 at one instant,
    # where 9 corridors leave the node along one line)
    typed, truth = layout(family, seed), workspace(family, seed)
    n = min(6, len(typed.docks) - 1)
    ids = [f"r{i + 1}" for i in range(n)]
    poses = start_poses(truth, n_agents=n, seed=0, radius_m=SIM.radius_m)
    positions = {a: (p.x_m, p.y_m) for a, p in zip(ids, poses, strict=True)}
    run = run_fleet(typed, type_of=dict.fromkeys(ids, "sim"), positions=positions, missions_per_agent=1, truth=truth)
    assert run.failure is None, run.failure
    assert run.missions_completed == n and run.conflicts == 0
    assert run.obstacle is not None and run.obstacle.min_margin_m >= 0.0


def test_the_core_layout_keeps_dock_ways_clear_of_the_true_obstacles() -> None:
    from corridor.maps import load_workspace
    from corridor.traffic.controller import build_layout

    truth = load_workspace("warehouse")
    core = build_layout(
        np.where(truth.free, 1, -1).astype(np.int8), resolution_m=truth.resolution_m, robot_radius_m=0.25,
        navigation_error_m=0.1, segment_length_m=1.0, n_agents=6,
    )  # fmt: skip
    for dock in core.docks:
        (gate,) = core.lanes.successors(dock)
        bay, middle = core.lanes.segments[dock].polyline_m[0], core.lanes.segments[str(gate)].polyline_m[0]
        dense = densify(np.array([2 * middle - bay, bay]), step_m=0.05)
        assert np.all(distance_to_obstacles(truth, dense) >= 0.25 + core.an.error_points(dense) - WAY_TOLERANCE_M), dock


def test_bays_beside_a_single_two_way_lane_are_entered_and_left_both_ways() -> None:
    # random_grid's corridors hold one two-way lane each: its bays are reached from either side
    typed = layout("random_grid", 1)
    lanes = typed.lanes
    assert len(typed.docks) >= 7
    for dock in typed.docks:
        (gate,) = lanes.successors(dock)
        before, after = (s for s in lanes.conflicting(gate) if s != dock)
        assert lanes.segments[before].direction == "both"
        assert set(lanes.successors(gate)) == {dock, before, after}
        assert gate in lanes.successors(before) and gate in lanes.successors(after)


@pytest.mark.parametrize(("family", "seed"), [("warehouse-4m", 0), ("cave", 1)])
def test_maps_with_room_beside_one_way_lanes_get_no_two_way_bays(family: str, seed: int) -> None:
    # the one-way candidates come first: the layouts that had enough of them stay as they were
    typed = layout(family, seed)
    lanes = typed.lanes
    assert len(typed.docks) == 14
    for dock in typed.docks:
        (gate,) = lanes.successors(dock)
        before, _ = (s for s in lanes.conflicting(gate) if s != dock)
        assert lanes.segments[before].direction != "both"
