"""Safe and fast roadmaps, weights and search (eqs 19-21, 24-25)."""

from __future__ import annotations

import math
from typing import Any

import networkx as nx
import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, box

from corridor.maps import load_workspace
from corridor.traffic.agent_types import BUILTIN_TYPES
from corridor.traffic.geometry import densify
from corridor.traffic.mapgen import as_workspace, generate
from corridor.traffic.navarea import AgentType, AreaOfNavigation, area_from_workspace, area_of_navigation
from corridor.traffic.obstacle_margin import distance_to_obstacles
from corridor.traffic.random_map import random_workspace
from corridor.traffic.roadmap import (
    FastRoadmap,
    GoalOutsideArea,
    PlanningError,
    StartOutsideArea,
    Unreachable,
    Weights,
    build_fast_roadmap,
    build_safe_roadmap,
    far_apart_pair,
    plan_fast,
    plan_safe,
)
from corridor.traffic.world import Workspace

RES = 0.1
PLAIN = AgentType(radius_m=0.4, absolute_error_m=0.1, relative_error=0.0, corner_error_m=0.0)


def room(width_cells: int, height_cells: int) -> np.ndarray:
    free = np.ones((height_cells, width_cells), dtype=np.bool_)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    return free


@pytest.fixture(scope="module")
def hall() -> tuple[AreaOfNavigation, nx.Graph, FastRoadmap]:
    an = area_from_workspace(load_workspace("hall"))
    return an, build_safe_roadmap(an), build_fast_roadmap(an)


def random_cases(
    seed: int,
) -> tuple[AreaOfNavigation, nx.Graph, FastRoadmap, list[tuple[tuple[float, float], tuple[float, float]]]]:
    workspace = random_workspace(width_cells=240, height_cells=200, obstacle_count=22, seed=seed)
    an = area_from_workspace(workspace)
    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(an.mask & (an.inner_distance_grid_m >= 2 * RES))
    xy = np.stack([(cols + 0.5) * RES, (rows + 0.5) * RES], axis=1)
    xy = xy[shapely.contains_xy(an.components[0], xy[:, 0], xy[:, 1])]
    pairs = []
    for _ in range(6):
        a, b = xy[rng.integers(len(xy), size=2)]
        pairs.append(((float(a[0]), float(a[1])), (float(b[0]), float(b[1]))))
    return an, build_safe_roadmap(an), build_fast_roadmap(an), pairs


# ---------------------------------------------------------------------------------------------
# Safe roadmap format


def test_safe_roadmap_format(hall: tuple[AreaOfNavigation, nx.Graph, FastRoadmap]) -> None:
    an, roadmap, _ = hall
    assert roadmap.number_of_edges() > 5
    for node, data in roadmap.nodes(data=True):
        assert set(data) >= {"xy", "kind"}
        assert data["kind"] in {"junction", "end"}
        assert (data["kind"] == "end") == (roadmap.degree(node) <= 1)
        assert an.contains(*data["xy"])
    for u, v, data in roadmap.edges(data=True):
        polyline = data["polyline"]
        assert polyline.ndim == 2 and polyline.shape[1] == 2
        start = data["u"]
        assert start in (u, v)
        other = v if start == u else u
        assert np.allclose(polyline[0], roadmap.nodes[start]["xy"])
        assert np.allclose(polyline[-1], roadmap.nodes[other]["xy"])
        assert data["length_m"] == pytest.approx(LineString(polyline).length)
        assert data["traffic_density"] == 0.0
        assert an.covers_line(polyline)
        # The centreline keeps the agent's wall margin at least.
        assert data["min_clearance_m"] >= an.agent_type.wall_margin_m - RES


def test_centreline_of_a_corridor_is_its_middle() -> None:
    free = room(200, 40)  # 20 m × 4 m corridor, walls 0.1 m thick
    an = area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)
    roadmap = build_safe_roadmap(an)
    assert roadmap.number_of_edges() == 1
    ((_, _, data),) = roadmap.edges(data=True)
    assert np.allclose(data["polyline"][:, 1], 2.0, atol=RES)
    # 1.9 m to the side walls; the centreline's ends come closer to the end walls.
    ends = min(an.clearance_m(*roadmap.nodes[n]["xy"]) for n in roadmap.nodes)
    assert data["min_clearance_m"] == pytest.approx(min(1.9, ends), abs=RES / 2)
    assert an.clearance_points(data["polyline"][1:-1]).min() >= 1.9 - RES
    assert data["length_m"] > 15.0


def test_loop_around_an_obstacle() -> None:
    free = room(160, 120)
    free[45:75, 65:95] = False  # a block in the middle
    an = area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)
    roadmap = build_safe_roadmap(an)
    cycles = nx.cycle_basis(roadmap)
    assert len(cycles) == 1
    ring = shapely.Polygon([roadmap.nodes[n]["xy"] for n in cycles[0]])
    assert ring.contains(Point(8.0, 6.0))


