"""A mixed fleet on one shared lane graph, in-process: missions done, no conflict, margins >= 0."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
import pytest

from corridor.maps import load_workspace
from corridor.traffic.agent_types import BUILTIN_TYPES, parse_mix
from corridor.traffic.exploration import ExplorationConfig, run_exploration
from corridor.traffic.fleet_run import place_agents, run_fleet
from corridor.traffic.fleet_types import TypedLayout, build_typed_layout, lane_keeps_margin
from corridor.traffic.map_error import map_quality
from corridor.traffic.mapgen import aisle_warehouse
from corridor.traffic.pfmap import project_free
from corridor.traffic.robot import start_poses
from corridor.traffic.world import Workspace


def test_mixed_fleet_on_the_true_map() -> None:
    workspace = load_workspace("rooms")
    mix = parse_mix("small:3,large:2")
    ids = [f"r{i + 1}" for i in range(mix.n_agents)]
    type_of = mix.assign(ids)
    layout = build_typed_layout(
        ~workspace.occupied, resolution_m=workspace.resolution_m,
        specs=[BUILTIN_TYPES[name] for name in mix.type_names], n_agents=mix.n_agents, planners=False,
    )  # fmt: skip
    assert set(layout.areas) == {"small", "large"}
    assert layout.lanes.lane_width_m >= 2 * BUILTIN_TYPES["large"].radius_m + 2 * layout.lane_error_m - 1e-9
    assert all(len(layout.docks_for(name)) == len(layout.docks) for name in layout.areas)
    assert all(access.is_accessible and not access.narrow_gaps for access in layout.accessibility.values())
    # every lane keeps the biggest radius plus e(x) from the walls, and a line through a wall does not
    radius = BUILTIN_TYPES["large"].radius_m
    for segment in layout.lanes.segments.values():
        if segment.kind == "lane":
            assert lane_keeps_margin(layout.shared_an, segment.polyline_m, radius)
    assert not lane_keeps_margin(layout.shared_an, np.array([[0.1, 0.1], [workspace.width_m - 0.1, 0.1]]), radius)
    poses = start_poses(workspace, n_agents=mix.n_agents, seed=2, radius_m=0.3)
    run = run_fleet(
        layout, type_of=type_of, positions={a: (p.x_m, p.y_m) for a, p in zip(ids, poses, strict=True)},
        missions_per_agent=2, truth=workspace,
    )  # fmt: skip
    assert run.failure is None, run.failure
    assert run.missions_completed == 10 and run.conflicts == 0
    assert run.obstacle is not None and set(run.obstacle.per_type_m) == {"small", "large"}
    assert run.obstacle.min_margin_m >= 0.0
    assert run.min_separation_margin_m >= 0.0


def _run_from_start_poses(workspace: Workspace, layout: TypedLayout, n: int, seed: int) -> Any:
    """`n` agents of type sim from seeded start poses, 3 missions each, in process."""
    ids = [f"r{i + 1}" for i in range(n)]
    poses = start_poses(workspace, n_agents=n, seed=seed, radius_m=0.3)
    positions = {a: (p.x_m, p.y_m) for a, p in zip(ids, poses, strict=True)}
    return run_fleet(
        layout, type_of=dict.fromkeys(ids, "sim"), positions=positions, missions_per_agent=3, seed=seed,
        truth=workspace,
    )  # fmt: skip


def _explore(workspace: Workspace, config: ExplorationConfig) -> tuple[Any, Any, Any]:
    """Exploration in process, then the host's projected free grid and the map quality."""
    result = run_exploration(workspace, config)
    snapshot = result.snapshot
    grid = project_free(snapshot, threshold=config.pf.free_threshold, obstacle_share_max=config.pf.obstacle_share_max)
    quality = map_quality(
        visited=snapshot.visited, obstacle_evidence=snapshot.obstacle_evidence, eta=config.pf.eta,
        radius_cells=config.pf.association_radius_cells,
    )  # fmt: skip
    return result, grid, quality


