"""Motion timing of a reserved plan, pure: the one trajectory model of corridor (DESIGN §3.7-3.8).

A plan is a chain of segment windows [(segment, t_in, t_out), ...] from the occupancy table; the
agent must be inside segment k exactly during its window. `trajectory_of` turns it into timed
positions (t_k, p_k), linear in between, that keep this contract by construction:

- **Geometry.** A plan starting on a lane starts in the middle of that segment. The path runs on
  the lane centre lines (which keep radius + navigation error from the obstacles),
  through a junction's node point (from where it came in to the entry of the next lane), into a
  dock's node and back out; a lane change is a sideways step of one lane width at the end of the
  segment it leaves; a lane entered from a junction and left back into it (a step aside) is run
  into and out of through its end at that junction. Nothing is smoothed off the lanes, so no
  sample leaves the lanes' corridor.
- **Timing.** Boundary k → k+1 is crossed exactly at t_out_k (= t_in_{k+1}). Inside a window the
  agent runs at `speed_mps` to the window's waiting point, waits, and runs on so that it reaches
  the exit at t_out. It never waits on a segment boundary (where an agent entering from another
  lane or a dock would meet it): on a lane it waits `HOLD_BACK_SHARE` of the segment before its
  exit, in a junction or dock on the node.
- **Limits.** The speed never exceeds `speed_mps` as long as every window lasts at least its path
  length / speed, which holds for SIPP plans because a segment's traversal time is
  `length_m / speed` and `length_m` is at least the longest path through it (lanes.build_lanes
  sizes junctions by their longest crossing, docks by the way in and out). A window shorter than
  its path (which a correct plan never has) is crossed faster, and `max_speed` shows it.
- **Times strictly increasing.** A knot closer than `MERGE_TOL_S` in time to the previous one is
  merged into it (the first is kept; by the speed limit it is at most speed × 1 ms away), instead
  of nudging ties by tiny offsets: consecutive times differ by at least `MERGE_TOL_S`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.geometry import densify, point_at_arc, polyline_length, sub_polyline
from corridor.traffic.lanes import LaneGraph
from corridor.traffic.occupancy import Window

Points = NDArray[np.float64]

KNOT_SPACING_M = 0.5  # knots at most this far apart along a path (the agent interpolates linearly)
HOLD_BACK_SHARE = 0.6  # a lane segment's waiting point lies this share of its length before its exit
MERGE_TOL_S = 1e-3  # knots closer in time than this are one knot


def _anchor(lanes: LaneGraph, segment_id: str) -> tuple[float, float]:
    segment = lanes.segments[segment_id]
    if segment.kind == "lane":
        return lanes.midpoint(segment_id)
    x, y = segment.polyline_m[0]
    return float(x), float(y)


def _lane_path(lanes: LaneGraph, windows: Sequence[Window], k: int) -> Points:
    """Lane segment k's polyline in travel order, known from its neighbours in the plan."""
    segment = lanes.segments[str(windows[k][0])]
    path = segment.polyline_m
    if k + 1 < len(windows):
        target = _anchor(lanes, str(windows[k + 1][0]))
        forward = math.dist(path[-1], target) <= math.dist(path[0], target)
    elif k > 0:
        source = _anchor(lanes, str(windows[k - 1][0]))
        forward = math.dist(path[0], source) <= math.dist(path[-1], source)
    else:
        forward = segment.direction != "backward"
    return path if forward else path[::-1]


