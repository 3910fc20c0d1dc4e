"""Safe and fast roadmaps on the area of navigation, weights and search (paper §3.2, DESIGN §3.5).

Safe roadmap — the Voronoi centreline (medial axis) of the AN, "linearised" into a graph [9]:
the AN mask is thinned to a one-cell skeleton (`skimage.morphology.skeletonize`, padded so the
outer boundary is seen); skeleton cells of degree ≠ 2 (8-neighbourhood) are node cells, and
8-connected clusters of node cells are merged into one node; chains of degree-2 cells between
nodes become edges. Spurs (an end edge shorter than `prune_spur_m`, or shorter than
`prune_spur_ratio` × the AN half-width at its junction: the skeleton's hairs into corners) are
pruned repeatedly, and nodes left with degree 2 are merged away.

**Safe roadmap format** (the lanes/occupancy code builds corridors along these edges):

    networkx.Graph, node ids are ints
    node attrs:  "xy":   tuple[float, float]   world metres
                 "kind": "junction" | "end"    ("end" = degree ≤ 1; a few degree-2 "junction"
                                               nodes split loops and parallel branches, which a
                                               simple Graph cannot hold)
    edge attrs:  "polyline":        NDArray (K, 2) world metres, from node attr "u" to the other end
                 "u":               the node the polyline starts at
                 "length_m":        float, polyline length
                 "min_clearance_m": float, least distance from the centreline to an obstacle
                 "traffic_density": float, default 0.0, fed by the occupancy table (eq 19 TrD)
    graph attrs: "_corridor_legs", "_corridor_lines" cache the search structures (filled by
                 `build_safe_roadmap`). Edge attributes may change between queries (densities are
                 read per query); to change the topology, build a new graph.

Fast roadmap — the visibility graph over the AN polygon's vertices, plus S and G per query. The
AN polygon is eroded by 0.9 cells and simplified by 0.8 cells: a smooth polygon that stays
inside the AN (its staircase edges gone), whose vertices are the graph's nodes and against which
edges are checked (after a cheap per-cell test on the AN mask). S and G are joined to the
vertices they see inside either that polygon or the AN itself. Only the reflex vertices (the
corners the free space wraps around) can be on a shortest path, and an edge is kept only if it is
tangent at both ends (both ring neighbours of each end on one side of it): the reduced visibility
graph. Smoothing closes passages narrower than about two cells; given the safe roadmap,
`build_fast_roadmap` adds the centreline vertices of such closed passages (checked against the AN
itself), so the fast roadmap reaches what the safe one reaches.

Weights and cost:
- eq (19), edge i:      W_i = w_length·L_i + w_clearance·L_i / c_i + w_density·TrD_i·L_i
  (L length, c minimum clearance, TrD traffic density of the edge).
- eq (20), node J:      Wn_J = w_turn · (180° − α_J) / 180°, with α_J the angle between the
  incoming and the outgoing edge at J (180° = straight on, so a U-turn costs w_turn). Nodes are
  decomposed into their edge-to-edge transitions: the search state is the directed edge ("leg")
  just travelled, so every transition's turn cost is exact.
- eq (21):              Cf = Σ W_i + Σ Wn_J over the route.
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
Search: A* over legs with the admissible heuristic w_length·|x − G|. Start and goal carry no turn
cost (their orientation is free).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import networkx as nx
import numpy as np
import shapely
from numpy.typing import NDArray
from scipy import ndimage
from shapely.geometry import LineString, MultiPolygon, Polygon

from corridor.traffic.geometry import densify, polygon_parts, polyline_length, sub_polyline, wrap_angle
from corridor.traffic.navarea import AreaOfNavigation

Points = NDArray[np.float64]
EdgeKey = tuple[int, int]

START = -1
GOAL = -2

#: Fast roadmap: erosion, then simplification of the AN polygon, in cells.
FAST_ERODE_CELLS = 0.9
FAST_SIMPLIFY_CELLS = 0.8
#: Safe roadmap: simplification of the centreline polylines, in cells.
SAFE_SIMPLIFY_CELLS = 0.5
#: Entry/exit candidates tried per endpoint (nearest edges first).
ENTRY_CANDIDATES = 8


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


# ---------------------------------------------------------------------------------------------
# Values


@dataclass(frozen=True, slots=True, kw_only=True)
class Weights:
    """Weights of eqs (19)-(21), (24)-(25). Lengths in metres; `w_turn` is the cost of a U-turn."""

    w_length: float = 1.0
    w_clearance: float = 0.0
    w_density: float = 1.0
    w_turn: float = 10.0
    w_connect: float = 1.0

    def __post_init__(self) -> None:
        for label in ("w_length", "w_clearance", "w_density", "w_turn", "w_connect"):
            value = getattr(self, label)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"weight {label} must be finite and >= 0, got {value}")
        if self.w_length <= 0:
            raise ValueError("weight w_length must be positive")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Route:
    """A graph-like path from S to G (before the spline).

    `polyline_m` is the full geometric path; `waypoints_m` its configuration points (the nodes the
    spline passes; for the safe path the linearised centreline). `edges` are the roadmap edges
    used, in travel order as (from, to) node ids. `complexity` is Cf (eq 21) =
    `edge_cost` + `turn_cost`.
    """

    mode: str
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


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class FastRoadmap:
    """The visibility graph: `graph` (nx.Graph, node attr "xy", edge attr "length_m") over the
    reflex vertices `vertices_m` of `polygon` (the AN eroded by 0.9 cells and simplified by 0.8
    cells: smooth, and inside the AN); `component[i]` is the index of the AN component holding
    vertex i; `reach` the AN mask dilated by a cell (padded by one)."""

    graph: nx.Graph
    vertices_m: Points
    polygon: Polygon | MultiPolygon
    component: NDArray[np.int64]
    reach: NDArray[np.bool_]
    ring_prev_m: Points
    ring_next_m: Points
    _legs: _Legs = field(repr=False)


# ---------------------------------------------------------------------------------------------
# Safe roadmap


def build_safe_roadmap(an: AreaOfNavigation, *, prune_spur_m: float = 1.0, prune_spur_ratio: float = 1.5) -> nx.Graph:
    """The safe roadmap (format in the module docstring) of an AN."""
    from skimage.morphology import skeletonize

    skeleton = skeletonize(np.pad(an.mask, 1, constant_values=False))[1:-1, 1:-1]  # type: ignore[no-untyped-call]
    multigraph = _skeleton_graph(skeleton, an)
    _prune_spurs(multigraph, an, prune_spur_m=prune_spur_m, prune_spur_ratio=prune_spur_ratio)
    graph = _to_simple_graph(multigraph, an)
    _safe_legs(graph, an)  # fill the search caches now, so concurrent queries only read them
    _edge_lines(graph)
    return graph


def _edge_lines(roadmap: nx.Graph) -> tuple[list[EdgeKey], NDArray[np.object_]]:
    """The edges and their polylines as shapely lines, cached in `roadmap.graph`."""
    cached = roadmap.graph.get("_corridor_lines")
    if isinstance(cached, tuple) and len(cached[0]) == roadmap.number_of_edges():
        return cached
    edge_list: list[EdgeKey] = [(u, v) for u, v in roadmap.edges]
    lines = np.array([LineString(_oriented(roadmap.edges[e], start=e[0])) for e in edge_list], dtype=object)
    roadmap.graph["_corridor_lines"] = (edge_list, lines)
    return edge_list, lines


_OFFSETS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _skeleton_graph(skeleton: NDArray[np.bool_], an: AreaOfNavigation) -> nx.MultiGraph:
    res = an.resolution_m
    rows, cols = np.nonzero(skeleton)
    count = len(rows)
    index = np.full((skeleton.shape[0] + 2, skeleton.shape[1] + 2), -1, dtype=np.int64)
    index[rows + 1, cols + 1] = np.arange(count)
    neighbours = np.stack([index[rows + 1 + dr, cols + 1 + dc] for dr, dc in _OFFSETS], axis=1)
    degree = (neighbours >= 0).sum(axis=1)
    is_node = degree != 2
    node_grid = np.zeros(skeleton.shape, dtype=np.bool_)
    node_grid[rows[is_node], cols[is_node]] = True
    labels, cluster_count = ndimage.label(node_grid, structure=np.ones((3, 3), dtype=np.int8))
    cluster = np.full(count, -1, dtype=np.int64)
    cluster[is_node] = labels[rows[is_node], cols[is_node]] - 1
    xy = np.stack([(cols + 0.5) * res, (rows + 0.5) * res], axis=1)
    clearance = an.clearance_grid_m[rows, cols]
    neighbour_lists: list[list[int]] = [[int(j) for j in row if j >= 0] for row in neighbours.tolist()]

    graph = nx.MultiGraph()
    centres: list[int] = []
    for label in range(cluster_count):
        members = np.nonzero(cluster == label)[0]
        # The member cell nearest the cluster's mean: a skeleton cell, so inside the AN (the mean
        # of a bent cluster may not be).
        mean = xy[members].mean(axis=0)
        centre = members[int(np.argmin(np.hypot(*(xy[members] - mean).T)))]
        centres.append(int(centre))
        graph.add_node(
            label, xy=(float(xy[centre, 0]), float(xy[centre, 1])), clearance_m=float(clearance[centre])
        )
    parent = np.full(count, -1, dtype=np.int64)  # BFS tree of each cluster from its centre cell
    for centre in centres:
        parent[centre] = centre
        frontier = [centre]
        while frontier:
            nxt: list[int] = []
            for pixel in frontier:
                for other in neighbour_lists[pixel]:
                    if cluster[other] == cluster[centre] and parent[other] < 0:
                        parent[other] = pixel
                        nxt.append(other)
            frontier = nxt

    def from_centre(pixel: int) -> list[int]:
        """The node cells from the cluster's centre to `pixel`, inside the cluster."""
        cells = [pixel]
        while parent[cells[-1]] != cells[-1]:
            cells.append(int(parent[cells[-1]]))
        return cells[::-1]
    visited = np.zeros(count, dtype=np.bool_)

    def trace(first: int, second: int, first_node: int) -> None:
        chain = [first, second]
        previous, current = first, second
        visited[second] = True
        while cluster[current] < 0:
            step = [j for j in neighbour_lists[current] if j != previous and j not in chain[-3:]]
            if not step:
                break
            following = step[0]
            if cluster[following] < 0 and visited[following]:
                break
            previous, current = current, following
            chain.append(current)
            if cluster[current] < 0:
                visited[current] = True
        end_node = int(cluster[current]) if cluster[current] >= 0 else first_node
        inner = chain[1:-1] if cluster[current] >= 0 else chain[1:]
        head = from_centre(first)[1:] if parent[first] >= 0 else []
        tail = from_centre(current)[1:][::-1] if cluster[current] >= 0 and parent[current] >= 0 else []
        _add_chain_edge(graph, first_node, end_node, [*head, *inner, *tail], xy, clearance, own=len(inner))

    for pixel in np.nonzero(is_node)[0].tolist():
        own = int(cluster[pixel])
        for other in neighbour_lists[pixel]:
            if cluster[other] < 0 and not visited[other]:
                trace(pixel, other, own)
    # Closed loops without any node cell: promote one cell to a node and trace around.
    for pixel in np.nonzero(~is_node & ~visited)[0].tolist():
        if visited[pixel]:
            continue
        label = graph.number_of_nodes()
        while label in graph:
            label += 1
        graph.add_node(label, xy=(float(xy[pixel, 0]), float(xy[pixel, 1])), clearance_m=float(clearance[pixel]))
        cluster[pixel] = label
        visited[pixel] = True
        first = neighbour_lists[pixel][0]
        if not visited[first]:
            trace(pixel, first, label)
    return graph


