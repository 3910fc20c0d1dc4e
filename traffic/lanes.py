"""Multi-lane corridors along the safe roadmap, cut into segments (paper §3.3, DESIGN §3.7).

Input: the safe roadmap (`traffic.roadmap`), a networkx.Graph whose nodes carry "xy" and
"kind" ("junction" | "end") and whose edges carry "polyline" ((K, 2) metres, starting at the
edge's node attr "u" when present, else at the nearer end), "length_m" and "min_clearance_m" (the
distance from the centreline to the nearest obstacle).

1. Lane width (the paper's static width): w = biggest agent's diameter + 2 × navigation error.
2. A corridor holds n = max(1, ⌊2 · min_clearance / w⌋) parallel lanes, offset from the
   centreline by (k − (n − 1)/2) · w. With n ≥ 2 lanes are one-way: the right-hand half runs
   u → v, the left-hand half v → u (an odd middle lane stays two-way); a single lane is two-way
   and head-on meetings on it are resolved by the reservations (one agent waits).
3. Every node is a junction zone, one exclusive segment of length 2·r_j with
   r_j = max(w, widest incident corridor / 2); corridors are trimmed by r_j at both ends and cut
   into m = ⌈L / segment_length⌉ segments of equal length (the same cut for all lanes of a
   corridor, so lane k segment i sits beside lane k' segment i).
4. Transitions: along a lane in its direction(s); lane end → junction → lane start of every
   incident corridor (any lane leaving that node); a corridor too short for a segment joins its
   two junctions directly. Strategy 1 keeps agents in their lane; strategy 2 adds lane changes
   to the adjacent same-direction lane, one segment ahead (s_i of lane k → s_{i+1} of lane k'),
   which SIPP takes only when that segment is free.

The lane graph is a `traffic.planner.SegmentGraph`: traversal time = segment length / speed.
`corridor_densities` feeds the occupancy table's density back into the roadmap edges ("TrD" of
eq (19)).
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import networkx as nx
import numpy as np
from numpy.typing import NDArray

from traffic.occupancy import OccupancyTable, SegmentId, Window

Direction = Literal["forward", "backward", "both"]  # forward: from the edge's u to its v
Points = NDArray[np.float64]


class LaneError(ValueError):
    """A roadmap that lanes cannot be built on (missing attributes, bad parameters)."""


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Segment:
    segment_id: str
    kind: Literal["lane", "junction"]
    length_m: float
    polyline_m: Points  # u → v order for lane segments; the node point for a junction
    edge: tuple[Hashable, Hashable] | None = None  # (u, v) of the roadmap edge, u = polyline start
    lane: int = -1
    index: int = -1
    direction: Direction = "both"
    node: Hashable | None = None  # junction node


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Lane:
    lane_id: str
    edge: tuple[Hashable, Hashable]
    offset_m: float  # > 0: left of u → v
    direction: Direction
    segment_ids: tuple[str, ...]  # in u → v order


@dataclass(eq=False)
class LaneGraph:
    """Lanes, segments and their transitions; a SegmentGraph for the planner."""

    lane_width_m: float
    strategy: int
    segments: dict[str, Segment] = field(default_factory=dict)
    lanes: dict[str, Lane] = field(default_factory=dict)
    edge_lanes: dict[tuple[Hashable, Hashable], list[str]] = field(default_factory=dict)
    _successors: dict[str, list[str]] = field(default_factory=dict)
    _distance_cache: dict[str, dict[SegmentId, float]] = field(default_factory=dict)

    # SegmentGraph -----------------------------------------------------------------------------
    def segment_ids(self) -> list[SegmentId]:
        return list(self.segments)

    def successors(self, segment_id: SegmentId) -> list[SegmentId]:
        return list(self._successors.get(str(segment_id), ()))

    def traversal_time_s(self, segment_id: SegmentId, speed: float) -> float:
        return self.segments[str(segment_id)].length_m / speed

    def conflicting(self, segment_id: SegmentId) -> tuple[SegmentId, ...]:
        del segment_id
        return ()

    def heuristic_s(self, goal: SegmentId, speed: float) -> dict[SegmentId, float]:
        """Least time from entering each segment to entering `goal` (reverse Dijkstra, metres
        cached per goal)."""
        metres = self._distance_cache.get(str(goal))
        if metres is None:
            metres = self._distance_cache[str(goal)] = self._distances_to(str(goal))
        return {s: d / speed for s, d in metres.items()}

    def _distances_to(self, goal: str) -> dict[SegmentId, float]:
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import dijkstra

        ids = list(self.segments)
        index = {s: k for k, s in enumerate(ids)}
        rows, cols, weights = [], [], []
        for s, targets in self._successors.items():
            for t in targets:
                # reversed edge t -> s costs the time spent in s
                rows.append(index[t])
                cols.append(index[s])
                weights.append(max(self.segments[s].length_m, 1e-9))
        matrix = csr_matrix((weights, (rows, cols)), shape=(len(ids), len(ids)))
        dist = dijkstra(matrix, directed=True, indices=index[goal])
        return {ids[k]: float(d) for k, d in enumerate(dist) if math.isfinite(d)}

    # Queries ----------------------------------------------------------------------------------
    def junction_of(self, node: Hashable) -> str:
        return _junction_id(node)

    def lane_segments(self, u: Hashable, v: Hashable, *, direction: Direction | None = None) -> list[list[str]]:
        """Segment ids of the lanes of corridor (u, v), each in the travel order u → v (lanes whose
        direction does not allow u → v are left out); `direction` filters further."""
        found: list[list[str]] = []
        key = (u, v) if (u, v) in self.edge_lanes else (v, u)
        for lane_id in self.edge_lanes.get(key, []):
            lane = self.lanes[lane_id]
            forward = lane.edge == (u, v)
            allowed = lane.direction == "both" or (lane.direction == "forward") == forward
            if not allowed or (direction is not None and lane.direction != direction):
                continue
            found.append(list(lane.segment_ids) if forward else list(reversed(lane.segment_ids)))
        return found

    def midpoint(self, segment_id: SegmentId) -> tuple[float, float]:
        points = self.segments[str(segment_id)].polyline_m
        x, y = _point_at(points, _length(points) / 2.0)
        return x, y

    def nearest_segment(self, x_m: float, y_m: float) -> str:
        best, best_d = "", math.inf
        for s in self.segments:
            mx, my = self.midpoint(s)
            d = (mx - x_m) ** 2 + (my - y_m) ** 2
            if d < best_d:
                best, best_d = s, d
        return best

    def trajectory(self, windows: Sequence[Window], speed: float) -> tuple[Points, Points]:
        """Timed positions of a plan: (t_s (K,), xy_m (K, 2)). In every window the agent runs
        along the segment at `speed` from its entry end and waits at the exit end; a junction is
        crossed through its node point. The end of an infinite window is left out."""
        times: list[float] = []
        points: list[tuple[float, float]] = []
        for k, (segment_id, t_in, t_out) in enumerate(windows):
            segment = self.segments[str(segment_id)]
            path = segment.polyline_m
            if segment.kind == "lane" and k + 1 < len(windows):
                path = self._oriented(segment, str(windows[k + 1][0]), entering=False)
            elif segment.kind == "lane" and k > 0:
                path = self._oriented(segment, str(windows[k - 1][0]), entering=True)
            cumulative = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
            for s_m, xy in zip(cumulative, path, strict=True):
                times.append(t_in + s_m / speed)
                points.append((float(xy[0]), float(xy[1])))
            if math.isfinite(t_out) and t_out > times[-1]:
                times.append(t_out)
                points.append(points[-1])
        t = np.maximum.accumulate(np.array(times))
        return t, np.array(points)

    def _oriented(self, segment: Segment, neighbour: str, *, entering: bool) -> Points:
        """The segment polyline in travel order, knowing the next (or previous) segment."""
        forward = segment.polyline_m
        other = self.segments[neighbour]
        ox, oy = self.midpoint(neighbour) if other.kind == "lane" else tuple(other.polyline_m[0])
        d_end = math.hypot(forward[-1, 0] - ox, forward[-1, 1] - oy)
        d_start = math.hypot(forward[0, 0] - ox, forward[0, 1] - oy)
        next_at_end = d_end <= d_start
        keep = next_at_end if not entering else not next_at_end
        return forward if keep else forward[::-1]


def _junction_id(node: Hashable) -> str:
    return f"j:{node}"


def lane_width(agent_diameter_m: float, navigation_error_m: float) -> float:
    """The paper's static lane width: the biggest agent's diameter plus twice the navigation error."""
    return agent_diameter_m + 2.0 * navigation_error_m


def build_lanes(
    roadmap: nx.Graph,
    *,
    agent_diameter_m: float,
    navigation_error_m: float,
    segment_length_m: float,
    strategy: int = 2,
) -> LaneGraph:
    """Lanes, segments, junction zones and transitions of a safe roadmap (module docstring).

    Error handling: raises LaneError for non-positive sizes, an unknown strategy, or a roadmap
    node/edge without the attributes named in the module docstring.
    """
    if not (agent_diameter_m > 0 and navigation_error_m >= 0 and segment_length_m > 0):
        raise LaneError("agent diameter and segment length must be > 0, navigation error >= 0")
    if strategy not in (1, 2):
        raise LaneError(f"strategy must be 1 (fixed lanes) or 2 (lane changes), got {strategy}")
    w = lane_width(agent_diameter_m, navigation_error_m)
    graph = LaneGraph(lane_width_m=w, strategy=strategy)
    n_lanes: dict[tuple[Hashable, Hashable], int] = {}
    for a, b, data in roadmap.edges(data=True):
        clearance = data.get("min_clearance_m")
        if clearance is None or "polyline" not in data:
            raise LaneError(f"roadmap edge ({a}, {b}) lacks 'polyline' or 'min_clearance_m'")
        n_lanes[(a, b)] = max(1, int(math.floor(2.0 * float(clearance) / w + 1e-9)))
    radius: dict[Hashable, float] = {}
    for node, data in roadmap.nodes(data=True):
        if "xy" not in data:
            raise LaneError(f"roadmap node {node!r} lacks 'xy'")
        widths = [n * w / 2.0 for (a, b), n in n_lanes.items() if node in (a, b)]
        radius[node] = max([w, *widths])
        xy = np.array([data["xy"]], dtype=np.float64).reshape(1, 2)
        junction = Segment(
            segment_id=_junction_id(node),
            kind="junction",
            length_m=2 * radius[node],
            polyline_m=xy,
            node=node,
        )
        graph.segments[junction.segment_id] = junction
        graph._successors[junction.segment_id] = []

    def link(source: str, target: str) -> None:
        if target not in graph._successors[source]:
            graph._successors[source].append(target)

    for a, b, data in roadmap.edges(data=True):
        polyline = np.asarray(data["polyline"], dtype=np.float64).reshape(-1, 2)
        u, v = _orient(roadmap, a, b, data, polyline)
        key = (a, b)
        length = _length(polyline)
        s0, s1 = radius[u], length - radius[v]
        ju, jv = _junction_id(u), _junction_id(v)
        if s1 - s0 <= 1e-6:  # too short for a segment: the junctions touch
            link(ju, jv)
            link(jv, ju)
            graph.edge_lanes[(u, v)] = []
            continue
        n = n_lanes[key]
        m = max(1, math.ceil((s1 - s0) / segment_length_m - 1e-9))
        cuts = np.linspace(s0, s1, m + 1)
        lane_ids: list[str] = []
        for k in range(n):
            offset = (k - (n - 1) / 2.0) * w
            if n == 1 or (n % 2 == 1 and k == (n - 1) // 2):
                direction: Direction = "both"
            else:
                direction = "forward" if offset < 0 else "backward"
            lane_id = f"{u}-{v}/{k}"
            ids = []
            for i in range(m):
                piece = _offset(_cut(polyline, float(cuts[i]), float(cuts[i + 1])), offset)
                segment = Segment(
                    segment_id=f"{lane_id}/{i}",
                    kind="lane",
                    length_m=float(cuts[i + 1] - cuts[i]),
                    polyline_m=piece,
                    edge=(u, v),
                    lane=k,
                    index=i,
                    direction=direction,
                )
                graph.segments[segment.segment_id] = segment
                graph._successors[segment.segment_id] = []
                ids.append(segment.segment_id)
            lane = Lane(lane_id=lane_id, edge=(u, v), offset_m=offset, direction=direction, segment_ids=tuple(ids))
            graph.lanes[lane_id] = lane
            lane_ids.append(lane_id)
            if direction in ("forward", "both"):
                link(ju, ids[0])
                for first, second in zip(ids, ids[1:], strict=False):
                    link(first, second)
                link(ids[-1], jv)
            if direction in ("backward", "both"):
                link(jv, ids[-1])
                for first, second in zip(ids[1:], ids, strict=False):
                    link(first, second)
                link(ids[0], ju)
        graph.edge_lanes[(u, v)] = lane_ids
        if strategy == 2:
            for left_id, right_id in zip(lane_ids, lane_ids[1:], strict=False):
                left, right = graph.lanes[left_id], graph.lanes[right_id]
                if left.direction != right.direction or left.direction == "both":
                    continue
                step = 1 if left.direction == "forward" else -1
                for x, y in ((left, right), (right, left)):
                    for i in range(m):
                        j = i + step
                        if 0 <= j < m:
                            link(x.segment_ids[i], y.segment_ids[j])
    return graph


def corridor_densities(
    roadmap: nx.Graph, lanes: LaneGraph, table: OccupancyTable, t0_s: float, t1_s: float
) -> dict[tuple[Hashable, Hashable], float]:
    """Traffic density of every corridor over [t0, t1) from the table (reserved share of its
    segment-time), also written to the roadmap edges' "traffic_density" for eq (19)."""
    found: dict[tuple[Hashable, Hashable], float] = {}
    for (u, v), lane_ids in lanes.edge_lanes.items():
        ids: list[SegmentId] = [s for lane_id in lane_ids for s in lanes.lanes[lane_id].segment_ids]
        density = table.density(ids, t0_s, t1_s) if ids else 0.0
        found[(u, v)] = density
        if roadmap.has_edge(u, v):
            roadmap.edges[u, v]["traffic_density"] = density
    return found