# ---------------------------------------------------------------------------------------------
# The margin on coarse cells (1 m cells: the AN's cells beside a wall reach its face)

ONE_METRE = AgentType(radius_m=0.25, absolute_error_m=0.03, relative_error=0.0, corner_error_m=0.0)


def one_metre_an(blocked_top_first: np.ndarray) -> tuple[Workspace, AreaOfNavigation]:
    truth = as_workspace(blocked_top_first, name="map", resolution_m=1.0)
    sim = BUILTIN_TYPES["sim"].navigation_type()
    return truth, area_of_navigation(truth.free, resolution_m=1.0, agent_type=sim)


@pytest.mark.parametrize(
    ("family", "seed", "options"),
    [
        ("random_grid", 1, {}),
        ("random_grid", 2, {}),
        ("aisle_warehouse", 1, {"shelf_columns": 3, "shelf_rows": 5}),
        ("floor_plan", 2, {"width_cells": 80, "height_cells": 60}),
        ("cave", 1, {}),
    ],
)
def test_safe_roadmap_on_1m_cells_keeps_the_margin_from_the_true_obstacles(
    family: str, seed: int, options: dict[str, Any]
) -> None:
    # was: centrelines through shelf and wall corners (diagonal steps between cell centres, and
    # simplified chords the AN polygon admits): random_grid seed 1 and the 1-cell-aisle warehouse
    # 0.25 m inside the radius
    truth, an = one_metre_an(generate(family, seed=seed, **options))
    roadmap = build_safe_roadmap(an)
    assert roadmap.number_of_edges() > 0
    for _, _, data in roadmap.edges(data=True):
        dense = densify(data["polyline"], step_m=0.05)
        need = an.agent_type.radius_m + an.error_points(dense) - 1e-3
        assert np.all(distance_to_obstacles(truth, dense) >= need), data["polyline"].tolist()
        assert an.keeps_margin(data["polyline"])
        assert data["min_clearance_m"] <= float(an.clearance_points(dense).min()) + 1e-9


def test_the_corner_of_a_one_cell_corridor_is_turned_through_its_cell() -> None:
    blocked = np.ones((8, 12), dtype=np.bool_)
    blocked[1:7, 2] = False  # an L of 1 m cells: up the column x in [2, 3] ...
    blocked[6, 2:11] = False  # ... and along the row y in [1, 2] (row 6 from the top)
    truth, an = one_metre_an(blocked)
    an = area_of_navigation(truth.free, resolution_m=1.0, agent_type=ONE_METRE)
    # the diagonal between the cells beside the corner cell passes through the wall's corner
    assert an.clearance_points(np.array([[3.0, 2.0]]))[0] == 0.0
    roadmap = build_safe_roadmap(an)
    assert roadmap.number_of_edges() == 1
    ((_, _, data),) = roadmap.edges(data=True)
    assert an.keeps_margin(data["polyline"])
    assert np.any(np.all(np.isclose(data["polyline"], [2.5, 1.5]), axis=1))  # through the corner cell


def test_a_passage_of_cells_touching_at_a_corner_is_no_edge() -> None:
    free = np.zeros((7, 12), dtype=np.bool_)
    free[1:6, 1:5] = free[1:6, 7:11] = True  # two rooms (x in [1, 5] and [7, 11])
    free[2, 5] = free[3, 6] = True  # joined by two cells that touch only at (6, 3)
    an = area_of_navigation(free, resolution_m=1.0, agent_type=ONE_METRE)
    assert an.mask[2, 5] and an.mask[3, 6]  # both in the AN: half a cell from every wall
    roadmap = build_safe_roadmap(an)
    assert nx.number_connected_components(roadmap) == 2  # no line keeps r + e(x) through the gap
    ((x, y),) = roadmap.graph["narrow_passages"]
    assert math.hypot(x - 6.0, y - 3.0) < 0.5
    assert sorted(roadmap.nodes) == list(range(roadmap.number_of_nodes()))


# ---------------------------------------------------------------------------------------------
# Paths


def test_start_and_goal_are_on_both_paths(hall: tuple[AreaOfNavigation, nx.Graph, FastRoadmap]) -> None:
    an, roadmap, fast = hall
    start, goal = far_apart_pair(an)
    for route in (plan_safe(an, roadmap, start, goal), plan_fast(an, fast, start, goal)):
        assert np.allclose(route.polyline_m[0], start) and np.allclose(route.polyline_m[-1], goal)
        assert np.allclose(route.waypoints_m[0], start) and np.allclose(route.waypoints_m[-1], goal)
        assert an.covers_line(route.polyline_m)
        assert route.complexity == pytest.approx(route.edge_cost + route.turn_cost)
        assert route.length_m == pytest.approx(LineString(route.polyline_m).length)


