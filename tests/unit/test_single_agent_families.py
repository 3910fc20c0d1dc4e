"""Single-agent planning never gives up (issue 12): on every seeded map family, 30 seeded
(start, goal) pairs in the largest AN component get a path in both modes, inside the AN."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from corridor.traffic.mapgen import as_workspace, generate
from corridor.traffic.navarea import AgentType, area_from_workspace
from corridor.traffic.single_agent import Planner, build_planner

CASES = [
    ("floor_plan", 0),
    ("floor_plan", 2),
    ("cave", 2),
    ("cave", 3),
    ("random_grid", 0),
    ("random_grid", 1),
    ("aisle_warehouse", 0),
]


def _planner(family: str, seed: int) -> Planner:
    workspace = as_workspace(generate(family, seed=seed), name=f"{family}-{seed}", resolution_m=1.0)
    return build_planner(area_from_workspace(workspace, AgentType()))


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_every_pair_gets_a_path_in_both_modes(family: str, seed: int) -> None:
    planner = _planner(family, seed)
    pairs = planner.sample_endpoints(30, seed=11)
    assert len(pairs) == 30
    for start, goal in pairs:
        for mode in ("safe", "fast"):
            result = planner.plan(start, goal, mode=mode)
            path = result.path
            assert np.allclose(path.points_m[0], start) and np.allclose(path.points_m[-1], goal)
            if path.fallback == "polyline":
                assert planner.an.covers_line(path.knots_m)
                assert np.allclose(path.knot_velocities_mps, 0.0)  # at rest at every corner
            else:
                assert planner.an.contains_points(path.points_m).all(), (family, seed, mode, start, goal)


@pytest.mark.parametrize(("family", "seed"), [("floor_plan", 0), ("floor_plan", 1), ("cave", 2)])
def test_fast_roadmap_is_connected_wherever_the_safe_one_is(family: str, seed: int) -> None:
    planner = _planner(family, seed)
    fast = planner.fast_roadmap
    for part in range(len(planner.an.components)):
        members = [int(v) for v in np.nonzero(fast.component == part)[0]]
        if len(members) < 2:
            continue
        assert nx.is_connected(fast.graph.subgraph(members)), part


def test_safe_roadmap_edges_stay_inside_the_area() -> None:
    from corridor.traffic.geometry import densify

    planner = _planner("random_grid", 0)  # skeleton junction clusters spanning several cells
    for _, _, data in planner.safe_roadmap.edges(data=True):
        assert planner.an.contains_points(densify(data["polyline"], step_m=0.05)).all()