def _add_chain_edge(
    graph: nx.MultiGraph,
    u: int,
    v: int,
    inner: Sequence[int],
    xy: Points,
    clearance: NDArray[np.float64],
    *,
    own: int,
) -> None:
    """An edge u → v through the skeleton cells `inner` (`own` of them outside the node clusters)."""
    if u == v and own < 3:
        return  # a knot of node cells around a junction, not a loop
    points = np.vstack(
        [np.array(graph.nodes[u]["xy"])[None, :], xy[list(inner)], np.array(graph.nodes[v]["xy"])[None, :]]
    )
    least = float(clearance[list(inner)].min()) if len(inner) else math.inf
    graph.add_edge(u, v, polyline=points, u=u, min_clearance_m=least)


def _prune_spurs(graph: nx.MultiGraph, an: AreaOfNavigation, *, prune_spur_m: float, prune_spur_ratio: float) -> None:
    changed = True
    while changed:
        changed = False
        for node in list(graph.nodes):
            if node not in graph or graph.degree(node) != 1:
                continue
            ((_, other, key),) = list(graph.edges(node, keys=True))
            if graph.degree(other) < 3:
                continue
            length = polyline_length(graph.edges[node, other, key]["polyline"])
            half_width = _inner_distance(an, graph.nodes[other]["xy"])
            if length < prune_spur_m or length < prune_spur_ratio * half_width:
                graph.remove_node(node)
                changed = True
        changed |= _merge_degree_two(graph)


