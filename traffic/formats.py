"""corridor's maps, lanes and paths as the documents of the field's formats (pure: dicts and
arrays out; `corridor.export` writes the files, `corridor.maps` reads maps back).

Frame: every document is in the **map frame** (ROS map_server convention): a point's map
coordinates are its grid coordinates (corridor's internal frame, origin at the grid's lower-left
corner) plus the map's `origin` (`Workspace.origin_m`), metres, x right, y up.

- ROS map_server map (`ros_map_image`, `ros_map_metadata`): a trinary PGM (free 254, occupied 0,
  unknown 205, as map_saver writes) and its YAML (`image`, `mode: trinary`, `resolution`,
  `origin: [x, y, 0]`, `negate: 0`, `occupied_thresh: 0.65`, `free_thresh: 0.196`), so that 205
  reads back as unknown (its occupancy 0.196 is not below the free threshold).
- Open-RMF nav graph (`nav_graph`): the YAML the building-map tools generate and the fleet adapters
  read: `building_name`, `levels: {<level>: {vertices: [[x, y, {name, ...}]], lanes: [[from, to,
  {is_bidirectional, ...}]]}}`. One vertex per segment of the lane graph (its midpoint; a junction
  at its node; a dock flagged `is_parking_spot`), one lane per transition of the lane graph,
  directed as the lane graph allows it; a transition allowed both ways is one lane with
  `is_bidirectional: true`.
- GeoJSON (`lanes_geojson`, RFC 7946 structure): a FeatureCollection of LineStrings (lane
  segments, properties: segment_id, kind, lane, index, direction, length_m), Polygons (junction
  zones) and Points (docks). RFC 7946 positions are WGS84 longitude/latitude; these are map-frame
  metres instead, stated in the foreign member `corridor:frame` (GIS tools read them as a local
  projected plane).
- Planned paths (`plan_document`, `plan_csv_rows`): waypoints of the route, the timed spline
  sampled every `step_s` (t, x, y, vx, vy, speed), the frame and the motion limits.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.lanes import LaneGraph

FRAME = "map"
PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN = 254, 0, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196
NAV_GRAPH_LEVEL = "L1"


def frame_description(origin_m: tuple[float, float]) -> dict[str, Any]:
    return {
        "name": FRAME,
        "units": "m",
        "axes": "x right, y up",
        "origin_m": [float(origin_m[0]), float(origin_m[1])],
        "note": "map frame (ROS map_server): grid coordinates + origin of the map's lower-left corner",
    }


# ---------------------------------------------------------------------------------------------
# ROS map_server


def ros_map_image(grid: NDArray[np.int8] | NDArray[np.bool_]) -> NDArray[np.uint8]:
    """The PGM pixels, **top row first**, of a tri-state grid (1 free, 0 unknown, −1 obstacle) or
    a free mask (True free), stored row 0 at the bottom."""
    values: NDArray[np.int64] = np.asarray(grid).astype(np.int64)
    if np.asarray(grid).dtype == np.bool_:
        values = np.where(values > 0, 1, -1)
    image = np.full(values.shape, PGM_UNKNOWN, dtype=np.uint8)
    image[values > 0] = PGM_FREE
    image[values < 0] = PGM_OCCUPIED
    return np.ascontiguousarray(image[::-1])


def pgm_bytes(image_top_first: NDArray[np.uint8], *, comment: str = "corridor") -> bytes:
    """A binary (P5) PGM of 8-bit grey levels."""
    height, width = image_top_first.shape
    header = f"P5\n# {comment}\n{width} {height}\n255\n".encode("ascii")
    return header + np.ascontiguousarray(image_top_first, dtype=np.uint8).tobytes()


def ros_map_metadata(image: str, *, resolution_m: float, origin_m: tuple[float, float]) -> dict[str, Any]:
    return {
        "image": image,
        "mode": "trinary",
        "resolution": float(resolution_m),
        "origin": [float(origin_m[0]), float(origin_m[1]), 0.0],
        "negate": 0,
        "occupied_thresh": OCCUPIED_THRESH,
        "free_thresh": FREE_THRESH,
    }


# ---------------------------------------------------------------------------------------------
# Lanes: Open-RMF nav graph, GeoJSON


def _anchor(lanes: LaneGraph, segment_id: str) -> tuple[float, float]:
    segment = lanes.segments[segment_id]
    if segment.kind == "junction":
        x, y = segment.polyline_m[0]
        return float(x), float(y)
    return lanes.midpoint(segment_id)


def nav_graph(
    lanes: LaneGraph, docks: Iterable[str], *, origin_m: tuple[float, float], building_name: str
) -> dict[str, Any]:
    """The lane graph as an Open-RMF nav graph document (see the module docstring)."""
    dock_set = set(docks)
    ox, oy = origin_m
    index: dict[str, int] = {}
    vertices: list[list[Any]] = []
    for segment_id in lanes.segments:
        x, y = _anchor(lanes, segment_id)
        params: dict[str, Any] = {"name": segment_id}
        if segment_id in dock_set:
            params["is_parking_spot"] = True
            params["is_holding_point"] = True
        index[segment_id] = len(vertices)
        vertices.append([round(x + ox, 4), round(y + oy, 4), params])
    arcs = {(a, b) for a in lanes.segments for b in lanes.successors(a) if b in index and b != a}
    out: list[list[Any]] = []
    for a, b in sorted(arcs, key=lambda arc: (index[arc[0]], index[arc[1]])):
        both = (b, a) in arcs
        if both and index[b] < index[a]:
            continue  # emitted once, from the lower index, as bidirectional
        params = {"is_bidirectional": both}
        if b in dock_set:
            params["dock_name"] = b
        out.append([index[a], index[b], params])
    return {
        "building_name": building_name,
        "levels": {NAV_GRAPH_LEVEL: {"vertices": vertices, "lanes": out}},
        "corridor:frame": frame_description(origin_m),
    }


def nav_graph_arcs(document: Mapping[str, Any]) -> set[tuple[str, str]]:
    """The directed transitions (vertex name → vertex name) a nav graph allows."""
    arcs: set[tuple[str, str]] = set()
    for level in document["levels"].values():
        names = [v[2]["name"] for v in level["vertices"]]
        for a, b, params in level["lanes"]:
            arcs.add((names[a], names[b]))
            if params.get("is_bidirectional", False):
                arcs.add((names[b], names[a]))
    return arcs


def _ring(centre: tuple[float, float], radius_m: float, n: int = 24) -> list[list[float]]:
    ring = [
        [round(centre[0] + radius_m * math.cos(2 * math.pi * k / n), 4),
         round(centre[1] + radius_m * math.sin(2 * math.pi * k / n), 4)]
        for k in range(n)
    ]  # fmt: skip
    # RFC 7946: exterior rings counter-clockwise, first position repeated at the end.
    return [*ring, ring[0]]


def lanes_geojson(lanes: LaneGraph, docks: Iterable[str], *, origin_m: tuple[float, float]) -> dict[str, Any]:
    """Segments (LineString), junction zones (Polygon) and docks (Point) as a FeatureCollection."""
    dock_set = set(docks)
    ox, oy = origin_m
    features: list[dict[str, Any]] = []
    for segment_id, segment in lanes.segments.items():
        properties: dict[str, Any] = {
            "segment_id": segment_id, "kind": "dock" if segment_id in dock_set else segment.kind,
            "lane": segment.lane, "index": segment.index, "direction": segment.direction,
            "length_m": round(float(segment.length_m), 4),
            "successors": [str(s) for s in lanes.successors(segment_id)],
        }  # fmt: skip
        if segment_id in dock_set:  # a dock is a one-point segment beside a lane
            x, y = segment.polyline_m[0]
            geometry: dict[str, Any] = {
                "type": "Point",
                "coordinates": [round(float(x) + ox, 4), round(float(y) + oy, 4)],
            }
        elif segment.kind == "junction":
            x, y = segment.polyline_m[0]
            geometry = {
                "type": "Polygon",
                "coordinates": [_ring((float(x) + ox, float(y) + oy), max(float(segment.length_m) / 2, 0.05))],
            }
        else:
            points = np.asarray(segment.polyline_m, dtype=np.float64).reshape(-1, 2)
            coords = [[round(float(x) + ox, 4), round(float(y) + oy, 4)] for x, y in points]
            if len(coords) == 1:
                coords.append(list(coords[0]))
            geometry = {"type": "LineString", "coordinates": coords}
        features.append({"type": "Feature", "id": segment_id, "geometry": geometry, "properties": properties})
    return {"type": "FeatureCollection", "corridor:frame": frame_description(origin_m), "features": features}


# ---------------------------------------------------------------------------------------------
# Planned paths


def plan_document(
    *,
    map_name: str,
    resolution_m: float,
    origin_m: tuple[float, float],
    start_m: tuple[float, float],
    goal_m: tuple[float, float],
    paths: Sequence[Mapping[str, Any]],
    limits: Mapping[str, float],
) -> dict[str, Any]:
    """`corridor plan --out`: per path its mode, report, waypoints and sampled spline, all in the
    map frame. Each entry of `paths` carries "mode", "report" (a dict), "waypoints_m" ((K, 2) grid
    frame) and "samples" (t, x, y, vx, vy arrays in the grid frame)."""
    ox, oy = origin_m
    out: list[dict[str, Any]] = []
    for path in paths:
        waypoints = np.asarray(path["waypoints_m"], dtype=np.float64).reshape(-1, 2)
        t, x, y, vx, vy = (np.asarray(path["samples"][k], dtype=np.float64) for k in ("t", "x", "y", "vx", "vy"))
        out.append({
            "mode": path["mode"],
            "report": dict(path["report"]),
            "waypoints": [[round(float(a) + ox, 4), round(float(b) + oy, 4)] for a, b in waypoints],
            "samples": [
                {"t_s": round(float(ti), 4), "x_m": round(float(xi) + ox, 4), "y_m": round(float(yi) + oy, 4),
                 "vx_mps": round(float(vxi), 4), "vy_mps": round(float(vyi), 4),
                 "speed_mps": round(math.hypot(float(vxi), float(vyi)), 4)}
                for ti, xi, yi, vxi, vyi in zip(t, x, y, vx, vy, strict=True)
            ],
        })  # fmt: skip
    return {
        "format": "corridor.plan/1",
        "frame": frame_description(origin_m),
        "map": {"name": map_name, "resolution_m": float(resolution_m)},
        "start": [float(start_m[0]), float(start_m[1])],
        "goal": [float(goal_m[0]), float(goal_m[1])],
        "limits": dict(limits),
        "paths": out,
    }


PLAN_CSV_HEADER = ("mode", "t_s", "x_m", "y_m", "vx_mps", "vy_mps", "speed_mps")


def plan_csv_rows(document: Mapping[str, Any]) -> list[tuple[Any, ...]]:
    """The sampled splines of a plan document as CSV rows (map frame), header first."""
    rows: list[tuple[Any, ...]] = [PLAN_CSV_HEADER]
    for path in document["paths"]:
        for s in path["samples"]:
            rows.append((path["mode"], s["t_s"], s["x_m"], s["y_m"], s["vx_mps"], s["vy_mps"], s["speed_mps"]))
    return rows