@pytest.mark.parametrize("seed", [3, 4])
def test_fast_is_not_longer_and_safe_keeps_more_clearance(seed: int) -> None:
    an, roadmap, fast, pairs = random_cases(seed)
    for start, goal in pairs:
        safe_route = plan_safe(an, roadmap, start, goal)
        fast_route = plan_fast(an, fast, start, goal)
        assert fast_route.length_m <= safe_route.length_m + 1e-9
        assert safe_route.min_clearance_m >= fast_route.min_clearance_m - 1e-9
        assert np.allclose(safe_route.polyline_m[[0, -1]], [start, goal])
        assert np.allclose(fast_route.polyline_m[[0, -1]], [start, goal])
        assert an.covers_line(safe_route.polyline_m) and an.covers_line(fast_route.polyline_m)


def test_hall_fast_is_shorter_with_fewer_nodes(hall: tuple[AreaOfNavigation, nx.Graph, FastRoadmap]) -> None:
    an, roadmap, fast = hall
    start, goal = far_apart_pair(an)
    safe_route = plan_safe(an, roadmap, start, goal)
    fast_route = plan_fast(an, fast, start, goal)
    assert fast_route.length_m < safe_route.length_m
    assert fast_route.nodes < safe_route.nodes
    assert safe_route.min_clearance_m >= fast_route.min_clearance_m


def test_fast_path_in_the_open_is_the_straight_line() -> None:
    an = area_of_navigation(room(200, 100), resolution_m=RES, agent_type=PLAIN)
    fast = build_fast_roadmap(an)
    route = plan_fast(an, fast, (2.0, 2.0), (17.0, 8.0))
    assert route.nodes == 2
    assert route.length_m == pytest.approx(math.hypot(15.0, 6.0))
    assert route.turn_cost == 0.0


def reference_shortest(obstacle: shapely.Polygon, start: tuple[float, float], goal: tuple[float, float]) -> float:
    """An independent visibility-graph shortest path around one convex obstacle (networkx)."""
    corners = list(obstacle.exterior.coords)[:-1]
    points = [start, goal, *corners]
    graph = nx.Graph()
    for i, a in enumerate(points):
        for j in range(i + 1, len(points)):
            b = points[j]
            segment = LineString([a, b])
            if not segment.crosses(obstacle) and not segment.within(obstacle):
                graph.add_edge(i, j, weight=segment.length)
    return float(nx.shortest_path_length(graph, 0, 1, weight="weight"))


def test_fast_path_around_a_block_matches_a_reference() -> None:
    free = room(200, 100)
    free[30:70, 80:120] = False  # block x, y in [8, 12) × [3, 7) m
    an = area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)
    fast = build_fast_roadmap(an)
    start, goal = (4.0, 5.0), (16.0, 5.0)
    route = plan_fast(an, fast, start, goal)
    grown = box(8.0, 3.0, 12.0, 7.0).buffer(PLAIN.wall_margin_m, quad_segs=32)
    reference = reference_shortest(grown, start, goal)
    assert reference - RES <= route.length_m <= reference + 3 * RES
    assert 3 <= route.nodes <= 8


def turn_test_roadmap(an: AreaOfNavigation) -> nx.Graph:
    """A(2, 6) → B(18, 6) two ways: via X(10, 9), two straight edges with one 41° turn (17.09 m),
    or one smooth arc bulging down to y = 3 (17.45 m, no node turn)."""
    graph = nx.Graph()
    graph.add_node(0, xy=(2.0, 6.0), kind="end")
    graph.add_node(1, xy=(18.0, 6.0), kind="end")
    graph.add_node(2, xy=(10.0, 9.0), kind="junction")
    radius = (8.0**2 + 3.0**2) / 6.0
    centre = np.array([10.0, 3.0 + radius])
    half = math.asin(8.0 / radius)
    angles = np.linspace(-math.pi / 2 - half, -math.pi / 2 + half, 80)
    arc = centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    arc[0], arc[-1] = (2.0, 6.0), (18.0, 6.0)

    def add(u: int, v: int, polyline: np.ndarray) -> None:
        graph.add_edge(
            u,
            v,
            polyline=polyline,
            u=u,
            length_m=LineString(polyline).length,
            min_clearance_m=float(an.clearance_points(polyline).min()),
            traffic_density=0.0,
        )

    add(0, 2, np.array([[2.0, 6.0], [10.0, 9.0]]))
    add(2, 1, np.array([[10.0, 9.0], [18.0, 6.0]]))
    add(0, 1, arc)
    return graph