def _merge_degree_two(graph: nx.MultiGraph) -> bool:
    merged = False
    for node in list(graph.nodes):
        if graph.degree(node) != 2:
            continue
        incident = list(graph.edges(node, keys=True, data=True))
        if len(incident) != 2:
            continue  # a self-loop
        (_, a, key_a, data_a), (_, b, key_b, data_b) = incident
        if a == node or b == node:
            continue
        first = _oriented(data_a, start=a)
        second = _oriented(data_b, start=node)
        points = np.vstack([first, second[1:]])
        least = min(data_a["min_clearance_m"], data_b["min_clearance_m"], _node_clearance(graph, node))
        graph.remove_node(node)
        graph.add_edge(a, b, polyline=points, u=a, min_clearance_m=least)
        merged = True
    return merged


def _node_clearance(graph: nx.MultiGraph, node: int) -> float:
    """Clearance of the skeleton cell a node sits on (set by `_skeleton_graph`)."""
    return float(graph.nodes[node]["clearance_m"])


def _oriented(data: Mapping[str, Any], *, start: int) -> Points:
    points: Points = data["polyline"]
    return points if data["u"] == start else points[::-1]


def _to_simple_graph(multigraph: nx.MultiGraph, an: AreaOfNavigation) -> nx.Graph:
    """Relabel 0..N-1; split self-loops and parallel edges so a simple Graph holds them."""
    res = an.resolution_m
    graph = nx.Graph()
    mapping: dict[int, int] = {}
    for node, data in multigraph.nodes(data=True):
        mapping[node] = len(mapping)
        graph.add_node(mapping[node], xy=data["xy"])
    next_id = len(mapping)

    def add(u: int, v: int, points: Points, least: float) -> None:
        simplified = points
        for tolerance in (SAFE_SIMPLIFY_CELLS * res, 0.5 * SAFE_SIMPLIFY_CELLS * res):
            candidate = np.asarray(shapely.simplify(LineString(points), tolerance).coords)
            if len(candidate) >= 2 and an.covers_line(candidate):
                simplified = candidate
                break
        clear = min(least, polyline_clearance(an, simplified))
        graph.add_edge(
            u,
            v,
            polyline=simplified,
            u=u,
            length_m=polyline_length(simplified),
            min_clearance_m=clear,
            traffic_density=0.0,
        )

    for a, b, data in multigraph.edges(data=True):
        u, v = mapping[a], mapping[b]
        points = _oriented(data, start=a)
        least = float(data["min_clearance_m"])
        if u == v or graph.has_edge(u, v):
            pieces = 3 if u == v else 2
            if len(points) < pieces + 1:
                continue
            cuts = np.linspace(0, len(points) - 1, pieces + 1).round().astype(int)
            ends = [u]
            for cut in cuts[1:-1]:
                graph.add_node(next_id, xy=(float(points[cut, 0]), float(points[cut, 1])))
                ends.append(next_id)
                next_id += 1
            ends.append(v)
            for (s, e), (c0, c1) in zip(
                zip(ends, ends[1:], strict=False), zip(cuts, cuts[1:], strict=False), strict=True
            ):
                piece = points[c0 : c1 + 1]
                add(s, e, piece, float(an.clearance_points(piece).min()))
        else:
            add(u, v, points, least)
    for node in graph.nodes:
        graph.nodes[node]["kind"] = "end" if graph.degree(node) <= 1 else "junction"
    return graph


# ---------------------------------------------------------------------------------------------
# Fast roadmap


