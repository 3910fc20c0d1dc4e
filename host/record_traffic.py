"""Rerun logging of the traffic layer (DESIGN §4): lanes, segments coloured by occupancy, and the
reserved windows of every agent.

Each function takes a `rr.RecordingStream` and the objects of `traffic.lanes` and
`traffic.occupancy`. Geometry is in the world frame, metres, as 3D primitives at z = 0 (like
`host.recorder`).

Entities:
    world/lanes                  every lane's centre line (static), coloured by direction
    world/segments               every segment, coloured by its state at `sim_time`:
                                 grey free, orange reserved later within the horizon, red held now
    world/segments/junctions     junction zones (points), same colours
    reservations/<agent_id>      the agent's reserved windows as a space-time chart: one horizontal
                                 bar per window from (t_in, row) to (t_out, row), row = the
                                 segment's index in `lanes.segments` (an infinite window is drawn
                                 to the horizon); static, re-logged when the plan changes
    metrics/reservations         number of reservations in the table, on `sim_time`
    metrics/occupied_segments    number of segments held at `sim_time`
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from corridor.traffic.lanes import LaneGraph
from corridor.traffic.occupancy import OccupancyTable, Reservation

FREE_COLOUR = (150, 150, 150)
SOON_COLOUR = (245, 150, 40)
HELD_COLOUR = (220, 30, 40)
DIRECTION_COLOURS = {"forward": (0, 130, 200), "backward": (145, 30, 180), "both": (60, 180, 75)}
PALETTE = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240)]


def _xyz(points_m: NDArray[np.float64], z_m: float = 0.0) -> NDArray[np.float64]:
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([points, np.full(len(points), z_m)])


def agent_colour(agent_id: str) -> tuple[int, int, int]:
    return PALETTE[sum(agent_id.encode()) % len(PALETTE)]


def log_lanes(rec: rr.RecordingStream, lanes: LaneGraph, *, entity: str = "world/lanes") -> None:
    """Static: the centre line of every lane, coloured by its direction."""
    strips: list[NDArray[np.float64]] = []
    colours: list[tuple[int, int, int]] = []
    labels: list[str] = []
    for lane in lanes.lanes.values():
        points = np.vstack([lanes.segments[s].polyline_m for s in lane.segment_ids])
        strips.append(_xyz(points))
        colours.append(DIRECTION_COLOURS[lane.direction])
        labels.append(lane.lane_id)
    if strips:
        rec.log(entity, rr.LineStrips3D(strips, colors=colours, radii=0.03, labels=labels), static=True)


def segment_states(lanes: LaneGraph, table: OccupancyTable, t_s: float, *, horizon_s: float = 10.0) -> dict[str, int]:
    """0 free, 1 reserved within (t, t + horizon], 2 held at t, for every segment of the graph."""
    states = dict.fromkeys(lanes.segments, 0)
    for segment_id in table.segment_ids():
        key = str(segment_id)
        if key not in states:
            continue
        for r in table.reservations(segment_id):
            if r.t_in_s <= t_s < r.t_out_s:
                states[key] = 2
                break
            if t_s < r.t_in_s <= t_s + horizon_s:
                states[key] = max(states[key], 1)
    return states


def log_occupancy(
    rec: rr.RecordingStream,
    lanes: LaneGraph,
    table: OccupancyTable,
    *,
    t_s: float,
    horizon_s: float = 10.0,
    entity: str = "world/segments",
) -> None:
    """The segments coloured by occupancy at `sim_time` = t_s, and the table's counters."""
    rec.set_time("sim_time", duration=t_s)
    colours = (FREE_COLOUR, SOON_COLOUR, HELD_COLOUR)
    states = segment_states(lanes, table, t_s, horizon_s=horizon_s)
    strips: list[NDArray[np.float64]] = []
    strip_colours: list[tuple[int, int, int]] = []
    junctions: list[tuple[float, float, float]] = []
    junction_colours: list[tuple[int, int, int]] = []
    for segment_id, segment in lanes.segments.items():
        colour = colours[states[segment_id]]
        if segment.kind == "junction":
            x, y = segment.polyline_m[0]
            junctions.append((float(x), float(y), 0.0))
            junction_colours.append(colour)
        else:
            strips.append(_xyz(segment.polyline_m))
            strip_colours.append(colour)
    if strips:
        rec.log(entity, rr.LineStrips3D(strips, colors=strip_colours, radii=0.08))
    if junctions:
        radii = [lanes.segments[s].length_m / 2 for s, seg in lanes.segments.items() if seg.kind == "junction"]
        rec.log(f"{entity}/junctions", rr.Points3D(junctions, colors=junction_colours, radii=radii))
    rec.log("metrics/reservations", rr.Scalars(float(len(table.reservations()))))
    rec.log("metrics/occupied_segments", rr.Scalars(float(sum(1 for v in states.values() if v == 2))))


def log_reserved_windows(
    rec: rr.RecordingStream,
    lanes: LaneGraph,
    reservations: Iterable[Reservation],
    *,
    horizon_s: float,
    entity: str = "reservations",
) -> None:
    """Static: each agent's windows as bars (t_in, row) → (t_out, row) in a space-time chart."""
    row_of = {segment_id: k for k, segment_id in enumerate(lanes.segments)}
    by_agent: dict[str, list[Reservation]] = {}
    for r in reservations:
        by_agent.setdefault(r.agent_id, []).append(r)
    for agent_id, rows in sorted(by_agent.items()):
        bars = []
        labels = []
        for r in sorted(rows, key=lambda r: r.t_in_s):
            row = float(row_of.get(str(r.segment_id), -1))
            t_out = r.t_out_s if math.isfinite(r.t_out_s) else max(horizon_s, r.t_in_s + 1.0)
            bars.append(np.array([[r.t_in_s, row, 0.0], [t_out, row, 0.0]]))
            labels.append(str(r.segment_id))
        rec.log(
            f"{entity}/{agent_id}",
            rr.LineStrips3D(bars, colors=[agent_colour(agent_id)], radii=0.3, labels=labels),
            static=True,
        )
