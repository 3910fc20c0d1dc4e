"""Rerun logging of the traffic layer (DESIGN §4): lanes, segments coloured by occupancy, and the
reserved windows of every agent. Also the one agent palette every recording uses.

Each function takes a `rr.RecordingStream` (or the recorder's `record_sinks.RecordingSinks`) and
the objects of `traffic.lanes` and `traffic.occupancy`. Geometry is in the grid frame, metres, as
3D primitives at small heights above z = 0 (like `host.recorder`, which places `world/` in the
map frame).

Entities:
    world/lanes                  every lane's centre line (static), class = its direction
                                 (legend: the annotation context on world/lanes)
    world/segments               every lane segment, class = its state at `sim_time`: free,
                                 reserved within the horizon, held now (legend on world/segments)
    world/segments/junctions     junction zones as outlines (circles of the zone's radius), same classes
    reservations/<agent_id>      the agent's reserved windows as a space-time chart (2D): one bar per
                                 window from (t_in, row) to (t_out, row), x = mission seconds,
                                 y = ROW_PITCH × the segment's index in `lanes.segments` (an infinite
                                 window is drawn to the horizon); logged on `sim_time` when a plan is
                                 sent, so scrubbing shows the plan in force at that time
    reservations/now             a vertical line at the current mission time
    metrics/reservations         number of reservations in the table, on `sim_time`
    metrics/occupied_segments    number of segments held at `sim_time`
"""

from __future__ import annotations

import math
import re
import zlib
from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from corridor.traffic.lanes import LaneGraph
from corridor.traffic.occupancy import OccupancyTable, Reservation

if TYPE_CHECKING:
    from corridor.host.record_sinks import LogTarget

# Segment states (class ids of world/segments): colours chosen apart from the agent palette.
SEGMENT_CLASSES = {0: ("free", (170, 170, 170)), 1: ("reserved within the horizon", (250, 170, 30)),
                   2: ("held now", (200, 0, 0))}  # fmt: skip
FREE_COLOUR, SOON_COLOUR, HELD_COLOUR = (SEGMENT_CLASSES[k][1] for k in range(3))
# Lane directions (class ids of world/lanes).
DIRECTION_CLASS = {"forward": 0, "backward": 1, "both": 2}
DIRECTION_LABELS = {"forward": "one-way, u → v", "backward": "one-way, v → u", "both": "two-way"}
DIRECTION_COLOURS = {"forward": (40, 90, 200), "backward": (120, 60, 180), "both": (30, 150, 80)}
ROW_PITCH = 0.25  # reservations chart: height of one segment row, in the chart's units (seconds)
BAR_UI_POINTS = -2.5  # bar half-width; negative radii are screen points in Rerun, so bars stay visible

# One colour per agent, everywhere (poses, rays, paths, plans, reservations, legend): the ten
# Tableau colours minus grey and the amber/red of the segment states.
PALETTE = [
    (31, 119, 180),  # blue
    (44, 160, 44),  # green
    (148, 103, 189),  # purple
    (23, 190, 207),  # cyan
    (227, 119, 194),  # pink
    (140, 86, 75),  # brown
    (188, 189, 34),  # olive
    (0, 0, 128),  # navy
    (0, 128, 128),  # teal
    (255, 127, 14),  # orange
]


def agent_colour(agent_id: str) -> tuple[int, int, int]:
    """The agent's colour: ids ending in a number (r1, r2, ...) take the palette in order, others
    a stable hash, so the same id has the same colour in every recording."""
    match = re.search(r"(\d+)$", agent_id)
    index = int(match.group(1)) - 1 if match else zlib.crc32(agent_id.encode())
    return PALETTE[index % len(PALETTE)]


def _xyz(points_m: NDArray[np.float64], z_m: float = 0.0) -> NDArray[np.float64]:
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([points, np.full(len(points), z_m)])


def circle(centre: tuple[float, float], radius_m: float, z_m: float, n: int = 32) -> NDArray[np.float64]:
    angles = np.linspace(0.0, 2.0 * math.pi, n + 1)
    return np.column_stack(
        [centre[0] + radius_m * np.cos(angles), centre[1] + radius_m * np.sin(angles), np.full(n + 1, z_m)]
    )


def log_legends(rec: LogTarget) -> None:
    """Static annotation contexts: what the classes of world/segments and world/lanes mean."""
    rec.log(
        "world/segments",
        rr.AnnotationContext([rr.AnnotationInfo(id=k, label=label, color=colour)
                              for k, (label, colour) in SEGMENT_CLASSES.items()]),
        static=True,
    )  # fmt: skip
    rec.log(
        "world/lanes",
        rr.AnnotationContext([rr.AnnotationInfo(id=DIRECTION_CLASS[d], label=DIRECTION_LABELS[d], color=c)
                              for d, c in DIRECTION_COLOURS.items()]),
        static=True,
    )  # fmt: skip