def build_fast_roadmap(an: AreaOfNavigation, *, safe_roadmap: nx.Graph | None = None) -> FastRoadmap:
    """The reduced visibility graph over the reflex vertices of the smoothed AN polygon.

    With `safe_roadmap`, the centreline vertices of the narrow passages that the smoothing closed
    (outside the smoothed polygon, plus one vertex on each side) join the graph too, seen against
    the AN itself, so that the fast roadmap reaches wherever the safe one does.
    """
    res = an.resolution_m
    eroded = an.geometry.buffer(-FAST_ERODE_CELLS * res, join_style="mitre", mitre_limit=2.0)
    smooth = eroded.simplify(FAST_SIMPLIFY_CELLS * res, preserve_topology=True)
    parts = [p for p in polygon_parts(smooth) if p.area > 0]
    polygon: Polygon | MultiPolygon = parts[0] if len(parts) == 1 else MultiPolygon(parts)
    shapely.prepare(polygon)
    vertices: list[Points] = []
    prevs: list[Points] = []
    nexts: list[Points] = []
    for part in parts:
        oriented = shapely.geometry.polygon.orient(part, sign=1.0)
        for ring in [oriented.exterior, *oriented.interiors]:
            coords = np.asarray(ring.coords)[:-1]
            if len(coords) < 3:
                continue
            before = np.roll(coords, 1, axis=0)
            after = np.roll(coords, -1, axis=0)
            cross = _cross(coords - before, after - coords)
            reflex = cross < -1e-12  # free space on the left: a right turn wraps an obstacle
            vertices.append(coords[reflex])
            prevs.append(before[reflex])
            nexts.append(after[reflex])
    vertex_array = np.concatenate(vertices) if vertices else np.zeros((0, 2))
    prev_array = np.concatenate(prevs) if prevs else np.zeros((0, 2))
    next_array = np.concatenate(nexts) if nexts else np.zeros((0, 2))
    usable = an.contains_points(vertex_array) if len(vertex_array) else np.zeros(0, dtype=np.bool_)
    vertex_array, prev_array, next_array = vertex_array[usable], prev_array[usable], next_array[usable]
    component = np.full(len(vertex_array), -1, dtype=np.int64)
    for index, piece in enumerate(an.components):
        inside = shapely.contains_xy(piece, vertex_array[:, 0], vertex_array[:, 1]) & (component < 0)
        component[inside] = index
    reach = ndimage.binary_dilation(np.pad(an.mask, 1), structure=np.ones((3, 3), dtype=np.bool_))
    graph = nx.Graph()
    for index, point in enumerate(vertex_array):
        graph.add_node(index, xy=(float(point[0]), float(point[1])))
    for part_index in range(len(an.components)):
        members = np.nonzero(component == part_index)[0]
        if len(members) < 2:
            continue
        i_idx, j_idx = np.triu_indices(len(members), k=1)
        i_all, j_all = members[i_idx], members[j_idx]
        tangent = _tangent(vertex_array[i_all], vertex_array[j_all], prev_array[i_all], next_array[i_all])
        tangent &= _tangent(vertex_array[j_all], vertex_array[i_all], prev_array[j_all], next_array[j_all])
        i_all, j_all = i_all[tangent], j_all[tangent]
        for samples in (16, 0):
            if len(i_all) == 0:
                break
            clear = _mask_clear(an, reach, vertex_array[i_all], vertex_array[j_all], samples=samples)
            i_all, j_all = i_all[clear], j_all[clear]
        if len(i_all) == 0:
            continue
        lines = shapely.linestrings(np.stack([vertex_array[i_all], vertex_array[j_all]], axis=1))
        visible = shapely.covers(polygon, lines)
        for i, j in zip(i_all[visible].tolist(), j_all[visible].tolist(), strict=True):
            graph.add_edge(i, j, length_m=float(np.hypot(*(vertex_array[i] - vertex_array[j]))))
    if safe_roadmap is not None:
        vertex_array, prev_array, next_array, component = _add_narrow_vertices(
            an, safe_roadmap, graph, polygon, reach, vertex_array, prev_array, next_array, component
        )
        vertex_array, prev_array, next_array, component = _bridge_fragments(
            an, safe_roadmap, graph, polygon, reach, vertex_array, prev_array, next_array, component
        )
    legs = _fast_legs(graph, vertex_array)
    return FastRoadmap(
        graph=graph,
        vertices_m=vertex_array,
        polygon=polygon,
        component=component,
        reach=reach,
        ring_prev_m=prev_array,
        ring_next_m=next_array,
        _legs=legs,
    )