def test_explored_map_layout_keeps_the_true_obstacles_away() -> None:
    # was: 4 of 6 agents deadlocked, waiting for each other on one-lane corridors (README, 'Known
    # defects': waiting agents in one-lane aisles); two of its bays' ways ran closer than r + e(x) to
    # unknown cells and are no longer placed (traffic.docks), and with the bays the goals changed.
    # Gridlocks of waiting agents are now broken (traffic.gridlock, the tests below).
    workspace = load_workspace("hall")
    result, grid, quality = _explore(workspace, ExplorationConfig(steps=20))
    mix = parse_mix("small:4,large:2")
    ids = [f"r{i + 1}" for i in range(6)]
    layout = build_typed_layout(
        grid, resolution_m=workspace.resolution_m, specs=[BUILTIN_TYPES[n] for n in mix.type_names], n_agents=6,
        quality=quality, planners=False,
    )  # fmt: skip
    report = layout.shrink["large"]
    assert report.shrink_sensing_m2 > 0 and report.shrink_map_m2 > 0
    # The AN built on the explored map lies in the true free space, its margin kept.
    an = layout.areas["large"]
    rows, cols = np.nonzero(an.mask)
    assert not workspace.occupied[rows, cols].any()
    positions = {a: (result.trajectories[a][-1].x_m, result.trajectories[a][-1].y_m) for a in ids}
    run = run_fleet(layout, type_of=mix.assign(ids), positions=positions, missions_per_agent=1, truth=workspace)
    assert run.failure is None, run.failure
    assert run.obstacle is not None and run.obstacle.min_margin_m >= 0.0


def test_a_deadlock_of_waiting_agents_is_broken_by_another_dock() -> None:
    """Warehouse, 30 agents × 3 missions: before deadlocks were broken, seeds 1, 2 and 5 ended with
    6-12 agents waiting for each other in one-lane aisles (all marked stuck)."""
    workspace = load_workspace("warehouse")
    layout = build_typed_layout(
        ~workspace.occupied, resolution_m=workspace.resolution_m, specs=[BUILTIN_TYPES["sim"]], n_agents=30,
        planners=False, docks_required=False,
    )  # fmt: skip
    for seed in (1, 2, 5):
        run = _run_from_start_poses(workspace, layout, 30, seed)
        assert run.agents_stuck == () and run.missions_completed == 90, (seed, run)
        assert run.conflicts == 0 and run.min_separation_margin_m >= 0


@pytest.mark.parametrize("seed", [4, 7])
def test_a_gridlock_of_more_agents_than_docks_is_broken_by_stepping_aside(seed: int) -> None:
    """Warehouse, 40 agents × 3 missions on 36 docks: before gridlocks were broken every seed 1-7
    ended with all 40 agents waiting (20-36 missions done): no free dock left, agents without one
    waiting on one-way lanes in front of the last free docks, done agents holding docks forever."""
    workspace = load_workspace("warehouse")
    layout = build_typed_layout(
        ~workspace.occupied, resolution_m=workspace.resolution_m, specs=[BUILTIN_TYPES["sim"]], n_agents=40,
        planners=False, docks_required=False,
    )  # fmt: skip
    assert len(layout.docks) < 40  # the case: more agents than docks
    run = _run_from_start_poses(workspace, layout, 40, seed)
    assert run.failure is None, (seed, run.failure)
    assert run.agents_stuck == () and run.missions_completed == 120, (seed, run)
    assert run.replans > 0  # it did step aside (a step is a re-plan)
    assert run.conflicts == 0 and run.min_separation_margin_m >= 0


def test_a_gridlock_on_one_cell_aisles_is_broken() -> None:
    """A generated one-cell-aisle warehouse (grid layout, 21 docks) with 24 agents × 3 missions:
    before, every map seed 0-2 ended with all agents stuck after 18-21 missions."""
    grid = np.ascontiguousarray(~aisle_warehouse(seed=1, shelf_columns=4, shelf_rows=8, margin_cells=2)[::-1])
    layout = build_typed_layout(
        grid, resolution_m=1.0, specs=[BUILTIN_TYPES["sim"]], n_agents=20, planners=False, docks_required=False
    )
    assert layout.layout_kind == "grid" and len(layout.docks) < 24
    lanes = [s for s, seg in layout.lanes.segments.items() if seg.kind == "lane"]
    picks = np.random.default_rng(1).choice(len(lanes), size=24, replace=False)
    positions = {f"r{i + 1}": layout.lanes.midpoint(lanes[int(k)]) for i, k in enumerate(picks)}
    run = run_fleet(layout, type_of=dict.fromkeys(positions, "sim"), positions=positions, missions_per_agent=3, seed=1)
    assert run.failure is None, run.failure
    assert run.missions_completed == 72 and run.conflicts == 0 and run.min_separation_margin_m >= 0