def window_paths(lanes: LaneGraph, windows: Sequence[Window]) -> list[Points]:
    """The path driven in every window, each starting where the previous one ended."""
    lane_paths = {
        k: _lane_path(lanes, windows, k) for k, w in enumerate(windows) if lanes.segments[str(w[0])].kind == "lane"
    }
    paths: list[Points] = []
    for k, (segment_id, _, _) in enumerate(windows):
        segment = lanes.segments[str(segment_id)]
        last = paths[-1][-1] if paths else None
        if k in lane_paths:
            path = lane_paths[k]
            if k == 0 and len(path) > 1:  # it starts in the middle, not on a boundary
                length = polyline_length(path)
                path = sub_polyline(path, length / 2.0, length)
            if last is not None:
                path = np.vstack([last[None, :], path[1:]]) if len(path) > 1 else last[None, :]
            following = lane_paths.get(k + 1)
            if following is not None and lanes.segments[str(windows[k + 1][0])].lane != segment.lane:
                path = np.vstack([path, following[:1]])  # lane change: the sideways step, at the end of this one
        else:
            node = segment.polyline_m[0]
            pieces: list[tuple[float, float]] = [] if last is None else [(float(last[0]), float(last[1]))]
            pieces.append((float(node[0]), float(node[1])))
            if k + 1 < len(windows):
                following = lane_paths.get(k + 1)
                if following is not None:
                    # into the lane and straight back out to this junction: its path is oriented
                    # to end here, so it is entered at that end too (not across the whole lane)
                    back = k + 2 < len(windows) and str(windows[k + 2][0]) == str(segment_id)
                    entry = following[-1] if back else following[0]
                    pieces.append((float(entry[0]), float(entry[1])))
                else:  # junction to junction: their shared boundary, on the way between the nodes
                    nx_, ny_ = _anchor(lanes, str(windows[k + 1][0]))
                    gap = math.hypot(nx_ - node[0], ny_ - node[1])
                    reach = min(segment.length_m / 2.0, gap / 2.0) / max(gap, 1e-9)
                    pieces.append((float(node[0] + (nx_ - node[0]) * reach), float(node[1] + (ny_ - node[1]) * reach)))
            path = np.array(pieces, dtype=np.float64)
        paths.append(path)
    return paths


def trajectory_of(lanes: LaneGraph, windows: Sequence[Window], speed_mps: float) -> tuple[Points, Points]:
    """Timed positions (t_s (K,), xy_m (K, 2)) of a plan, times strictly increasing (module docstring)."""
    if not (math.isfinite(speed_mps) and speed_mps > 0):
        raise ValueError(f"speed must be positive, got {speed_mps}")
    times: list[float] = []
    points: list[tuple[float, float]] = []

    def add(t: float, xy: tuple[float, float]) -> None:
        if times and t - times[-1] < MERGE_TOL_S:
            return  # one knot with the previous (at most speed × 1 ms away): keep the first
        times.append(t)
        points.append(xy)

    last = len(windows) - 1
    for k, ((segment_id, t_in, t_out), raw) in enumerate(zip(windows, window_paths(lanes, windows), strict=True)):
        segment = lanes.segments[str(segment_id)]
        on_node = segment.kind != "lane"
        node_s = math.dist(raw[0], raw[1]) if on_node and times and len(raw) > 1 else 0.0
        path = densify(raw, step_m=KNOT_SPACING_M)
        steps = np.hypot(*np.diff(path, axis=0).T) if len(path) > 1 else np.zeros(0)
        cumulative = np.concatenate([[0.0], np.cumsum(steps)])
        total = float(cumulative[-1])
        finite = math.isfinite(t_out) and k < last  # the last window: it stops at its waiting point
        s_hold = node_s if on_node else max(total * (1.0 - HOLD_BACK_SHARE), 0.0)
        available = (t_out - t_in) if finite else math.inf
        pace = 1.0 / speed_mps if total <= 0 else min(1.0 / speed_mps, available / total)
        for s_m, xy in zip(cumulative, path, strict=True):  # to the waiting point at speed
            if s_m < s_hold - 1e-9:
                add(t_in + s_m * pace, (float(xy[0]), float(xy[1])))
        add(t_in + s_hold * pace, point_at_arc(path, s_hold, cumulative))
        if finite:
            leave_s = t_out - (total - s_hold) * pace  # wait, then reach the exit at t_out
            add(leave_s, points[-1])
            for s_m, xy in zip(cumulative, path, strict=True):
                if s_m > s_hold + 1e-9:
                    add(leave_s + (s_m - s_hold) * pace, (float(xy[0]), float(xy[1])))
    return np.array(times, dtype=np.float64), np.array(points, dtype=np.float64).reshape(-1, 2)


def max_speed(times_s: Points, points_m: Points) -> float:
    """The highest speed between two consecutive samples (0 for fewer than two)."""
    if len(times_s) < 2:
        return 0.0
    return float(np.max(np.hypot(*np.diff(points_m, axis=0).T) / np.diff(times_s)))


def motion_start_s(times_s: Sequence[float] | Points, points_m: Sequence[Sequence[float]] | Points) -> float:
    """When a timed path first leaves its first point (its last time when it never does): a plan
    stands still at its head until then (the start margin), so a robot that gets it late may cut
    that wait short, and from then on it is late by its delay."""
    x0, y0 = float(points_m[0][0]), float(points_m[0][1])
    for i in range(1, len(times_s)):
        if float(points_m[i][0]) != x0 or float(points_m[i][1]) != y0:
            return float(times_s[i - 1])
    return float(times_s[-1])