def log_lanes(rec: LogTarget, lanes: LaneGraph, *, entity: str = "world/lanes") -> None:
    """Static: the centre line of every lane, class (and colour) = its direction."""
    strips: list[NDArray[np.float64]] = []
    classes: list[int] = []
    colours: list[tuple[int, int, int]] = []
    labels: list[str] = []
    for lane in lanes.lanes.values():
        points = np.vstack([lanes.segments[s].polyline_m for s in lane.segment_ids])
        strips.append(_xyz(points, 0.03))
        classes.append(DIRECTION_CLASS[lane.direction])
        colours.append(DIRECTION_COLOURS[lane.direction])
        labels.append(f"{lane.lane_id} ({DIRECTION_LABELS[lane.direction]})")
    if strips:
        rec.log(
            entity,
            rr.LineStrips3D(strips, class_ids=classes, colors=colours, radii=0.03, labels=labels, show_labels=False),
            static=True,
        )  # fmt: skip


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
    rec: LogTarget,
    lanes: LaneGraph,
    table: OccupancyTable,
    *,
    t_s: float,
    horizon_s: float = 10.0,
    entity: str = "world/segments",
) -> None:
    """The segments coloured by occupancy at `sim_time` = t_s (junction zones as outlines), a
    "now" line on the reservations chart, and the table's counters."""
    rec.set_time("sim_time", duration=t_s)
    states = segment_states(lanes, table, t_s, horizon_s=horizon_s)
    strips: list[NDArray[np.float64]] = []
    strip_classes: list[int] = []
    zones: list[NDArray[np.float64]] = []
    zone_classes: list[int] = []
    for segment_id, segment in lanes.segments.items():
        if segment.kind == "junction":
            x, y = segment.polyline_m[0]
            zones.append(circle((float(x), float(y)), max(segment.length_m / 2, 0.1), 0.05))
            zone_classes.append(states[segment_id])
        else:
            strips.append(_xyz(segment.polyline_m, 0.04))
            strip_classes.append(states[segment_id])
    if strips:
        rec.log(entity, rr.LineStrips3D(strips, class_ids=strip_classes, show_labels=False,
                                        colors=[SEGMENT_CLASSES[c][1] for c in strip_classes], radii=0.08))  # fmt: skip
    if zones:
        rec.log(f"{entity}/junctions", rr.LineStrips3D(zones, class_ids=zone_classes, show_labels=False,
                                                       colors=[SEGMENT_CLASSES[c][1] for c in zone_classes],
                                                       radii=0.04))  # fmt: skip
    top = -ROW_PITCH * 2
    bottom = ROW_PITCH * (len(lanes.segments) + 1)
    now_line = rr.LineStrips2D([[[t_s, top], [t_s, bottom]]], colors=[(0, 0, 0)], radii=BAR_UI_POINTS / 2)
    rec.log("reservations/now", now_line)
    rec.log("metrics/reservations", rr.Scalars(float(len(table.reservations()))))
    rec.log("metrics/occupied_segments", rr.Scalars(float(sum(1 for v in states.values() if v == 2))))


def log_reserved_windows(
    rec: LogTarget,
    lanes: LaneGraph,
    reservations: Iterable[Reservation],
    *,
    horizon_s: float,
    entity: str = "reservations",
    t_s: float | None = None,
) -> None:
    """Each agent's windows as bars (t_in, row) → (t_out, row) in a 2D space-time chart, on
    `sim_time` = t_s (the time the plan was sent) when given, else static."""
    if t_s is not None:
        rec.set_time("sim_time", duration=max(t_s, 0.0))
    row_of = {segment_id: k for k, segment_id in enumerate(lanes.segments)}
    by_agent: dict[str, list[Reservation]] = {}
    for r in reservations:
        by_agent.setdefault(r.agent_id, []).append(r)
    for agent_id, rows in sorted(by_agent.items()):
        bars = []
        labels = []
        for r in sorted(rows, key=lambda r: r.t_in_s):
            y = ROW_PITCH * float(row_of.get(str(r.segment_id), -1))
            t_out = r.t_out_s if math.isfinite(r.t_out_s) else max(horizon_s, r.t_in_s + 1.0)
            bars.append(np.array([[r.t_in_s, y], [t_out, y]]))
            labels.append(f"{agent_id} {r.segment_id} [{r.t_in_s:.1f}, {r.t_out_s:.1f}) s")
        rec.log(
            f"{entity}/{agent_id}",
            rr.LineStrips2D(bars, colors=[agent_colour(agent_id)], radii=BAR_UI_POINTS, labels=labels,
                            show_labels=False),
            static=t_s is None,
        )  # fmt: skip
