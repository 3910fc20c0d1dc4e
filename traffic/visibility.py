"""The fast roadmap: the reduced visibility graph of the area of navigation (paper §3.2, eq 25).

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

Where a component's visibility graph still falls apart (passages the smoothing closed and the
narrow-vertex pass missed, door jambs that see only each other), `_bridge_fragments` joins the
safe roadmap's centrelines there as chains of vertices and links the cut-off vertices to every
vertex they see: the fast roadmap is connected wherever the safe one is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import networkx as nx
import numpy as np
import shapely
from numpy.typing import NDArray
from scipy import ndimage
from shapely.geometry import MultiPolygon, Polygon

from corridor.traffic.geometry import polygon_parts
from corridor.traffic.legsearch import Points, _fast_legs, _Legs
from corridor.traffic.navarea import AreaOfNavigation

#: Fast roadmap: erosion, then simplification of the AN polygon, in cells.
FAST_ERODE_CELLS = 0.9
FAST_SIMPLIFY_CELLS = 0.8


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
    for k in range(first, len(vertices)):  # each added vertex to the others it sees, each pair once

        def linked(others: NDArray[np.int64], k: int = k) -> NDArray[np.bool_]:
            return np.asarray((others >= first) & (others <= k), dtype=np.bool_)

        _link_visible(
            an, graph, polygon, reach, vertices, prevs, nexts, component, k, tangent_only=True, skip=linked
        )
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
    skip: Callable[[NDArray[np.int64]], NDArray[np.bool_]] | None = None,
) -> None:
    """Edges from vertex `hub` to the vertices of its component it sees (inside the smoothed
    polygon or the AN), optionally only those tangent at their far end; `skip` masks candidates
    out (the added vertices link each pair once)."""
    others = np.nonzero((component == component[hub]) & (np.arange(len(vertices)) != hub))[0]
    if skip is not None:
        others = others[~skip(others)]
    if len(others) == 0:
        return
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
