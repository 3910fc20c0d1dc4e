"""The safe roadmap: the centreline of the area of navigation as a graph (paper §3.2, DESIGN §3.5).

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
                 "narrow_passages": list[tuple[float, float]], present when an edge was dropped
                 (below): where the AN's cells connect but no line keeps the margin

Every node sits on a skeleton cell (the cluster cell nearest the cluster's mean) and every edge
runs through the cells of its cluster(s) to it, so edge polylines stay inside the AN.

**Every edge keeps r + e(x)** from the non-free cells, exactly (`AreaOfNavigation.keeps_margin`,
the distance to the cells' squares): what the lanes along it need. The AN's cell centres do; the
lines between them need not, on coarse cells: a diagonal step between two cell centres passes the
corner the cells share (on 1 m cells, through a shelf corner: 0.25 m inside an agent of radius
0.25 m), and a simplified chord the AN polygon holds can cut a wall's corner (0.006 m from it on
a 1 m-cell floor plan). So a chain's step that does not keep the margin goes round through the
AN's cells (4-neighbours), the simplification (Douglas-Peucker, 0.5 cells) keeps only chords
that keep it, and an edge with a step that cannot go round (two cells that touch only at a
corner) is dropped: the type cannot pass there. Graph attr "narrow_passages" lists where
(world metres), and nodes left without an edge are dropped with it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import networkx as nx
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from shapely.geometry import LineString

from corridor.traffic.geometry import densify, polyline_length
from corridor.traffic.legsearch import EdgeKey, Points, _inner_distance, _oriented, _safe_legs
from corridor.traffic.navarea import MARGIN_STEP_M, MARGIN_TOLERANCE_M, AreaOfNavigation

#: Safe roadmap: simplification of the centreline polylines, in cells.
SAFE_SIMPLIFY_CELLS = 0.5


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
        chain = _safe_chain(an, points)
        if chain is None:  # no line through this passage keeps r + e(x): the type cannot pass
            graph.graph.setdefault("narrow_passages", []).append(_narrowest(an, points))
            return
        simplified = _simplify_safe(an, chain, SAFE_SIMPLIFY_CELLS * res)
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
    if graph.graph.get("narrow_passages"):
        graph = _without_isolated_nodes(graph)
    for node in graph.nodes:
        graph.nodes[node]["kind"] = "end" if graph.degree(node) <= 1 else "junction"
    return graph


def _without_isolated_nodes(graph: nx.Graph) -> nx.Graph:
    """The graph without the nodes a dropped edge left alone, relabelled 0..N-1 in order (edge
    attr "u" follows)."""
    keep = [n for n in sorted(graph.nodes) if graph.degree(n) > 0]
    if not keep:
        return graph
    mapping = {n: k for k, n in enumerate(keep)}
    out = nx.Graph(**graph.graph)
    for n in keep:
        out.add_node(mapping[n], **graph.nodes[n])
    for a, b, data in graph.edges(data=True):
        out.add_edge(mapping[a], mapping[b], **{**data, "u": mapping[data["u"]]})
    return out


def _step_margins(an: AreaOfNavigation, points: Points) -> NDArray[np.float64]:
    """Per step of a polyline, the least margin (exact clearance − r − e(x)) along it."""
    return an.segment_margins(points[:-1], points[1:])


def _safe_chain(an: AreaOfNavigation, points: Points) -> Points | None:
    """The skeleton chain with every step keeping r + e(x) from the non-free cells exactly
    (`AreaOfNavigation.keeps_margin`). A diagonal step between cell centres passes the corner its
    two cells share (through it, where both other cells are blocked: 0 m from a shelf corner on
    1 m cells); such a step goes through the AN's cells instead (`_detour`). None when a step has
    no such way round: the AN's cells touch there, but no line through keeps the margin."""
    if len(points) < 2:
        return points
    bad = np.nonzero(_step_margins(an, points) < -MARGIN_TOLERANCE_M)[0]
    if not len(bad):
        return points
    out: list[Points] = [points[:1]]
    previous = 0
    for step in bad.tolist():
        out.append(points[previous + 1 : step + 1])
        detour = _detour(an, points[step], points[step + 1])
        if detour is None:
            return None
        out.append(detour[1:-1])
        previous = step
    out.append(points[previous + 1 :])
    return np.vstack(out)


