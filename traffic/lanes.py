"""Multi-lane corridors along the safe roadmap, cut into segments (paper §3.3, DESIGN §3.7).

Input: the safe roadmap (`traffic.roadmap`), a networkx.Graph whose nodes carry "xy" and
"kind" ("junction" | "end") and whose edges carry "polyline" ((K, 2) metres, starting at the
edge's node attr "u" when present, else at the nearer end), "length_m" and "min_clearance_m" (the
distance from the centreline to the nearest obstacle).

1. Lane width (the paper's static width): w = biggest agent's diameter + 2 × navigation error.
2. A corridor holds n = max(1, ⌊2 · min_clearance / w⌋) parallel lanes, offset from the
   centreline by (k − (n − 1)/2) · w, fewer where the outermost ones do not keep the agents'
   clearance (`lane_fits`); a single lane and every crossing leg are checked too, and what does
   not fit is left out (`LaneGraph.unfit`: the map cannot carry the agents there). With n ≥ 2
   lanes are one-way: the right-hand half runs u → v, the left-hand half v → u (an odd middle
   lane stays two-way); a single lane is two-way and head-on meetings on it are resolved by the
   reservations (one agent waits).
3. Every node is a junction zone, one exclusive segment of length 2·r_j with
   r_j = max(w, widest incident corridor / 2); corridors are trimmed by r_j at both ends, each
   lane line is the trimmed centreline offset with round joins (inner corners cut, not folded),
   and every lane is cut into m = ⌈L / segment_length⌉ pieces of equal length (the same m for
   all lanes of a corridor, so lane k segment i sits beside lane k' segment i).
4. Transitions: along a lane in its direction(s); lane end → junction → lane start of every
   incident corridor (any lane leaving that node); a corridor too short for a segment joins its
   two junctions directly. Strategy 1 keeps agents in their lane; strategy 2 adds lane changes
   to the adjacent same-direction lane, one segment ahead (s_i of lane k → s_{i+1} of lane k'),
   which SIPP takes only when that segment is free; changes towards k + 1 leave from even i,
   towards k − 1 from odd i, so two lane changes never cross (an X that the table would not see);
   and only where the lanes run side by side on segments at least 2 w long.
5. Geometric conflicts (`LaneGraph.conflicting`): segments whose agents could come closer than
   one diameter although the table sees different segments (lanes of corridors meeting at an
   acute angle, a junction crossing passing a lane end's waiting point) are held exclusively
   together by the planner and checked together by the validator. A junction's crossings are
   straight legs from its node to the lane ends touching it (`LaneGraph.crossing_legs`, what
   `traffic.docks` keeps a bay's way in clear of).
6. `LaneGraph.trajectory` turns a plan into timed positions with the one trajectory model,
   `traffic.motion.trajectory_of` (start mid-segment, wait before the exit, junctions through
   their node, lane change as a sideways step): on seeded random instances (12 agents, mixed
   speeds) on the hall, rooms and warehouse roadmaps and a 4-lane corridor, both strategies, the
   validator found no separation below the sum of radii.

The lane graph is a `traffic.planner.SegmentGraph`: traversal time = segment length / speed.
`corridor_densities` feeds the occupancy table's density back into the roadmap edges ("TrD" of
eq (19)).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import networkx as nx
import numpy as np
import shapely
from numpy.typing import NDArray

from corridor.traffic.geometry import point_at_arc, polyline_length, sub_polyline
from corridor.traffic.occupancy import OccupancyTable, SegmentId, Window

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
    agent_diameter_m: float = 0.0  # the biggest agent's: what `conflicting` keeps apart
    segments: dict[str, Segment] = field(default_factory=dict)
    lanes: dict[str, Lane] = field(default_factory=dict)
    edge_lanes: dict[tuple[Hashable, Hashable], list[str]] = field(default_factory=dict)
    _successors: dict[str, list[str]] = field(default_factory=dict)
    _distance_cache: dict[str, dict[SegmentId, float]] = field(default_factory=dict)
    _conflicts: dict[str, tuple[str, ...]] = field(default_factory=dict)
    _midpoints: dict[str, tuple[float, float]] = field(default_factory=dict)
    _legs: dict[str, tuple[Points, ...]] = field(default_factory=dict)
    # what `lane_fits` refused (`build_lanes`): places where the map cannot carry the agents
    unfit: list[str] = field(default_factory=list)

    # SegmentGraph -----------------------------------------------------------------------------
    def segment_ids(self) -> list[SegmentId]:
        return list(self.segments)

    def successors(self, segment_id: SegmentId) -> list[SegmentId]:
        return list(self._successors.get(str(segment_id), ()))

    def successor_ids(self, segment_id: str) -> Sequence[str]:
        """The successors without a copy (read-only; for hot loops)."""
        return self._successors.get(segment_id, ())

    def traversal_time_s(self, segment_id: SegmentId, speed: float) -> float:
        return self.segments[str(segment_id)].length_m / speed

    def conflicting(self, segment_id: SegmentId) -> tuple[SegmentId, ...]:
        """Segments too close to this one to be held at the same time (see `_geometric_conflicts`)."""
        return self._conflicts.get(str(segment_id), ())

    def crossing_legs(self, junction_id: str) -> tuple[Points, ...]:
        """The straight lines an agent crossing junction `junction_id` drives (`traffic.motion`:
        lane end → node → lane start): (2, 2) arrays node → each lane end that touches it (or, for a
        corridor too short for lanes, node → the neighbouring junction's node). Empty for a segment
        that is no junction of the roadmap (a lane, a dock's gate or bay)."""
        return self._legs.get(junction_id, ())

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

    def add_segment(
        self,
        segment: Segment,
        *,
        successors: Sequence[str] = (),
        predecessors: Sequence[str] = (),
        conflicting: Sequence[str] = (),
    ) -> None:
        """Adds a segment (e.g. a docking position off the through lanes) with its transitions and
        conflicts; heuristic caches are dropped."""
        if segment.segment_id in self.segments:
            raise LaneError(f"segment {segment.segment_id!r} exists already")
        for other in (*successors, *predecessors, *conflicting):
            if other not in self.segments:
                raise LaneError(f"segment {segment.segment_id!r}: unknown neighbour {other!r}")
        self.segments[segment.segment_id] = segment
        self._successors[segment.segment_id] = list(successors)
        for other in predecessors:
            self._successors[other].append(segment.segment_id)
        if conflicting:
            self._conflicts[segment.segment_id] = tuple(conflicting)
            for other in conflicting:
                self._conflicts[other] = (*self._conflicts.get(other, ()), segment.segment_id)
        self._distance_cache.clear()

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

    def parts(self) -> dict[str, int]:
        """Segment → the index of its strongly connected part (the biggest part first, ties by the
        smallest segment id): from every segment of a part an agent can drive to every other and
        back. A roadmap in several pieces (an area of navigation in several parts) gives several."""
        graph = nx.DiGraph()
        graph.add_nodes_from(self.segments)
        graph.add_edges_from((s, t) for s, targets in self._successors.items() for t in targets)
        found = sorted(nx.strongly_connected_components(graph), key=lambda part: (-len(part), min(part)))
        return {segment: k for k, part in enumerate(found) for segment in part}

    def midpoint(self, segment_id: SegmentId) -> tuple[float, float]:
        found = self._midpoints.get(str(segment_id))
        if found is None:
            points = self.segments[str(segment_id)].polyline_m
            found = self._midpoints[str(segment_id)] = point_at_arc(points, polyline_length(points) / 2.0)
        return found

    def geometry(self) -> tuple[list[str], shapely.STRtree]:
        """Every segment's drivable geometry (a lane's polyline, a junction's crossing legs), in an
        STRtree, with the segment ids in the tree's order."""
        ids: list[str] = []
        shapes = []
        for segment_id, segment in self.segments.items():
            if segment.kind == "lane":
                points = segment.polyline_m
                shapes.append(shapely.LineString(points) if len(points) > 1 else shapely.Point(points[0]))
            else:
                legs = self.crossing_legs(segment_id)
                shapes.append(shapely.MultiLineString(list(legs)) if legs else shapely.Point(segment.polyline_m[0]))
            ids.append(segment_id)
        return ids, shapely.STRtree(shapes)

    def segment_at(self, x_m: float, y_m: float) -> str:
        """The segment whose drivable geometry passes nearest to (x, y): where a robot that stands
        there is (`Dispatcher.on_off_plan`). The tree is made again when segments were added."""
        found = self.__dict__.get("_tree")
        if found is None or len(found[0]) != len(self.segments):
            found = self.__dict__["_tree"] = self.geometry()
        ids, tree = found
        return ids[int(tree.nearest(shapely.Point(x_m, y_m)))]

    def trajectory(self, windows: Sequence[Window], speed: float) -> tuple[Points, Points]:
        """Timed positions of a plan: (t_s (K,), xy_m (K, 2)), the one trajectory model of
        corridor, `traffic.motion.trajectory_of` (lane centre lines, junctions through their node,
        lane changes as a sideways step, at most `speed`, times strictly increasing)."""
        from corridor.traffic.motion import trajectory_of

        return trajectory_of(self, windows, speed)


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
    lane_fits: Callable[[Points], bool] | None = None,
) -> LaneGraph:
    """Lanes, segments, junction zones and transitions of a safe roadmap (module docstring).

    `lane_fits(points) -> bool`, when given, says whether a lane line keeps the agents' clearance
    (radius + navigation error) from the obstacles; a corridor gets fewer lanes until its outermost
    ones do (the roadmap's `min_clearance_m` is the least over sampled points of the centreline).
    A corridor whose single lane does not fit gets no lane, and a junction crossing leg that does
    not fit loses its transitions (the lane end and the junction are not joined): the map cannot
    carry the agents there, and `LaneGraph.unfit` says where. (The safe roadmap's centrelines keep
    r + e(x) by construction, `traffic.skeleton`; this is the check for any other roadmap.)

    Error handling: raises LaneError for non-positive sizes, an unknown strategy, or a roadmap
    node/edge without the attributes named in the module docstring.
    """
    if not (agent_diameter_m > 0 and navigation_error_m >= 0 and segment_length_m > 0):
        raise LaneError("agent diameter and segment length must be > 0, navigation error >= 0")
    if strategy not in (1, 2):
        raise LaneError(f"strategy must be 1 (fixed lanes) or 2 (lane changes), got {strategy}")
    w = lane_width(agent_diameter_m, navigation_error_m)
    graph = LaneGraph(lane_width_m=w, strategy=strategy, agent_diameter_m=agent_diameter_m)
    n_lanes: dict[tuple[Hashable, Hashable], int] = {}
    for a, b, data in roadmap.edges(data=True):
        clearance = data.get("min_clearance_m")
        if clearance is None or "polyline" not in data:
            raise LaneError(f"roadmap edge ({a}, {b}) lacks 'polyline' or 'min_clearance_m'")
        n = max(1, int(math.floor(2.0 * float(clearance) / w + 1e-9)))
        if lane_fits is not None:  # the clearance is sampled; the area of navigation has the last word
            polyline = np.asarray(data["polyline"], dtype=np.float64).reshape(-1, 2)
            length = polyline_length(polyline)
            while n > 1:
                trim = max(w, n * w / 2.0)
                if length - 2 * trim <= 1e-6:
                    break
                middle = sub_polyline(polyline, trim, length - trim)
                outer = (n - 1) / 2.0 * w
                if all(lane_fits(_offset_line(middle, side * outer)) for side in (-1.0, 1.0)):
                    break
                n -= 1
        n_lanes[(a, b)] = n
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
        length = polyline_length(polyline)
        s0, s1 = radius[u], length - radius[v]
        ju, jv = _junction_id(u), _junction_id(v)
        if s1 - s0 <= 1e-6:  # too short for a segment: the junctions touch
            link(ju, jv)
            link(jv, ju)
            graph.edge_lanes[(u, v)] = []
            continue
        n = n_lanes[key]
        if n == 1 and lane_fits is not None and not lane_fits(sub_polyline(polyline, s0, s1)):
            graph.edge_lanes[(u, v)] = []
            graph.unfit.append(f"corridor {u}-{v}: its one lane keeps no clearance from the obstacles{_near(polyline)}")
            continue
        m = max(1, math.ceil((s1 - s0) / segment_length_m - 1e-9))
        lane_ids: list[str] = []
        for k in range(n):
            offset = (k - (n - 1) / 2.0) * w
            if n == 1 or (n % 2 == 1 and k == (n - 1) // 2):
                direction: Direction = "both"
            else:
                direction = "forward" if offset < 0 else "backward"
            lane_id = f"{u}-{v}/{k}"
            ids = []
            lane_line = _offset_line(sub_polyline(polyline, s0, s1), offset)
            lane_length = polyline_length(lane_line)
            for i in range(m):
                piece = sub_polyline(lane_line, lane_length * i / m, lane_length * (i + 1) / m)
                segment = Segment(
                    segment_id=f"{lane_id}/{i}",
                    kind="lane",
                    length_m=max(lane_length / m, 1e-3),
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
                    # Changes towards higher lane numbers start from even segments, towards lower
                    # ones from odd segments: two agents can never cross each other's diagonal.
                    parity = 0 if y.lane_id == right_id else 1
                    for i in range(m):
                        j = i + step
                        if not (0 <= j < m and i % 2 == parity):
                            continue
                        # Only where the lanes run side by side (not around a bend, where the
                        # offset lanes shift against each other): the sideways step is one width,
                        # and the segments are long enough (2 widths) that whoever waits or starts
                        # beside the step keeps a width away from it.
                        here = graph.segments[x.segment_ids[i]].polyline_m
                        there = graph.segments[y.segment_ids[j]].polyline_m
                        leave, enter = (here[-1], there[0]) if step == 1 else (here[0], there[-1])
                        beside = graph.segments[y.segment_ids[i]]
                        roomy = min(graph.segments[x.segment_ids[i]].length_m, beside.length_m) >= 2 * w
                        if roomy and float(np.hypot(*(leave - enter))) <= 1.2 * w:
                            link(x.segment_ids[i], y.segment_ids[j])
    _size_junctions_by_their_crossings(graph)
    ends, hold_points = _crossings(graph)
    if lane_fits is not None and _unlink_unfit_legs(graph, ends, lane_fits):
        ends, hold_points = _crossings(graph)
    for junction_id, points in ends.items():
        graph._legs[junction_id] = _legs_of(graph, junction_id, points)
    graph._conflicts = _geometric_conflicts(graph, ends, hold_points, clearance_m=agent_diameter_m)
    return graph


def _legs_of(graph: LaneGraph, junction_id: str, ends: Sequence[Points]) -> tuple[Points, ...]:
    node_xy = graph.segments[junction_id].polyline_m[0]
    return tuple(np.array([node_xy, end]) for end in ends if np.hypot(*(end - node_xy)) > 0)


def _unlink_unfit_legs(
    graph: LaneGraph, ends: Mapping[str, Sequence[Points]], lane_fits: Callable[[Points], bool]
) -> bool:
    """Removes the transitions between a junction and the lane end (or the junction) a crossing
    leg runs to, where the leg does not fit; True when any was removed."""
    removed = False
    for junction_id, points in ends.items():
        for leg in _legs_of(graph, junction_id, points):
            if lane_fits(leg):
                continue
            end = leg[1]
            for other, segment in graph.segments.items():
                if other == junction_id or not _ends_at(segment, end):
                    continue
                for a, b in ((junction_id, other), (other, junction_id)):
                    if b in graph._successors.get(a, []):
                        graph._successors[a].remove(b)
                        removed = True
            where = f"({end[0]:.2f}, {end[1]:.2f})"
            graph.unfit.append(f"junction {junction_id}: the crossing to {where} is too close to an obstacle")
    return removed


def _ends_at(segment: Segment, point: Points) -> bool:
    """Whether a lane segment ends at the point, or a junction's node is it."""
    ends = segment.polyline_m[[0, -1]] if segment.kind == "lane" else segment.polyline_m[:1]
    return bool(np.min(np.hypot(*(ends - point).T)) < 1e-9)


def _near(polyline: Points) -> str:
    mid = point_at_arc(polyline, polyline_length(polyline) / 2.0)
    return f" (around ({mid[0]:.2f}, {mid[1]:.2f}))"


def _size_junctions_by_their_crossings(graph: LaneGraph) -> None:
    """A junction's length is at least its longest crossing (lane end → node → lane start), so
    the traversal time the planner gives it is enough at the agents' speed: lane ends sit beside
    the corridor's centreline, further than r_j from the node (up to 1.4 r_j: crossed at r_j's
    pace, that was 1.4× the planned speed)."""
    legs: dict[str, float] = {}
    for source, targets in graph._successors.items():
        for target in targets:
            a, b = graph.segments[source], graph.segments[target]
            if a.kind == b.kind:
                continue
            lane, junction = (a, b) if a.kind == "lane" else (b, a)
            node = junction.polyline_m[0]
            near = min(float(np.hypot(*(lane.polyline_m[0] - node))), float(np.hypot(*(lane.polyline_m[-1] - node))))
            legs[junction.segment_id] = max(legs.get(junction.segment_id, 0.0), near)
    for junction_id, leg in legs.items():
        junction = graph.segments[junction_id]
        if 2.0 * leg > junction.length_m:
            graph.segments[junction_id] = replace(junction, length_m=2.0 * leg)


def _crossings(
    graph: LaneGraph,
) -> tuple[dict[str, list[NDArray[np.float64]]], dict[tuple[str, str], NDArray[np.float64]]]:
    """Per junction, the far ends of its crossing legs (the lane ends touching it, or the node of a
    junction it touches directly); per (junction, lane segment beside it), the lane's hold points
    (where an agent waits before the junction, and where it starts or parks)."""
    from corridor.traffic.motion import HOLD_BACK_SHARE as hold_back_share

    ids = list(graph.segments)
    ends: dict[str, list[NDArray[np.float64]]] = {s: [] for s in ids if graph.segments[s].kind == "junction"}
    hold_points: dict[tuple[str, str], NDArray[np.float64]] = {}
    predecessors: dict[str, set[str]] = {}
    for source, targets in graph._successors.items():
        for target in targets:
            predecessors.setdefault(target, set()).add(source)
    for s in ids:
        segment = graph.segments[s]
        if segment.kind != "lane":
            continue
        for junction in sorted(set(graph._successors[s]) | predecessors.get(s, set())):
            if graph.segments[junction].kind != "junction":
                continue
            node_xy = graph.segments[junction].polyline_m[0]
            line = segment.polyline_m
            assert segment.edge is not None
            u, v = segment.edge
            # Polylines run u -> v: which end touches this junction follows from the topology (a
            # folded offset lane may have its other end nearer to the node).
            if u != v:
                at_v_end = graph.segments[junction].node == v
            elif len(graph.lanes[f"{u}-{v}/{segment.lane}"].segment_ids) > 1:
                at_v_end = segment.index > 0
            else:  # a one-segment loop: both ends touch it; take the nearer
                at_v_end = bool(np.hypot(*(line[-1] - node_xy)) <= np.hypot(*(line[0] - node_xy)))
            near_end = line if at_v_end else line[::-1]
            ends[junction].append(near_end[-1])
            length = polyline_length(near_end)
            # where an agent waits before the junction, and where it starts or parks; and where it
            # waits in a step aside into the lane and back (`traffic.motion`: in at this end, round
            # the lane's inner vertices and back out, waiting HOLD_BACK_SHARE before the way out;
            # measured: 0.29 m from a junction, 0.449 m from an agent crossing it, on a floor plan)
            before = point_at_arc(near_end, max(0.0, length - graph.lane_width_m))
            holds = [before, point_at_arc(near_end, length / 2.0)]
            if s in graph._successors[junction] and junction in graph._successors[s]:
                aside = np.vstack([near_end[-1:], near_end[1:]])
                holds.append(point_at_arc(aside, (1.0 - hold_back_share) * polyline_length(aside)))
            hold_points[(junction, s)] = np.array(holds)
    for junction in ends:  # corridors too short for lanes: the crossing runs node to node
        for other in graph._successors[junction]:
            if graph.segments[other].kind == "junction":
                ends[junction].append(graph.segments[other].polyline_m[0])
    return ends, hold_points


def _geometric_conflicts(
    graph: LaneGraph,
    ends: Mapping[str, Sequence[NDArray[np.float64]]],
    hold_points: Mapping[tuple[str, str], NDArray[np.float64]],
    *,
    clearance_m: float,
) -> dict[str, tuple[str, ...]]:
    """Pairs of segments whose agents could come closer than `clearance_m` (one agent diameter):
    where a jagged centreline folds its lanes onto each other, lanes of corridors meeting at an
    acute angle, a junction whose crossing passes near the waiting point of a lane end. Left out:
    consecutive segments of one lane (agents wait a lane width before the end, see
    `LaneGraph.trajectory`) and a junction with the lane ends whose waiting point is clear of its
    crossings (`ends`, `hold_points`: `_crossings`). Symmetric."""
    import shapely
    from shapely import STRtree

    ids = list(graph.segments)
    geometry = []
    for s in ids:
        segment = graph.segments[s]
        if segment.kind == "lane":
            geometry.append(
                shapely.LineString(segment.polyline_m)
                if len(segment.polyline_m) > 1
                else shapely.Point(segment.polyline_m[0])
            )
        else:
            node_xy = segment.polyline_m[0]
            lines = [shapely.LineString([node_xy, end]) for end in ends[s] if np.hypot(*(end - node_xy)) > 0]
            geometry.append(shapely.MultiLineString(lines) if lines else shapely.Point(node_xy))
    tree = STRtree(geometry)
    left, right = tree.query(geometry, predicate="dwithin", distance=clearance_m)
    found: dict[str, set[str]] = {}
    for a_index, b_index in zip(left.tolist(), right.tolist(), strict=True):
        if a_index >= b_index:
            continue
        a, b = ids[a_index], ids[b_index]
        sa, sb = graph.segments[a], graph.segments[b]
        if (
            sa.kind == "lane"
            and sb.kind == "lane"
            and sa.edge == sb.edge
            and sa.lane == sb.lane
            and abs(sa.index - sb.index) == 1
        ):
            continue
        if sa.kind != sb.kind:
            junction, lane = (a, b) if sa.kind == "junction" else (b, a)
            hold = hold_points.get((junction, lane))
            if hold is not None:
                node_xy = graph.segments[junction].polyline_m[0]
                own_end = graph.segments[lane].polyline_m
                crossings = [
                    shapely.LineString([node_xy, end]) for end in ends[junction]
                    if min(np.hypot(*(end - own_end[0])), np.hypot(*(end - own_end[-1]))) > 1e-9
                ]  # fmt: skip
                if (
                    not crossings
                    or shapely.MultiLineString(crossings).distance(shapely.MultiPoint(hold)) >= clearance_m
                ):
                    continue
        found.setdefault(a, set()).add(b)
        found.setdefault(b, set()).add(a)
    return {s: tuple(sorted(others)) for s, others in found.items()}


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


def _offset_line(points: Points, offset_m: float) -> Points:
    """The lane line `offset_m` to the left of a centreline (shapely's offset with round joins:
    inner corners are cut cleanly instead of folding); averaged vertex normals if that fails."""
    if offset_m == 0.0 or len(points) < 2:
        return points.copy()
    import shapely

    line = shapely.offset_curve(shapely.LineString(points), offset_m, join_style="round", quad_segs=4)
    if isinstance(line, shapely.LineString) and not line.is_empty and len(line.coords) >= 2:
        result: Points = np.asarray(line.coords, dtype=np.float64)
        return result
    return _offset(points, offset_m)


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