def test_turn_weights_change_the_route() -> None:
    an = area_of_navigation(room(200, 120), resolution_m=RES, agent_type=PLAIN)
    roadmap = turn_test_roadmap(an)
    assert roadmap.edges[0, 2]["length_m"] * 2 < roadmap.edges[0, 1]["length_m"]
    start, goal = (2.0, 6.0), (18.0, 6.0)
    no_turns = plan_safe(an, roadmap, start, goal, weights=Weights(w_turn=0.0))
    assert any(2 in edge for edge in no_turns.edges)  # the shorter, bent route
    assert no_turns.turn_cost == 0.0
    with_turns = plan_safe(an, roadmap, start, goal, weights=Weights(w_turn=10.0))
    assert not any(2 in edge for edge in with_turns.edges)  # the smooth arc
    assert with_turns.length_m > no_turns.length_m
    # Turning costs w_turn · 41.1°/180° at X: the bent route's Cf is length + 2.28.
    bent = plan_safe(an, roadmap, start, goal, weights=Weights(w_turn=10.0), density={(0, 1): 1.0})
    assert any(2 in edge for edge in bent.edges)
    deflection = 2 * math.degrees(math.atan2(3.0, 8.0))
    assert bent.turn_cost == pytest.approx(10.0 * deflection / 180.0, rel=1e-6)
    assert bent.complexity == pytest.approx(bent.length_m + bent.turn_cost, rel=1e-6)


def test_traffic_density_attribute_is_used() -> None:
    an = area_of_navigation(room(200, 120), resolution_m=RES, agent_type=PLAIN)
    roadmap = turn_test_roadmap(an)
    start, goal = (2.0, 6.0), (18.0, 6.0)
    assert not any(2 in e for e in plan_safe(an, roadmap, start, goal).edges)
    roadmap.edges[0, 1]["traffic_density"] = 1.0  # the occupancy table reports the arc busy
    assert any(2 in e for e in plan_safe(an, roadmap, start, goal).edges)


# ---------------------------------------------------------------------------------------------
# Bad input


def test_bad_endpoints_give_named_errors(hall: tuple[AreaOfNavigation, nx.Graph, FastRoadmap]) -> None:
    an, roadmap, fast = hall
    inside = far_apart_pair(an)[0]
    cases: list[tuple[Any, Any]] = [(plan_safe, roadmap), (plan_fast, fast)]
    for plan, graph in cases:
        with pytest.raises(StartOutsideArea, match=r"^start \(24, 23\) is outside the area of navigation"):
            plan(an, graph, (24.0, 23.0), inside)  # inside the disc obstacle
        with pytest.raises(GoalOutsideArea, match=r"^goal \(0\.2, 0\.2\) is outside"):
            plan(an, graph, inside, (0.2, 0.2))  # within the wall margin
        with pytest.raises(StartOutsideArea, match="outside the map"):
            plan(an, graph, (-5.0, 3.0), inside)
        with pytest.raises(GoalOutsideArea):
            plan(an, graph, inside, (math.nan, 1.0))


def test_unreachable_goal() -> None:
    free = room(160, 60)
    free[:, 79:81] = False  # two rooms, no door
    an = area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)
    roadmap, fast = build_safe_roadmap(an), build_fast_roadmap(an)
    cases: list[tuple[Any, Any]] = [(plan_safe, roadmap), (plan_fast, fast)]
    for plan, graph in cases:
        with pytest.raises(Unreachable, match=r"goal \(14, 3\) is not reachable from start \(2, 3\)"):
            plan(an, graph, (2.0, 3.0), (14.0, 3.0))
    assert issubclass(Unreachable, PlanningError) and issubclass(PlanningError, ValueError)


def test_bad_weights() -> None:
    with pytest.raises(ValueError, match="w_turn"):
        Weights(w_turn=-1.0)
    with pytest.raises(ValueError, match="w_length"):
        Weights(w_length=0.0)


def test_planner_facade() -> None:
    from corridor.traffic.single_agent import build_planner

    an = area_from_workspace(load_workspace("rooms"))
    planner = build_planner(an)
    pairs = planner.sample_endpoints(3, seed=1)
    assert len(pairs) == 3 and pairs == planner.sample_endpoints(3, seed=1)
    for start, goal in pairs:
        safe, fast = planner.plan(start, goal, mode="safe"), planner.plan(start, goal, mode="fast")
        assert fast.route.length_m <= safe.route.length_m + 1e-9
        assert an.contains_points(safe.path.points_m).all() and an.contains_points(fast.path.points_m).all()
        assert safe.report.nodes == safe.path.nodes
    with pytest.raises(ValueError, match="mode"):
        planner.plan(pairs[0][0], pairs[0][1], mode="scenic")
