"""Safe and fast paths on the area of navigation (paper §3.2, eqs 19-25; DESIGN §3.5).

The pieces, one module each: `traffic.skeleton` builds the safe roadmap (the AN's centreline graph,
its format is documented there), `traffic.visibility` the fast roadmap (the reduced visibility
graph), `traffic.legsearch` the weights and the turn-aware A* over directed edges ("legs"). This
module joins a query's start and goal to a roadmap and searches it:

- eq (24), safe path:   S joins the centreline by the shortest straight segment inside the AN
  (several candidate entry points g, one per nearby edge), G likewise (exit points h); the search
  minimises over g × h × route at once (w_connect per metre on the connections; turns at g and h
  count like node turns).
- eq (25), fast path:   the least-cost route over the visibility graph with S and G joined to
  every vertex they see.

Safety first (beyond the paper): by default the safe search keeps only the legs whose clearance
(connection segments included) reaches b*, the best bottleneck clearance between S and G (a
widest-path search over the same legs), optionally capped (`clearance_cap_m`), so the safe path
goes through the roomiest passages and is the least-Cf route among those; `keep_clearance=False`
gives the paper's least Cf alone. Without a cap, the traffic-density term only chooses among
routes through passages as roomy as the best one; a cap (say wall margin + radius) leaves room.

Every public name of the roadmaps is importable from here (build_safe_roadmap, build_fast_roadmap,
FastRoadmap, Weights, polyline_clearance, ...).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import networkx as nx
import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import LineString

from corridor.traffic.geometry import sub_polyline, wrap_angle
from corridor.traffic.legsearch import (
    GOAL,
    START,
    EdgeKey,
    Points,
    Weights,
    _bottleneck,
    _Found,
    _heading,
    _join,
    _Legs,
    _oriented,
    _safe_legs,
    _search,
    _turn_weight,
)
from corridor.traffic.navarea import AreaOfNavigation
from corridor.traffic.skeleton import SAFE_SIMPLIFY_CELLS, _edge_lines, build_safe_roadmap, polyline_clearance
from corridor.traffic.visibility import (
    FAST_ERODE_CELLS,
    FAST_SIMPLIFY_CELLS,
    FastRoadmap,
    _visible_vertices,
    build_fast_roadmap,
)

__all__ = [
    "FAST_ERODE_CELLS",
    "FAST_SIMPLIFY_CELLS",
    "GOAL",
    "SAFE_SIMPLIFY_CELLS",
    "START",
    "EdgeKey",
    "FastRoadmap",
    "GoalOutsideArea",
    "PlanningError",
    "Points",
    "Route",
    "RouteMode",
    "StartOutsideArea",
    "Unreachable",
    "Weights",
    "build_fast_roadmap",
    "build_safe_roadmap",
    "far_apart_pair",
    "plan_fast",
    "plan_safe",
    "polyline_clearance",
]

#: Entry/exit candidates tried per endpoint (nearest edges first).
ENTRY_CANDIDATES = 8

#: Which roadmap a route was planned on.
RouteMode = Literal["safe", "fast"]


# ---------------------------------------------------------------------------------------------
# Errors


class PlanningError(ValueError):
    """A route cannot be planned; subclasses say why and the message names the point.

    PlanningError
     ├── StartOutsideArea   the start is not in the area of navigation
     ├── GoalOutsideArea    the goal is not in the area of navigation
     └── Unreachable        both are in the AN but no route joins them
    """


class StartOutsideArea(PlanningError):
    pass


class GoalOutsideArea(PlanningError):
    pass


class Unreachable(PlanningError):
    pass


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Route:
    """A graph-like path from S to G (before the spline).

    `polyline_m` is the full geometric path; `waypoints_m` its configuration points (the nodes the
    spline passes; for the safe path the linearised centreline). `edges` are the roadmap edges
    used, in travel order as (from, to) node ids. `complexity` is Cf (eq 21) =
    `edge_cost` + `turn_cost`.
    """

    mode: RouteMode
    start_m: tuple[float, float]
    goal_m: tuple[float, float]
    polyline_m: Points
    waypoints_m: Points
    length_m: float
    complexity: float
    edge_cost: float
    turn_cost: float
    min_clearance_m: float
    edges: tuple[EdgeKey, ...]

    @property
    def nodes(self) -> int:
        return int(len(self.waypoints_m))


# ---------------------------------------------------------------------------------------------
# Planning


def _fmt(point: tuple[float, float]) -> str:
    return f"({point[0]:g}, {point[1]:g})"


def _check_endpoints(an: AreaOfNavigation, start_xy: tuple[float, float], goal_xy: tuple[float, float]) -> None:
    for label, (x, y), error in (("start", start_xy, StartOutsideArea), ("goal", goal_xy, GoalOutsideArea)):
        if not (math.isfinite(x) and math.isfinite(y)) or not an.contains(x, y):
            margin = an.agent_type.wall_margin_m
            if not (0 <= x < an.width_m and 0 <= y < an.height_m):
                where = f"outside the map, which spans [0, {an.width_m:g}] x [0, {an.height_m:g}] m"
            elif not an.free[int(y / an.resolution_m), int(x / an.resolution_m)]:
                where = "on an obstacle or unknown cell"
            else:
                where = f"clearance {an.clearance_m(x, y):.2f} m, needs about {margin:.2f} m"
            raise error(
                f"{label} ({x:g}, {y:g}) is outside the area of navigation of agent type "
                f"{an.agent_type.name!r} ({where})"
            )
    start_part = an.component_of(*start_xy)
    goal_part = an.component_of(*goal_xy)
    if start_part != goal_part:
        raise Unreachable(
            f"goal {_fmt(goal_xy)} is not reachable from start {_fmt(start_xy)}: "
            "they lie in different components of the area of navigation"
        )


def _edge_costs(graph: nx.Graph, legs: _Legs, weights: Weights, density: Mapping[EdgeKey, float] | None) -> list[float]:
    costs: list[float] = []
    for leg in range(len(legs.source)):
        u, v = legs.edge[leg]
        data = graph.edges[u, v]
        traffic = data.get("traffic_density", 0.0)
        if density is not None:
            traffic = density.get((u, v), density.get((v, u), traffic))
        length = legs.length_m[leg]
        clearance = max(float(data["min_clearance_m"]), 1e-3)
        costs.append(
            weights.w_length * length
            + weights.w_clearance * length / clearance
            + weights.w_density * float(traffic) * length
        )
    return costs


def _tangent_heading(points: Points, s: float, *, forward: bool, look_m: float) -> float:
    line = LineString(points)
    total = line.length
    a = np.asarray(line.interpolate(s).coords)[0]
    b = np.asarray(line.interpolate(min(total, s + look_m) if forward else max(0.0, s - look_m)).coords)[0]
    if np.allclose(a, b):
        return 0.0
    return math.atan2(b[1] - a[1], b[0] - a[0])


@dataclass(frozen=True, slots=True, kw_only=True)
class _Entry:
    edge: EdgeKey
    point: tuple[float, float]
    s_m: float


def _entries(
    an: AreaOfNavigation, point: tuple[float, float], edge_list: list[EdgeKey], lines: NDArray[np.object_]
) -> list[_Entry]:
    """Connections point ↔ centreline (eq 24's SSG / CCG): the perpendicular foot on each nearby
    edge, kept when the straight segment lies in the AN and is not much longer than the shortest
    such segment (within a quarter of it, or two cells)."""
    if not edge_list:
        return []
    query = shapely.points(point[0], point[1])
    distances = shapely.distance(query, lines)
    order = np.argsort(distances, kind="stable")
    entries: list[_Entry] = []
    shortest = math.inf
    for tried, index in enumerate(order.tolist()):
        if tried >= 4 * ENTRY_CANDIDATES or len(entries) >= ENTRY_CANDIDATES:
            break
        distance = float(distances[index])
        if distance > shortest + max(2.0 * an.resolution_m, 0.25 * shortest):
            break
        line = lines[index]
        s = float(shapely.line_locate_point(line, query))
        foot = shapely.get_coordinates(shapely.line_interpolate_point(line, s))[0]
        segment = np.array([point, foot])
        if np.allclose(segment[0], segment[1]) or an.covers_line(segment):
            shortest = min(shortest, distance)
            entries.append(_Entry(edge=edge_list[index], point=(float(foot[0]), float(foot[1])), s_m=s))
    return entries


def plan_safe(
    an: AreaOfNavigation,
    roadmap: nx.Graph,
    start_xy: tuple[float, float],
    goal_xy: tuple[float, float],
    *,
    weights: Weights | None = None,
    density: Mapping[EdgeKey, float] | None = None,
    keep_clearance: bool = True,
    clearance_cap_m: float | None = None,
) -> Route:
    """The safe path (eq 24): S → centreline → along it → G, least Cf (eq 21).

    `density` overrides the edges' "traffic_density" (keys (u, v) in either order).
    `keep_clearance`: use only legs at least as roomy as the best bottleneck clearance b* between
    S and G (capped at `clearance_cap_m` when given): safety first, then least Cf among the routes
    left. False: least Cf alone (eq 24 as in the paper).
    Error handling: StartOutsideArea / GoalOutsideArea / Unreachable, each naming the point.
    """
    weights = Weights() if weights is None else weights
    start_xy = (float(start_xy[0]), float(start_xy[1]))
    goal_xy = (float(goal_xy[0]), float(goal_xy[1]))
    _check_endpoints(an, start_xy, goal_xy)
    base = _safe_legs(roadmap, an)
    legs = base.copy()
    legs.cost = _edge_costs(roadmap, base, weights, density)
    static_count = len(legs.source)
    edge_list, lines = _edge_lines(roadmap)
    look = 2.0 * an.resolution_m
    per_metre = {}
    for leg in range(static_count):
        u, v = legs.edge[leg]
        if u < v or (u, v) in edge_list:
            per_metre[(u, v)] = legs.cost[leg] / max(legs.length_m[leg], 1e-9)
    start_entries = _entries(an, start_xy, edge_list, lines)
    goal_entries = _entries(an, goal_xy, edge_list, lines)
    if not start_entries:
        raise Unreachable(f"start ({start_xy[0]:g}, {start_xy[1]:g}) cannot reach the safe roadmap in a straight line")
    if not goal_entries:
        raise Unreachable(f"goal ({goal_xy[0]:g}, {goal_xy[1]:g}) cannot reach the safe roadmap in a straight line")
    node_xy: dict[int, tuple[float, float]] = {n: roadmap.nodes[n]["xy"] for n in roadmap.nodes}
    node_xy[START] = start_xy
    node_xy[GOAL] = goal_xy

    def connect_cost(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        return length, weights.w_connect * length

    for entry in start_entries:
        _connection_legs(an, roadmap, base, legs, start_xy, entry, per_metre, weights, look, at_start=True)
    for entry in goal_entries:
        _connection_legs(an, roadmap, base, legs, goal_xy, entry, per_metre, weights, look, at_start=False)
        u, v = entry.edge
        points = _oriented(roadmap.edges[u, v], start=u)
        rate = per_metre.get((u, v), weights.w_length)
        c_len, c_cost = connect_cost(entry.point, goal_xy)
        leave = math.atan2(goal_xy[1] - entry.point[1], goal_xy[0] - entry.point[0]) if c_len > 1e-9 else None
        for entry_s in start_entries:
            if entry_s.edge != entry.edge:
                continue
            part = sub_polyline(points, entry_s.s_m, entry.s_m)
            along = abs(entry.s_m - entry_s.s_m)
            s_len, s_cost = connect_cost(start_xy, entry_s.point)
            approach = (
                math.atan2(entry_s.point[1] - start_xy[1], entry_s.point[0] - start_xy[0]) if s_len > 1e-9 else None
            )
            turn = 0.0
            if along > 1e-9:
                mid_out = _heading(part, lookahead_m=look)
                mid_in = wrap_angle(_heading(part[::-1], lookahead_m=look) + math.pi)
                if approach is not None:
                    turn += _turn_weight(weights, approach, mid_out)
                if leave is not None:
                    turn += _turn_weight(weights, mid_in, leave)
            polyline = np.vstack([np.array(start_xy)[None, :], part, np.array(goal_xy)[None, :]])
            legs.add(
                source=START,
                target=GOAL,
                length_m=s_len + along + c_len,
                cost=s_cost + rate * along + c_cost + turn,
                heading_out=0.0,
                heading_in=0.0,
                edge=(START, GOAL),
                polyline=polyline,
                clearance=_part_clearance(an, polyline),
            )
    if keep_clearance:
        cap = math.inf if clearance_cap_m is None else clearance_cap_m
        threshold = min(_bottleneck(legs), cap) - 1e-9
        legs.cost = [c if width >= threshold else math.inf for c, width in zip(legs.cost, legs.clearance, strict=True)]
    found = _search(legs, goal_xy=goal_xy, node_xy=node_xy, weights=weights)
    if found is None:
        raise Unreachable(f"goal {_fmt(goal_xy)} is not reachable from start {_fmt(start_xy)} on the safe roadmap")
    pieces = [legs.polylines[leg] for leg in found.legs]
    polyline = _join([p for p in pieces if p is not None])
    edges = tuple(legs.edge[leg] for leg in found.legs)
    waypoints = _linearise(an, polyline)
    return _route("safe", an, start_xy, goal_xy, polyline, waypoints, found, edges)


def _connection_legs(
    an: AreaOfNavigation,
    roadmap: nx.Graph,
    base: _Legs,
    legs: _Legs,
    point: tuple[float, float],
    entry: _Entry,
    per_metre: Mapping[EdgeKey, float],
    weights: Weights,
    look: float,
    *,
    at_start: bool,
) -> None:
    """eq (24)'s connections at one end: the legs from the start through entry point g to either
    end node of g's edge (`at_start`), or from either end node through exit point h to the goal —
    the same legs travelled backwards, so both are built as "from the endpoint outwards".
    Cost: w_connect per metre of the straight connection, the edge's cost per metre along it,
    and the turn at g (or h) between the connection and the edge."""
    u, v = entry.edge
    points = _oriented(roadmap.edges[u, v], start=u)
    total = float(roadmap.edges[u, v]["length_m"])
    rate = per_metre.get((u, v), weights.w_length)
    c_len = math.hypot(entry.point[0] - point[0], entry.point[1] - point[1])
    c_cost = weights.w_connect * c_len
    inwards = math.atan2(entry.point[1] - point[1], entry.point[0] - point[0]) if c_len > 1e-9 else None
    for node, s_node in ((v, total), (u, 0.0)) if at_start else ((u, 0.0), (v, total)):
        other = u if node == v else v
        outwards = sub_polyline(points, entry.s_m, s_node)  # from the entry point to the node
        along = abs(s_node - entry.s_m)
        along_heading = _heading(outwards, lookahead_m=look) if along > 1e-9 else None
        turn = 0.0
        if inwards is not None and along_heading is not None:
            turn = _turn_weight(weights, inwards, along_heading)
        polyline = np.vstack([np.array(point)[None, :], outwards])
        own = inwards if inwards is not None else (along_heading if along_heading is not None else 0.0)
        if at_start:
            legs.add(
                source=START,
                target=node,
                length_m=c_len + along,
                cost=c_cost + rate * along + turn,
                heading_out=own,
                heading_in=base.heading_in[base.by_edge[(other, node)]],
                edge=(START, node),
                polyline=polyline,
                clearance=_part_clearance(an, polyline),
            )
        else:
            backwards = polyline[::-1]
            legs.add(
                source=node,
                target=GOAL,
                length_m=c_len + along,
                cost=c_cost + rate * along + turn,
                heading_out=base.heading_out[base.by_edge[(node, other)]],
                heading_in=wrap_angle(own + math.pi),
                edge=(node, GOAL),
                polyline=backwards,
                clearance=_part_clearance(an, backwards),
            )


def _part_clearance(an: AreaOfNavigation, part: Points) -> float:
    return polyline_clearance(an, part) if len(part) >= 2 else an.clearance_m(float(part[0, 0]), float(part[0, 1]))


def _linearise(an: AreaOfNavigation, polyline: Points) -> Points:
    """Configuration points of a safe route: Douglas-Peucker of the centreline with a tolerance of
    a fifth of the typical AN half-width along it (at least one cell)."""
    cols = np.clip((polyline[:, 0] / an.resolution_m).astype(np.int64), 0, an.width_cells - 1)
    rows = np.clip((polyline[:, 1] / an.resolution_m).astype(np.int64), 0, an.height_cells - 1)
    half_width = float(np.median(an.inner_distance_grid_m[rows, cols]))
    tolerance = max(an.resolution_m, 0.2 * half_width)
    simplified = np.asarray(shapely.simplify(LineString(polyline), tolerance).coords)
    return simplified if len(simplified) >= 2 else polyline[[0, -1]]


def _route(
    mode: RouteMode,
    an: AreaOfNavigation,
    start_xy: tuple[float, float],
    goal_xy: tuple[float, float],
    polyline: Points,
    waypoints: Points,
    found: _Found,
    edges: tuple[EdgeKey, ...],
) -> Route:
    length = float(np.hypot(*np.diff(polyline, axis=0).T).sum()) if len(polyline) > 1 else 0.0
    return Route(
        mode=mode,
        start_m=start_xy,
        goal_m=goal_xy,
        polyline_m=polyline,
        waypoints_m=waypoints,
        length_m=length,
        complexity=found.edge_cost + found.turn_cost,
        edge_cost=found.edge_cost,
        turn_cost=found.turn_cost,
        min_clearance_m=polyline_clearance(an, polyline),
        edges=edges,
    )


def plan_fast(
    an: AreaOfNavigation,
    fast_roadmap: FastRoadmap,
    start_xy: tuple[float, float],
    goal_xy: tuple[float, float],
    *,
    weights: Weights | None = None,
) -> Route:
    """The fast path (eq 25): least Cf over the visibility graph with S and G joined to what they see.

    Error handling: StartOutsideArea / GoalOutsideArea / Unreachable, each naming the point.
    """
    weights = Weights() if weights is None else weights
    start_xy = (float(start_xy[0]), float(start_xy[1]))
    goal_xy = (float(goal_xy[0]), float(goal_xy[1]))
    _check_endpoints(an, start_xy, goal_xy)
    base = fast_roadmap._legs
    legs = base.copy()
    vertices = fast_roadmap.vertices_m
    legs.cost = [weights.w_length * length for length in base.length_m]
    node_xy: dict[int, tuple[float, float]] = {START: start_xy, GOAL: goal_xy}
    direct = np.array([start_xy, goal_xy])
    def connect(source: int, target: int, dx: float, dy: float) -> None:
        """A straight visible connection (eq 25's SSG / CCG legs), weighted by w_connect."""
        length = math.hypot(dx, dy)
        heading = math.atan2(dy, dx)
        legs.add(
            source=source,
            target=target,
            length_m=length,
            cost=weights.w_connect * length,
            heading_out=heading,
            heading_in=heading,
            edge=(source, target),
            polyline=None,
        )

    if an.covers_line(direct):
        connect(START, GOAL, goal_xy[0] - start_xy[0], goal_xy[1] - start_xy[1])
    else:
        for endpoint, is_start in ((start_xy, True), (goal_xy, False)):
            seen = _visible_vertices(an, fast_roadmap, endpoint)
            for vertex in seen.tolist():
                dx, dy = vertices[vertex, 0] - endpoint[0], vertices[vertex, 1] - endpoint[1]
                if is_start:
                    connect(START, vertex, dx, dy)
                else:
                    connect(vertex, GOAL, -dx, -dy)
    found = _search(legs, goal_xy=goal_xy, node_xy=_VertexLookup(vertices, node_xy), weights=weights)
    if found is None:
        raise Unreachable(f"goal {_fmt(goal_xy)} is not reachable from start {_fmt(start_xy)} on the fast roadmap")
    nodes = [START] + [legs.target[leg] for leg in found.legs]
    polyline = np.array([node_xy[n] if n < 0 else (float(vertices[n, 0]), float(vertices[n, 1])) for n in nodes])
    edges = tuple(legs.edge[leg] for leg in found.legs)
    return _route("fast", an, start_xy, goal_xy, polyline, polyline.copy(), found, edges)


class _VertexLookup(Mapping[int, tuple[float, float]]):
    def __init__(self, vertices: Points, extra: Mapping[int, tuple[float, float]]) -> None:
        self._vertices = vertices
        self._extra = extra

    def __getitem__(self, key: int) -> tuple[float, float]:
        if key < 0:
            return self._extra[key]
        return float(self._vertices[key, 0]), float(self._vertices[key, 1])

    def __iter__(self) -> Any:
        return iter(range(len(self._vertices)))

    def __len__(self) -> int:
        return len(self._vertices)


# ---------------------------------------------------------------------------------------------
# Endpoints


def far_apart_pair(an: AreaOfNavigation) -> tuple[tuple[float, float], tuple[float, float]]:
    """A deterministic far-apart (start, goal) in the largest component: a double sweep (farthest
    from the roomiest cell, then farthest from that) over cells at least two cells inside the AN."""
    from skimage.measure import label as label_cells

    labels = label_cells(an.mask, connectivity=2)  # type: ignore[no-untyped-call]
    largest = an.components[0]
    point = largest.representative_point()
    col = min(max(int(point.x / an.resolution_m), 0), an.width_cells - 1)
    row = min(max(int(point.y / an.resolution_m), 0), an.height_cells - 1)
    region = (
        labels == labels[row, col] if labels[row, col] > 0 else labels == np.bincount(labels.ravel())[1:].argmax() + 1
    )
    inner = region & (an.inner_distance_grid_m >= 2.0 * an.resolution_m)
    if not inner.any():
        inner = region
    rows, cols = np.nonzero(inner)
    xy = np.stack([(cols + 0.5) * an.resolution_m, (rows + 0.5) * an.resolution_m], axis=1)
    inside = an.contains_points(xy)
    if inside.any():
        xy = xy[inside]
    seed = int(np.argmax(an.inner_distance_grid_m[rows, cols][inside] if inside.any() else np.zeros(len(xy))))
    first = int(np.argmax(np.hypot(*(xy - xy[seed]).T)))
    second = int(np.argmax(np.hypot(*(xy - xy[first]).T)))
    a, b = xy[first], xy[second]
    if (a[0], a[1]) > (b[0], b[1]):
        a, b = b, a
    return (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