def _detour(an: AreaOfNavigation, a: Points, b: Points) -> Points | None:
    """The shortest 4-connected path of AN cell centres from a's cell to b's, within a cell of
    the box the two span, if it keeps the margin (steps between 4-neighbours in the AN do, but
    for e(x) changing between the cells); None otherwise."""
    res = an.resolution_m
    ca = (int(a[1] // res), int(a[0] // res))
    cb = (int(b[1] // res), int(b[0] // res))
    r0, r1 = max(min(ca[0], cb[0]) - 1, 0), min(max(ca[0], cb[0]) + 1, an.height_cells - 1)
    c0, c1 = max(min(ca[1], cb[1]) - 1, 0), min(max(ca[1], cb[1]) + 1, an.width_cells - 1)
    if not (an.mask[ca] and an.mask[cb]):
        return None
    parent: dict[tuple[int, int], tuple[int, int]] = {ca: ca}
    frontier = [ca]
    while frontier and cb not in parent:
        following: list[tuple[int, int]] = []
        for row, col in frontier:
            for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
                cell = (row + dr, col + dc)
                if r0 <= cell[0] <= r1 and c0 <= cell[1] <= c1 and cell not in parent and an.mask[cell]:
                    parent[cell] = (row, col)
                    following.append(cell)
        frontier = following
    if cb not in parent:
        return None
    cells = [cb]
    while cells[-1] != ca:
        cells.append(parent[cells[-1]])
    middle = np.array([[(col + 0.5) * res, (row + 0.5) * res] for row, col in cells[::-1][1:-1]]).reshape(-1, 2)
    path = np.vstack([a[None, :], middle, b[None, :]])
    return path if bool(np.all(_step_margins(an, path) >= -MARGIN_TOLERANCE_M)) else None


def _simplify_safe(an: AreaOfNavigation, points: Points, tolerance_m: float) -> Points:
    """Douglas-Peucker of a chain whose every chord stays inside the AN polygon and keeps the
    margin (`AreaOfNavigation.keeps_margin`): a chord within the tolerance that cuts a corner closer
    than r + e(x) is split further. (The AN polygon alone admits such chords on coarse cells: it
    reaches an obstacle's face where the cells beside it are in the AN; measured on a 1 m-cell
    floor plan, a simplified centreline 0.006 m from a wall's corner.)"""
    if len(points) <= 2:
        return points
    keep = np.zeros(len(points), dtype=np.bool_)
    keep[[0, -1]] = True
    stack = [(0, len(points) - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        a, b = points[i], points[j]
        inner = points[i + 1 : j]
        d = b - a
        norm = math.hypot(*d)
        if norm > 1e-12:
            deviation = np.abs(d[0] * (inner[:, 1] - a[1]) - d[1] * (inner[:, 0] - a[0])) / norm
        else:
            deviation = np.hypot(*(inner - a).T)
        k = int(np.argmax(deviation))
        chord = points[[i, j]]
        if deviation[k] <= tolerance_m and an.covers_line(chord) and an.keeps_margin(chord):
            continue
        split = i + 1 + k if deviation[k] > tolerance_m else (i + j) // 2
        keep[split] = True
        stack.extend(((i, split), (split, j)))
    return points[keep]


def _narrowest(an: AreaOfNavigation, points: Points) -> tuple[float, float]:
    """Where along a chain the margin is least (a dropped passage's location, for reports)."""
    dense = densify(points, step_m=MARGIN_STEP_M) if len(points) > 1 else points
    x, y = dense[int(np.argmin(an.margin_points(dense)))]
    return float(x), float(y)


def polyline_clearance(an: AreaOfNavigation, polyline: Points, *, step_m: float | None = None) -> float:
    """Least clearance (exact distance to obstacles) along a polyline, sampled every half cell or
    MARGIN_STEP_M, whichever is less."""
    dense = densify(polyline, step_m=min(0.5 * an.resolution_m, MARGIN_STEP_M) if step_m is None else step_m)
    return float(an.clearance_points(dense).min())
