"""Docking positions, pure (DESIGN §3.7): spurs beside the outermost lanes, off the through lanes.

A dock is a spur beside the outermost lane of a corridor, one lane width further out, reachable only
from the lane segment before it and left only into the segment after it (in the lane's direction).
No transition passes through a dock, so a parked agent (which holds its dock to t = ∞) never blocks
through traffic.

A dock is two segments: the **gate** (`gate:N`, between the lane and the bay, one lane width long,
in conflict with the lane segments before and after it: the way in and out passes within a body's
length of their shared boundary, so nobody may be there meanwhile) and the **bay** (`dock:N`, where
the agent parks, in conflict with nothing). In: before → gate → bay; out: bay → gate → after.
Measured before the gate existed: an agent leaving its dock came 0.476 m (< one diameter) from one
passing on the lane, in windows the table saw as disjoint.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.lanes import LaneGraph, Segment

Points = NDArray[np.float64]


def _normal(points: Points) -> tuple[float, float]:
    dx, dy = points[-1] - points[0]
    norm = math.hypot(dx, dy) or 1.0
    return -dy / norm, dx / norm


DOCK_CLEARANCE_SHARE = 0.85  # a dock keeps this share of a lane width from every lane's centreline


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


def add_docks(lanes: LaneGraph, *, count: int, inside: Any, spacing_m: float | None = None) -> list[str]:
    """Add up to `count` dock spurs to the lane graph (module docstring); returns their ids.

    `inside(x, y) -> bool` says whether a point is in the area of navigation. Candidates are the
    boundaries between consecutive segments of every corridor's outermost lanes, tried in a
    deterministic order spread over the corridors; docks are at least `spacing_m` apart (default
    two lane widths).
    """
    width = lanes.lane_width_m
    spacing = 2.0 * width if spacing_m is None else spacing_m
    candidates: list[tuple[int, str, str, tuple[float, float]]] = []
    for lane_id in sorted(lanes.lanes):
        lane = lanes.lanes[lane_id]
        siblings = [lanes.lanes[i] for i in lanes.edge_lanes.get(lane.edge, [])]
        if lane.direction == "both" or not siblings:
            continue
        if abs(lane.offset_m) < max(abs(s.offset_m) for s in siblings) - 1e-9:
            continue  # only the outermost lanes on either side
        order = list(lane.segment_ids) if lane.direction == "forward" else list(reversed(lane.segment_ids))
        for position, (before, after) in enumerate(zip(order, order[1:], strict=False)):
            seg = lanes.segments[before]
            path = seg.polyline_m if lane.direction == "forward" else seg.polyline_m[::-1]
            nx_, ny_ = _normal(path)
            side = 1.0 if lane.offset_m > 0 else -1.0  # outward: away from the centreline
            if lane.direction == "backward":
                side = -side
            x = float(path[-1, 0] + side * nx_ * width)
            y = float(path[-1, 1] + side * ny_ * width)
            candidates.append((position, before, after, (x, y)))
    candidates.sort(key=lambda c: (c[0] % 7, c[0], c[1]))
    junctions = [(seg.polyline_m[0], seg.length_m / 2.0) for seg in lanes.segments.values() if seg.kind == "junction"]
    lane_points = {sid: seg.polyline_m for sid, seg in lanes.segments.items() if seg.kind == "lane"}
    docks: list[str] = []
    placed: list[tuple[float, float]] = []
    for _, before, after, (x, y) in candidates:
        if len(docks) >= count:
            break
        if not inside(x, y) or any(math.hypot(x - px, y - py) < spacing for px, py in placed):
            continue
        # clear of junction crossings, and of every lane's centreline (its own lane's included)
        if any(math.hypot(x - node[0], y - node[1]) < r_j + width for node, r_j in junctions):
            continue
        if any(_distance_to_polyline(pts, x, y) < DOCK_CLEARANCE_SHARE * width for pts in lane_points.values()):
            continue
        dock_id = f"dock:{len(docks)}"
        gate_id = f"gate:{len(docks)}"
        bx, by = lanes.segments[before].polyline_m[[0, -1]][_exit_end(lanes, before, after)]
        gate = Segment(
            segment_id=gate_id, kind="junction", length_m=width,
            polyline_m=np.array([[(bx + x) / 2.0, (by + y) / 2.0]]), node=gate_id,
        )  # fmt: skip
        lanes.add_segment(gate, successors=[after], predecessors=[before], conflicting=[before, after])
        bay = Segment(
            segment_id=dock_id, kind="junction", length_m=width / 2.0, polyline_m=np.array([[x, y]]), node=dock_id
        )
        lanes.add_segment(bay, successors=[gate_id], predecessors=[gate_id])
        docks.append(dock_id)
        placed.append((x, y))
    return docks