def _add_narrow_vertices(
    an: AreaOfNavigation,
    safe_roadmap: nx.Graph,
    graph: nx.Graph,
    polygon: Polygon | MultiPolygon,
    reach: NDArray[np.bool_],
    vertices: Points,
    prevs: Points,
    nexts: Points,
    component: NDArray[np.int64],
) -> tuple[Points, Points, Points, NDArray[np.int64]]:
    """Join the vertices of narrow safe-roadmap edges to the visibility graph (module docstring)."""
    res = an.resolution_m
    narrow = an.agent_type.wall_margin_m + (FAST_ERODE_CELLS + FAST_SIMPLIFY_CELLS + 1.0) * res
    pieces: list[Points] = []
    for _, _, data in safe_roadmap.edges(data=True):
        if data["min_clearance_m"] >= narrow:
            continue
        points = data["polyline"]
        lost = ~shapely.contains_xy(polygon, points[:, 0], points[:, 1])
        if not lost.any():
            continue  # the smoothed polygon kept this passage
        keep = lost | np.concatenate([lost[1:], [False]]) | np.concatenate([[False], lost[:-1]])
        pieces.append(points[keep])
    if not pieces:
        return vertices, prevs, nexts, component
    extra: Points = np.unique(np.round(np.concatenate(pieces), 9), axis=0).astype(np.float64)
    extra = extra[an.contains_points(extra)]
    if len(extra) == 0:
        return vertices, prevs, nexts, component
    extra_component = np.full(len(extra), -1, dtype=np.int64)
    for index, piece in enumerate(an.components):
        inside = shapely.contains_xy(piece, extra[:, 0], extra[:, 1]) & (extra_component < 0)
        extra_component[inside] = index
    first = len(vertices)
    vertices = np.vstack([vertices, extra])
    prevs = np.vstack([prevs, extra])  # an interior point: every line through it is "tangent"
    nexts = np.vstack([nexts, extra])
    component = np.concatenate([component, extra_component])
    for index in range(first, len(vertices)):
        graph.add_node(index, xy=(float(vertices[index, 0]), float(vertices[index, 1])))
    for k in range(first, len(vertices)):
        others = np.nonzero((component == component[k]) & (np.arange(len(vertices)) != k))[0]
        others = others[(others < first) | (others > k)]
        if len(others) == 0:
            continue
        at = np.broadcast_to(vertices[k], (len(others), 2))
        others = others[_tangent(vertices[others], at, prevs[others], nexts[others])]
        for samples in (16, 0):
            if len(others) == 0:
                break
            at = np.broadcast_to(vertices[k], (len(others), 2))
            others = others[_mask_clear(an, reach, at, vertices[others], samples=samples)]
        if len(others) == 0:
            continue
        at = np.broadcast_to(vertices[k], (len(others), 2))
        lines = shapely.linestrings(np.stack([at, vertices[others]], axis=1))
        visible = shapely.covers(polygon, lines) | shapely.covers(an.geometry, lines)
        for j in others[visible].tolist():
            graph.add_edge(k, j, length_m=float(np.hypot(*(vertices[k] - vertices[j]))))
    return vertices, prevs, nexts, component


def _fragmented_components(graph: nx.Graph, component: NDArray[np.int64], parts: int) -> list[int]:
    """The AN components whose vertices fall into more than one connected piece of the graph."""
    pieces: dict[int, set[int]] = {}
    for index, members in enumerate(nx.connected_components(graph)):
        for vertex in members:
            part = int(component[vertex])
            if part >= 0:
                pieces.setdefault(part, set()).add(index)
    return [part for part in range(parts) if len(pieces.get(part, ())) > 1]


