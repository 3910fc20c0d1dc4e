"""Docking positions, pure (DESIGN §3.7): spurs beside the outermost lanes, off the through lanes.

A dock is a spur beside the outermost lane of a corridor, one lane width further out, reachable only
from the lane segment before it and left only into the segment after it (in the lane's direction).
No transition passes through a dock, so a parked agent (which holds its dock to t = ∞) never blocks
through traffic. Beside a corridor of a single two-way lane a spur goes on either side, entered from
and left into both segments beside it. The spurs beside one-way lanes are placed first (maps with
room for them keep the layout they had); those beside two-way lanes only while docks are missing:
measured on the explored floor plans of `corridor bench navigation`, where most corridors hold one
two-way lane, the one-way spurs alone gave 3, 0 and 6 docks for a fleet of 6 (it needs 7), 14 with
both.

Docks are counted per part of the lane graph (`LaneGraph.parts`; an explored map's AN can fall into
rooms the map knows the doors of too poorly): a dock alone in its part does not count towards the
number asked for, since no mission can leave it (on the fully explored floor plan, seed 3, with two
types: 14 docks in 9 parts, 6 of them alone, too few for the fleet; counted so, 22).

A dock is two segments: the **gate** (`gate:N`, between the lane and the bay, one lane width long,
in conflict with the lane segments before and after it: the way in and out passes within a body's
length of their shared boundary, so nobody may be there meanwhile) and the **bay** (`dock:N`, where
the agent parks, in conflict with its gate only). In: before → gate → bay; out: bay → gate → after.
Measured before the gate existed: an agent leaving its dock came 0.476 m (< one diameter) from one
passing on the lane, in windows the table saw as disjoint. The gate's node, where an agent waits in
it, is half a lane width from the bay: measured before the bay was in conflict with it, an agent
stopped in the gate (cut before the bay another one stood on) stood 0.35 m from that one.

The **way** of a dock is the straight line an agent drives in and out (`traffic.motion`): from the
boundary of `before` and `after` through the gate's node to the bay, one lane width. A candidate is
placed only where its way

- keeps the agents' clearance from the obstacles, when the layout passes `way_fits` (exactly, to the
  blocked cells: `way_keeps_margin`). `inside` (the AN polygon, drawn half a cell beyond the AN's
  cell centres) alone let bays sit beside a shelf's end on 1 m-cell maps: measured on a generated
  4 m-aisle warehouse, 5 bays whose way passed 0.17 m from a shelf, agents of radius 0.25 m
  0.083 m inside it;
- keeps one agent diameter (`LaneGraph.agent_diameter_m`) from every segment it is not in conflict
  with: the lanes other than `before` and `after`, and the crossing legs of every junction
  (`LaneGraph.crossing_legs`), so an agent waiting or crossing there never comes closer than the sum
  of radii to one on the way, whatever the table's windows. Placing bays so (instead of giving the
  gate more conflicts, which deadlocked hall runs) keeps the gate's zone to its two lane segments.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from corridor.traffic.geometry import densify
from corridor.traffic.lanes import LaneGraph, Segment
from corridor.traffic.navarea import AreaOfNavigation
from corridor.traffic.obstacle_margin import distance_to_obstacles
from corridor.traffic.world import Workspace

Points = NDArray[np.float64]


def _normal(points: Points) -> tuple[float, float]:
    dx, dy = points[-1] - points[0]
    norm = math.hypot(dx, dy) or 1.0
    return -dy / norm, dx / norm


DOCK_CLEARANCE_SHARE = 0.85  # a dock keeps this share of a lane width from every lane's centreline
WAY_TOLERANCE_M = 1e-3  # as the lanes' clearance check (outermost lanes run on the AN's boundary)
WAY_STEP_M = 0.05  # the way is checked at points this far apart


def way_keeps_margin(an: AreaOfNavigation, radius_m: float) -> Callable[[Points], bool]:
    """A `way_fits` for `add_docks`: whether every point of a polyline (densified to WAY_STEP_M)
    keeps `radius_m` + e(x) from the AN's blocked cells (obstacles, unknown, the map's outside),
    within WAY_TOLERANCE_M. The distance is exact, to the cells' squares
    (`traffic.obstacle_margin.distance_to_obstacles` on the AN's grid): the AN's clearance field is
    interpolated between cell centres and reads too much beside an obstacle's side on coarse cells
    (1 m cells, 0.17 m from a shelf's end: 0.37 m)."""
    blocked = Workspace(name="area of navigation (blocked cells)", occupied=~an.free, resolution_m=an.resolution_m)

    def fits(points: Points) -> bool:
        dense = densify(np.asarray(points, dtype=np.float64).reshape(-1, 2), step_m=WAY_STEP_M)
        need = radius_m + an.error_points(dense) - WAY_TOLERANCE_M
        return bool(np.all(distance_to_obstacles(blocked, dense) >= need))

    return fits


def _distance_to_polyline(points: Points, x: float, y: float) -> float:
    if len(points) == 1:
        return math.hypot(points[0, 0] - x, points[0, 1] - y)
    a, b = points[:-1], points[1:]
    d = b - a
    length2 = np.maximum((d * d).sum(axis=1), 1e-18)
    t = np.clip(((np.array([x, y]) - a) * d).sum(axis=1) / length2, 0.0, 1.0)
    nearest = a + t[:, None] * d
    return float(np.min(np.hypot(nearest[:, 0] - x, nearest[:, 1] - y)))


def _exit_end(lanes: LaneGraph, before: str, after: str) -> int:
    """Which end of `before`'s polyline (0 or 1) it shares with `after`."""
    a = lanes.segments[before].polyline_m
    b = lanes.segments[after].polyline_m
    ends = [a[0], a[-1]]
    gaps = [min(math.dist(e, b[0]), math.dist(e, b[-1])) for e in ends]
    return 0 if gaps[0] < gaps[1] else 1


def add_docks(
    lanes: LaneGraph,
    *,
    count: int,
    inside: Any,
    spacing_m: float | None = None,
    way_fits: Callable[[Points], bool] | None = None,
) -> list[str]:
    """Add up to `count` dock spurs to the lane graph (module docstring); returns their ids.

    `inside(x, y) -> bool` says whether a point is in the area of navigation; `way_fits(points) ->
    bool`, when given, whether a dock's way (a (2, 2) polyline) keeps the agents' clearance from the
    obstacles (`way_keeps_margin`). Candidates are the boundaries between consecutive segments of
    every corridor's outermost one-way lanes, then of its single two-way lane (both sides), tried in
    a deterministic order spread over the corridors; docks are at least `spacing_m` apart (default
    two lane widths), and their ways keep one agent diameter from every segment but the two beside
    them. Placing stops when `count` docks lie in parts of the lane graph holding two or more (a
    lone dock in its part is added but not counted: module docstring).
    """
    width = lanes.lane_width_m
    spacing = 2.0 * width if spacing_m is None else spacing_m
    one_way, two_way = _candidates(lanes)
    junctions = [(seg.polyline_m[0], seg.length_m / 2.0) for seg in lanes.segments.values() if seg.kind == "junction"]
    lane_points = {sid: seg.polyline_m for sid, seg in lanes.segments.items() if seg.kind == "lane"}
    geometry_ids, geometry = lanes.geometry()  # before any dock: gates and bays are not in it
    part_of = lanes.parts()
    in_part: Counter[int] = Counter()
    docks: list[str] = []
    placed: list[tuple[float, float]] = []
    # the spurs beside one-way lanes first (the layouts of maps with room for them stay as they
    # were), then those beside single two-way lanes where the fleet still lacks docks
    for both_ways, candidates in ((False, one_way), (True, two_way)):
        for before, after, (x, y) in candidates:
            if sum(n for n in in_part.values() if n >= 2) >= count:
                break  # a lone dock in its part of the lanes does not count: no mission can leave it
            if not inside(x, y) or any(math.hypot(x - px, y - py) < spacing for px, py in placed):
                continue
            # clear of junction crossings, and of every lane's centreline (its own lane's included)
            if any(math.hypot(x - node[0], y - node[1]) < r_j + width for node, r_j in junctions):
                continue
            if any(_distance_to_polyline(pts, x, y) < DOCK_CLEARANCE_SHARE * width for pts in lane_points.values()):
                continue
            bx, by = lanes.segments[before].polyline_m[[0, -1]][_exit_end(lanes, before, after)]
            way = np.array([[bx, by], [x, y]], dtype=np.float64)
            if way_fits is not None and not way_fits(way):
                continue
            reach = lanes.agent_diameter_m - WAY_TOLERANCE_M  # closer than one diameter (lanes w ≥ d apart are fine)
            near = geometry.query(shapely.LineString(way), predicate="dwithin", distance=reach)
            if any(geometry_ids[k] not in (before, after) for k in near.tolist()):
                continue
            dock_id = f"dock:{len(docks)}"
            gate_id = f"gate:{len(docks)}"
            gate = Segment(
                segment_id=gate_id, kind="junction", length_m=width,
                polyline_m=np.array([[(bx + x) / 2.0, (by + y) / 2.0]]), node=gate_id,
            )  # fmt: skip
            ways_in, ways_out = ([before, after], [after, before]) if both_ways else ([before], [after])
            lanes.add_segment(gate, successors=ways_out, predecessors=ways_in, conflicting=[before, after])
            bay = Segment(
                segment_id=dock_id, kind="junction", length_m=width / 2.0, polyline_m=np.array([[x, y]]), node=dock_id
            )
            lanes.add_segment(bay, successors=[gate_id], predecessors=[gate_id], conflicting=[gate_id])
            docks.append(dock_id)
            placed.append((x, y))
            in_part[part_of[before]] += 1
    return docks


Candidate = tuple[str, str, tuple[float, float]]  # before, after, the bay's position


def _candidates(lanes: LaneGraph) -> tuple[list[Candidate], list[Candidate]]:
    """The bays' candidate positions, in a deterministic order spread over the corridors: beside
    the outermost one-way lanes (outwards, one lane width from the boundary of two consecutive
    segments), and on both sides of corridors that hold a single two-way lane."""
    width = lanes.lane_width_m
    one_way: list[tuple[int, str, str, tuple[float, float]]] = []
    two_way: list[tuple[int, str, str, tuple[float, float]]] = []
    for lane_id in sorted(lanes.lanes):
        lane = lanes.lanes[lane_id]
        siblings = [lanes.lanes[i] for i in lanes.edge_lanes.get(lane.edge, [])]
        if not siblings:
            continue
        if lane.direction == "both":
            if len(siblings) > 1:
                continue  # the middle lane of an odd number of lanes: a spur would cross the others
            sides: tuple[float, ...] = (1.0, -1.0)
        elif abs(lane.offset_m) < max(abs(s.offset_m) for s in siblings) - 1e-9:
            continue  # only the outermost lanes on either side
        else:
            side = 1.0 if lane.offset_m > 0 else -1.0  # outward: away from the centreline
            sides = (-side,) if lane.direction == "backward" else (side,)
        order = list(lane.segment_ids) if lane.direction != "backward" else list(reversed(lane.segment_ids))
        for position, (before, after) in enumerate(zip(order, order[1:], strict=False)):
            seg = lanes.segments[before]
            path = seg.polyline_m if lane.direction != "backward" else seg.polyline_m[::-1]
            nx_, ny_ = _normal(path)
            for side in sides:
                x = float(path[-1, 0] + side * nx_ * width)
                y = float(path[-1, 1] + side * ny_ * width)
                (two_way if lane.direction == "both" else one_way).append((position, before, after, (x, y)))

    def spread(found: list[tuple[int, str, str, tuple[float, float]]]) -> list[Candidate]:
        found.sort(key=lambda c: (c[0] % 7, c[0], c[1]))
        return [(before, after, xy) for _, before, after, xy in found]

    return spread(one_way), spread(two_way)