def _orient(
    roadmap: nx.Graph, a: Hashable, b: Hashable, data: Mapping[str, object], polyline: Points
) -> tuple[Hashable, Hashable]:
    start = data.get("u")
    if start == a or (start is None and a == b):
        return a, b
    if start == b:
        return b, a
    xa = np.asarray(roadmap.nodes[a]["xy"], dtype=np.float64)
    xb = np.asarray(roadmap.nodes[b]["xy"], dtype=np.float64)
    if np.hypot(*(polyline[0] - xa)) <= np.hypot(*(polyline[0] - xb)):
        return a, b
    return b, a


def _length(points: Points) -> float:
    if len(points) < 2:
        return 0.0
    return float(np.hypot(*np.diff(points, axis=0).T).sum())


def _point_at(points: Points, s_m: float) -> tuple[float, float]:
    if len(points) == 1:
        return float(points[0, 0]), float(points[0, 1])
    cumulative = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    return float(np.interp(s_m, cumulative, points[:, 0])), float(np.interp(s_m, cumulative, points[:, 1]))


def _cut(points: Points, s0_m: float, s1_m: float) -> Points:
    """The part of a polyline between arc lengths s0 and s1."""
    cumulative = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    inner = (cumulative > s0_m) & (cumulative < s1_m)
    start = _point_at(points, s0_m)
    end = _point_at(points, s1_m)
    return np.vstack([np.array([start]), points[inner], np.array([end])])


def _offset(points: Points, offset_m: float) -> Points:
    """The polyline moved sideways by `offset_m` (> 0: to the left), with averaged vertex normals."""
    if offset_m == 0.0 or len(points) < 2:
        return points.copy()
    tangents = np.diff(points, axis=0)
    norms = np.hypot(tangents[:, 0], tangents[:, 1])
    tangents = tangents / np.maximum(norms, 1e-12)[:, None]
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
    vertex = np.vstack([normals[:1], normals[:-1] + normals[1:], normals[-1:]])
    vertex /= np.maximum(np.hypot(vertex[:, 0], vertex[:, 1]), 1e-12)[:, None]
    result: Points = points + offset_m * vertex
    return result