def _bridge_fragments(
    an: AreaOfNavigation,
    safe_roadmap: nx.Graph,
    graph: nx.Graph,
    polygon: Polygon | MultiPolygon,
    reach: NDArray[np.bool_],
    vertices: Points,
    prevs: Points,
    nexts: Points,
    component: NDArray[np.int64],
) -> tuple[Points, Points, Points, NDArray[np.int64]]:
    """Connectivity guarantee: where an AN component's visibility graph is in several pieces
    (passages the smoothing closed and the narrow-vertex pass missed), the safe roadmap's
    centrelines in that component join the graph as chains of vertices (consecutive points linked;
    every chain vertex seen by start and goal; the centreline nodes linked to the vertices they
    see). The fast roadmap is then connected wherever the safe one is."""
    fragmented = set(_fragmented_components(graph, component, len(an.components)))
    if not fragmented:
        return vertices, prevs, nexts, component
    first = len(vertices)
    new_points: list[tuple[float, float]] = []
    new_component: list[int] = []
    index_of: dict[tuple[float, float], int] = {}
    hubs: list[int] = []
    chains: list[tuple[int, int]] = []

    def vertex(point: Points, part: int) -> int:
        key = (round(float(point[0]), 9), round(float(point[1]), 9))
        if key not in index_of:
            index_of[key] = first + len(new_points)
            new_points.append(key)
            new_component.append(part)
        return index_of[key]

    for _, _, data in safe_roadmap.edges(data=True):
        points = data["polyline"]
        middle = points[len(points) // 2]
        part = an.component_of(float(middle[0]), float(middle[1]))
        if part is None or part not in fragmented:
            continue
        ids = [vertex(point, part) for point in points]
        hubs.extend([ids[0], ids[-1]])
        chains.extend((a, b) for a, b in zip(ids[:-1], ids[1:], strict=True) if a != b)
    if not new_points:
        return vertices, prevs, nexts, component
    extra = np.array(new_points, dtype=np.float64)
    vertices = np.vstack([vertices, extra])
    prevs = np.vstack([prevs, extra])  # an interior point: every line through it is "tangent"
    nexts = np.vstack([nexts, extra])
    component = np.concatenate([component, np.array(new_component, dtype=np.int64)])
    for index in range(first, len(vertices)):
        graph.add_node(index, xy=(float(vertices[index, 0]), float(vertices[index, 1])))
    for a, b in chains:
        graph.add_edge(a, b, length_m=float(np.hypot(*(vertices[a] - vertices[b]))))
    for hub in sorted(set(hubs)):
        _link_visible(an, graph, polygon, reach, vertices, prevs, nexts, component, hub, tangent_only=True)
    # Vertices still cut off from the main piece of their component (e.g. the two jambs of a door
    # that see only each other along the tangent rule) are linked to every vertex they see.
    for part in _fragmented_components(graph, component, len(an.components)):
        members = [int(v) for v in np.nonzero(component == part)[0]]
        pieces = sorted(nx.connected_components(graph.subgraph(members)), key=len, reverse=True)
        for piece in pieces[1:]:
            for lone in sorted(piece):
                _link_visible(an, graph, polygon, reach, vertices, prevs, nexts, component, lone, tangent_only=False)
    return vertices, prevs, nexts, component


def _link_visible(
    an: AreaOfNavigation,
    graph: nx.Graph,
    polygon: Polygon | MultiPolygon,
    reach: NDArray[np.bool_],
    vertices: Points,
    prevs: Points,
    nexts: Points,
    component: NDArray[np.int64],
    hub: int,
    *,
    tangent_only: bool,
) -> None:
    """Edges from vertex `hub` to the vertices of its component it sees (inside the smoothed
    polygon or the AN), optionally only those tangent at their far end."""
    others = np.nonzero((component == component[hub]) & (np.arange(len(vertices)) != hub))[0]
    if tangent_only:
        at = np.broadcast_to(vertices[hub], (len(others), 2))
        others = others[_tangent(vertices[others], at, prevs[others], nexts[others])]
    for samples in (16, 0):
        if len(others) == 0:
            break
        at = np.broadcast_to(vertices[hub], (len(others), 2))
        others = others[_mask_clear(an, reach, at, vertices[others], samples=samples)]
    if len(others) == 0:
        return
    at = np.broadcast_to(vertices[hub], (len(others), 2))
    lines = shapely.linestrings(np.stack([at, vertices[others]], axis=1))
    visible = shapely.covers(polygon, lines) | shapely.covers(an.geometry, lines)
    for j in others[visible].tolist():
        graph.add_edge(hub, j, length_m=float(np.hypot(*(vertices[hub] - vertices[j]))))


def _mask_clear(
    an: AreaOfNavigation, reach: NDArray[np.bool_], a: Points, b: Points, *, samples: int
) -> NDArray[np.bool_]:
    """Cheap necessary test for segments a→b inside the AN polygon: every sample lies in a cell that
    is in the AN mask or next to it (`reach`, padded by one cell). `samples` = 0: one per cell."""
    if len(a) == 0:
        return np.zeros(0, dtype=np.bool_)
    res = an.resolution_m
    if samples <= 0:
        samples = max(2, int(np.ceil(float(np.hypot(*(b - a).T).max()) / res)) + 1)
    clear = np.ones(len(a), dtype=np.bool_)
    chunk = max(1, 4_000_000 // samples)
    fractions = (np.arange(samples) + 0.5) / samples
    for begin in range(0, len(a), chunk):
        end = min(begin + chunk, len(a))
        pa, pb = a[begin:end], b[begin:end]
        x = pa[:, 0:1] + fractions[None, :] * (pb[:, 0:1] - pa[:, 0:1])
        y = pa[:, 1:2] + fractions[None, :] * (pb[:, 1:2] - pa[:, 1:2])
        cols = np.clip((x / res).astype(np.int64) + 1, 0, reach.shape[1] - 1)
        rows = np.clip((y / res).astype(np.int64) + 1, 0, reach.shape[0] - 1)
        clear[begin:end] = reach[rows, cols].all(axis=1)
    return clear


def _cross(a: Points, b: Points) -> NDArray[np.float64]:
    result: NDArray[np.float64] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return result


def _tangent(at: Points, towards: Points, prev: Points, nxt: Points) -> NDArray[np.bool_]:
    """The line at→towards does not enter the obstacle wedge at `at` (both ring neighbours on one side)."""
    direction = towards - at
    side_prev = _cross(direction, prev - at)
    side_next = _cross(direction, nxt - at)
    eps = 1e-12
    result: NDArray[np.bool_] = (side_prev * side_next >= -eps) | (np.abs(side_prev) < eps) | (np.abs(side_next) < eps)
    return result


# ---------------------------------------------------------------------------------------------
# Legs: directed edges with headings, the states of the turn-aware search


@dataclass(slots=True)
class _Legs:
    """Directed legs. Parallel lists indexed by leg id; `out[node]` lists the legs leaving it."""

    source: list[int]
    target: list[int]
    length_m: list[float]
    cost: list[float]
    heading_out: list[float]
    heading_in: list[float]
    edge: list[EdgeKey]
    reverse: list[int]
    out: dict[int, list[int]]
    polylines: list[Points | None]
    by_edge: dict[EdgeKey, int]
    clearance: list[float]

    def add(
        self,
        *,
        source: int,
        target: int,
        length_m: float,
        cost: float,
        heading_out: float,
        heading_in: float,
        edge: EdgeKey,
        polyline: Points | None,
        reverse: int = -1,
        clearance: float = math.inf,
    ) -> int:
        leg = len(self.source)
        self.source.append(source)
        self.target.append(target)
        self.length_m.append(length_m)
        self.cost.append(cost)
        self.heading_out.append(heading_out)
        self.heading_in.append(heading_in)
        self.edge.append(edge)
        self.reverse.append(reverse)
        self.polylines.append(polyline)
        self.out.setdefault(source, []).append(leg)
        self.by_edge.setdefault(edge, leg)
        self.clearance.append(clearance)
        return leg

    def copy(self) -> _Legs:
        return _Legs(
            source=list(self.source),
            target=list(self.target),
            length_m=list(self.length_m),
            cost=list(self.cost),
            heading_out=list(self.heading_out),
            heading_in=list(self.heading_in),
            edge=list(self.edge),
            reverse=list(self.reverse),
            out={node: list(legs) for node, legs in self.out.items()},
            polylines=list(self.polylines),
            by_edge=dict(self.by_edge),
            clearance=list(self.clearance),
        )


def _empty_legs() -> _Legs:
    return _Legs([], [], [], [], [], [], [], [], {}, [], {}, [])


def _fast_legs(graph: nx.Graph, vertices: Points) -> _Legs:
    legs = _empty_legs()
    for u, v, data in graph.edges(data=True):
        dx, dy = vertices[v] - vertices[u]
        heading = math.atan2(dy, dx)
        length = float(data["length_m"])
        a = legs.add(
            source=u,
            target=v,
            length_m=length,
            cost=length,
            heading_out=heading,
            heading_in=heading,
            edge=(u, v),
            polyline=None,
        )
        b = legs.add(
            source=v,
            target=u,
            length_m=length,
            cost=length,
            heading_out=wrap_angle(heading + math.pi),
            heading_in=wrap_angle(heading + math.pi),
            edge=(v, u),
            polyline=None,
            reverse=a,
        )
        legs.reverse[a] = b
    return legs


def _heading(points: Points, *, lookahead_m: float) -> float:
    """Direction leaving points[0] along the polyline, averaged over `lookahead_m`."""
    distances = np.hypot(*(points - points[0]).T)
    beyond = np.nonzero(distances >= lookahead_m)[0]
    target = points[beyond[0]] if len(beyond) else points[-1]
    dx, dy = target - points[0]
    return math.atan2(dy, dx)


def _safe_legs(graph: nx.Graph, an: AreaOfNavigation) -> _Legs:
    cached = graph.graph.get("_corridor_legs")
    if isinstance(cached, _Legs) and cached.polylines and len(cached.source) == 2 * graph.number_of_edges():
        return cached
    legs = _empty_legs()
    res = an.resolution_m
    for u, v, data in graph.edges(data=True):
        points = _oriented(data, start=u)
        length = float(data["length_m"])
        look_u = min(max(2 * res, _inner_distance(an, graph.nodes[u]["xy"])), length / 2)
        look_v = min(max(2 * res, _inner_distance(an, graph.nodes[v]["xy"])), length / 2)
        out_u = _heading(points, lookahead_m=look_u)
        out_v = _heading(points[::-1], lookahead_m=look_v)
        a = legs.add(
            source=u,
            target=v,
            length_m=length,
            cost=length,
            heading_out=out_u,
            heading_in=wrap_angle(out_v + math.pi),
            edge=(u, v),
            polyline=points,
            clearance=float(data["min_clearance_m"]),
        )
        b = legs.add(
            source=v,
            target=u,
            length_m=length,
            cost=length,
            heading_out=out_v,
            heading_in=wrap_angle(out_u + math.pi),
            edge=(v, u),
            polyline=points[::-1],
            reverse=a,
            clearance=float(data["min_clearance_m"]),
        )
        legs.reverse[a] = b
    graph.graph["_corridor_legs"] = legs
    return legs


def _inner_distance(an: AreaOfNavigation, xy: tuple[float, float]) -> float:
    col = min(max(int(xy[0] / an.resolution_m), 0), an.width_cells - 1)
    row = min(max(int(xy[1] / an.resolution_m), 0), an.height_cells - 1)
    return float(an.inner_distance_grid_m[row, col])


# ---------------------------------------------------------------------------------------------
# Search


@dataclass(frozen=True, slots=True, kw_only=True)
class _Found:
    legs: tuple[int, ...]
    edge_cost: float
    turn_cost: float


def _turn_weight(weights: Weights, heading_in: float, heading_out: float) -> float:
    """eq (20): w_turn · (180° − α)/180°, α the angle between the two edges (deflection/π)."""
    deflection = abs(wrap_angle(heading_out - heading_in))
    return weights.w_turn * deflection / math.pi


def _search(
    legs: _Legs,
    *,
    goal_xy: tuple[float, float],
    node_xy: Mapping[int, tuple[float, float]] | Points,
    weights: Weights,
) -> _Found | None:
    """A* over legs from START to GOAL; a state is the leg just travelled (turns exact)."""
    gx, gy = goal_xy
    w_length = weights.w_length
    w_turn = weights.w_turn / math.pi
    target, cost, h_out, h_in, reverse, out = (
        legs.target,
        legs.cost,
        legs.heading_out,
        legs.heading_in,
        legs.reverse,
        legs.out,
    )
    heuristic_cache: dict[int, float] = {GOAL: 0.0}

    def heuristic(node: int) -> float:
        value = heuristic_cache.get(node)
        if value is None:
            x, y = node_xy[node]
            value = w_length * math.hypot(x - gx, y - gy)
            heuristic_cache[node] = value
        return value

    best: dict[int, float] = {}
    parent: dict[int, int] = {}
    turn_of: dict[int, float] = {}
    heap: list[tuple[float, float, int]] = []
    for leg in out.get(START, []):
        g = cost[leg]
        if g < best.get(leg, math.inf):
            best[leg] = g
            parent[leg] = -1
            turn_of[leg] = 0.0
            heapq.heappush(heap, (g + heuristic(target[leg]), g, leg))
    pi = math.pi
    two_pi = 2.0 * pi
    closed: set[int] = set()
    while heap:
        _, g, leg = heapq.heappop(heap)
        if leg in closed:
            continue
        closed.add(leg)
        node = target[leg]
        if node == GOAL:
            chain = [leg]
            while parent[chain[-1]] >= 0:
                chain.append(parent[chain[-1]])
            chain.reverse()
            turns = sum(turn_of[item] for item in chain)
            return _Found(legs=tuple(chain), edge_cost=g - turns, turn_cost=turns)
        arriving = h_in[leg]
        back = reverse[leg]
        for following in out.get(node, ()):
            if following == back or following in closed:
                continue
            deflection = abs((h_out[following] - arriving + pi) % two_pi - pi)
            turn = w_turn * deflection
            candidate = g + turn + cost[following]
            if candidate < best.get(following, math.inf):
                best[following] = candidate
                parent[following] = leg
                turn_of[following] = turn
                heapq.heappush(heap, (candidate + heuristic(target[following]), candidate, following))
    return None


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
        u, v = entry.edge
        points = _oriented(roadmap.edges[u, v], start=u)
        total = float(roadmap.edges[u, v]["length_m"])
        rate = per_metre.get((u, v), weights.w_length)
        c_len, c_cost = connect_cost(start_xy, entry.point)
        approach = math.atan2(entry.point[1] - start_xy[1], entry.point[0] - start_xy[0]) if c_len > 1e-9 else None
        for toward, s_end in ((v, total), (u, 0.0)):
            part = sub_polyline(points, entry.s_m, s_end)
            along = abs(s_end - entry.s_m)
            depart = _heading(part, lookahead_m=look) if along > 1e-9 else (approach or 0.0)
            turn = _turn_weight(weights, approach, depart) if approach is not None and along > 1e-9 else 0.0
            arrive = base.heading_in[base.by_edge[(u, v) if toward == v else (v, u)]]
            polyline = np.vstack([np.array(start_xy)[None, :], part])
            legs.add(
                source=START,
                target=toward,
                length_m=c_len + along,
                cost=c_cost + rate * along + turn,
                heading_out=approach or depart,
                heading_in=arrive,
                edge=(START, toward),
                polyline=polyline,
                clearance=_part_clearance(an, polyline),
            )
    for entry in goal_entries:
        u, v = entry.edge
        points = _oriented(roadmap.edges[u, v], start=u)
        total = float(roadmap.edges[u, v]["length_m"])
        rate = per_metre.get((u, v), weights.w_length)
        c_len, c_cost = connect_cost(entry.point, goal_xy)
        leave = math.atan2(goal_xy[1] - entry.point[1], goal_xy[0] - entry.point[0]) if c_len > 1e-9 else None
        for origin, s_begin in ((u, 0.0), (v, total)):
            part = sub_polyline(points, s_begin, entry.s_m)
            along = abs(entry.s_m - s_begin)
            depart = base.heading_out[base.by_edge[(u, v) if origin == u else (v, u)]]
            arrive = _heading(part[::-1], lookahead_m=look) + math.pi if along > 1e-9 else (leave or depart)
            turn = _turn_weight(weights, arrive, leave) if leave is not None and along > 1e-9 else 0.0
            polyline = np.vstack([part, np.array(goal_xy)[None, :]])
            legs.add(
                source=origin,
                target=GOAL,
                length_m=c_len + along,
                cost=c_cost + rate * along + turn,
                heading_out=depart,
                heading_in=leave if leave is not None else wrap_angle(arrive),
                edge=(origin, GOAL),
                polyline=polyline,
                clearance=_part_clearance(an, polyline),
            )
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


def _part_clearance(an: AreaOfNavigation, part: Points) -> float:
    return polyline_clearance(an, part) if len(part) >= 2 else an.clearance_m(float(part[0, 0]), float(part[0, 1]))


def _bottleneck(legs: _Legs) -> float:
    """b*: the largest, over routes START → GOAL, of the least leg clearance (widest path)."""
    width: dict[int, float] = {}
    heap: list[tuple[float, int]] = []
    for leg in legs.out.get(START, []):
        width[leg] = legs.clearance[leg]
        heapq.heappush(heap, (-legs.clearance[leg], leg))
    done: set[int] = set()
    while heap:
        negative, leg = heapq.heappop(heap)
        if leg in done:
            continue
        done.add(leg)
        node = legs.target[leg]
        if node == GOAL:
            return -negative
        for following in legs.out.get(node, ()):
            candidate = min(-negative, legs.clearance[following])
            if candidate > width.get(following, -math.inf):
                width[following] = candidate
                heapq.heappush(heap, (-candidate, following))
    return 0.0


def _join(pieces: Sequence[Points]) -> Points:
    out: list[Points] = [pieces[0]]
    for piece in pieces[1:]:
        out.append(piece[1:] if np.allclose(piece[0], out[-1][-1]) else piece)
    joined = np.vstack(out)
    keep = np.concatenate([[True], np.hypot(*np.diff(joined, axis=0).T) > 1e-9])
    result: Points = joined[keep]
    return result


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
    mode: str,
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


def polyline_clearance(an: AreaOfNavigation, polyline: Points, *, step_m: float | None = None) -> float:
    """Least clearance (distance to obstacles) along a polyline, sampled every half cell."""
    dense = densify(polyline, step_m=0.5 * an.resolution_m if step_m is None else step_m)
    return float(an.clearance_points(dense).min())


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


def _visible_vertices(an: AreaOfNavigation, fast_roadmap: FastRoadmap, point: tuple[float, float]) -> NDArray[np.int64]:
    vertices = fast_roadmap.vertices_m
    if len(vertices) == 0:
        return np.zeros(0, dtype=np.int64)
    part = an.component_of(*point)
    candidates = np.arange(len(vertices))
    origin = np.array(point)[None, :]
    tangent = _tangent(
        vertices, np.broadcast_to(origin, vertices.shape), fast_roadmap.ring_prev_m, fast_roadmap.ring_next_m
    )
    if part is not None:
        tangent &= fast_roadmap.component == part
    candidates = candidates[tangent]
    for samples in (16, 0):
        if len(candidates) == 0:
            return candidates
        starts = np.broadcast_to(origin, (len(candidates), 2))
        candidates = candidates[_mask_clear(an, fast_roadmap.reach, starts, vertices[candidates], samples=samples)]
    if len(candidates) == 0:
        return candidates
    lines = shapely.linestrings(np.stack([np.broadcast_to(origin, (len(candidates), 2)), vertices[candidates]], axis=1))
    visible = shapely.covers(fast_roadmap.polygon, lines) | shapely.covers(an.geometry, lines)
    result: NDArray[np.int64] = candidates[visible]
    return result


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