def _explored_floor_plan(steps: int = 20) -> tuple[Workspace, TypedLayout, dict[str, tuple[float, float]]]:
    """The `floor` row of `corridor bench navigation` (seed 0, `few`): its AN falls into parts."""
    from corridor.traffic.mapgen import as_workspace, floor_plan

    workspace = as_workspace(floor_plan(seed=0, door_cells=(3, 5)), name="floor-0", resolution_m=0.5)
    result, grid, quality = _explore(workspace, ExplorationConfig(n_agents=6, steps=steps, seed=0))
    layout = build_typed_layout(
        grid, resolution_m=workspace.resolution_m, specs=[BUILTIN_TYPES["sim"]], n_agents=6, quality=quality,
        planners=False,
    )  # fmt: skip
    positions = {a: (t[-1].x_m, t[-1].y_m) for a, t in result.trajectories.items()}
    return workspace, layout, positions


def test_agents_on_an_explored_map_in_parts_start_where_the_lanes_have_docks() -> None:
    # was: "the map has room for 3 docks, a fleet of 6 needs 7" (bays only beside one-way lanes);
    # and on the fully explored map, 14 docks in 3 of 41 parts: 0/12 missions, every agent stuck
    workspace, layout, positions = _explored_floor_plan()
    part_of = layout.lanes.parts()
    docks_in = Counter(part_of[d] for d in layout.docks)
    assert len(set(part_of.values())) > 1 and len(docks_in) > 1
    placement = place_agents(layout.lanes, layout.docks, positions)
    assert set(placement.segments) == set(positions) and not placement.unplaced
    carried = Counter(part_of[s] for s in placement.segments.values())
    assert all(n <= docks_in[part] - 1 for part, n in carried.items())
    assert placement.moved_m and all(d > 0 for d in placement.moved_m.values())
    ids = sorted(positions)
    run = run_fleet(
        layout, type_of=dict.fromkeys(ids, "sim"), positions=positions, missions_per_agent=2, truth=workspace
    )
    assert run.failure is None, run.failure
    assert run.missions_completed == 12 and run.conflicts == 0 and run.moved_m == placement.moved_m
    assert run.obstacle is not None and run.obstacle.min_margin_m >= 0.0


def test_a_fleet_past_the_docks_room_waits_where_docks_are_and_without_docks_it_is_not_placed() -> None:
    workspace, layout, positions = _explored_floor_plan()
    part_of = layout.lanes.parts()
    docks_in = Counter(part_of[d] for d in layout.docks)
    room = sum(n - 1 for n in docks_in.values())
    x, y = positions["r1"]
    crowd = {f"r{k + 1}": (x, y) for k in range(room + 3)}
    placement = place_agents(layout.lanes, layout.docks, crowd)
    # more agents than the parts have room for: all placed, each where docks are (they wait; the
    # dispatcher breaks gridlocks), none on a segment of a part without docks
    assert len(placement.segments) == room + 3 and not placement.unplaced
    assert all(docks_in[part_of[s]] > 0 for s in placement.segments.values())
    run = run_fleet(layout, type_of=dict.fromkeys(crowd, "sim"), positions=crowd, missions_per_agent=1, truth=workspace)
    assert run.conflicts == 0 and run.min_separation_margin_m >= 0
    assert run.missions_completed > 0  # the crowd may end stuck (it did: 8/12, 4 stuck): then the run says so
    assert (run.failure is None) == (run.missions_completed == room + 3), run.failure
    # no dock anywhere: nobody can be placed
    assert set(place_agents(layout.lanes, [], positions).unplaced) == set(positions)
