"""Plane geometry shared by the roadmaps, lanes, splines and missions: polylines as (n, 2) float
arrays of world metres, polygons as shapely geometries. One implementation of each operation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray
from shapely.geometry import Polygon

Points = NDArray[np.float64]


def cumulative_length(points: Points) -> NDArray[np.float64]:
    """Arc length at every vertex of a polyline, starting at 0."""
    if len(points) < 2:
        return np.zeros(len(points))
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])


def polyline_length(points: Points) -> float:
    """Length of a polyline (0 for fewer than two points)."""
    return float(np.hypot(*np.diff(points, axis=0).T).sum()) if len(points) > 1 else 0.0


def points_at_arc(points: Points, cumulative: NDArray[np.float64], s_m: NDArray[np.float64]) -> Points:
    """Positions at arc lengths `s_m` (clamped to the ends) given the polyline's `cumulative` lengths."""
    x = np.interp(s_m, cumulative, points[:, 0])
    y = np.interp(s_m, cumulative, points[:, 1])
    return np.stack([x, y], axis=1)


def point_at_arc(points: Points, s_m: float, cumulative: NDArray[np.float64] | None = None) -> tuple[float, float]:
    """The position at arc length `s_m` along a polyline (clamped to its ends)."""
    if len(points) == 1:
        return float(points[0, 0]), float(points[0, 1])
    cum = cumulative_length(points) if cumulative is None else cumulative
    return float(np.interp(s_m, cum, points[:, 0])), float(np.interp(s_m, cum, points[:, 1]))


def sub_polyline(points: Points, s0_m: float, s1_m: float) -> Points:
    """The part of a polyline between arc lengths s0 and s1 (reversed when s1 < s0)."""
    if s1_m < s0_m:
        return sub_polyline(points, s1_m, s0_m)[::-1].copy()
    cumulative = cumulative_length(points)
    inner = points[(cumulative > s0_m) & (cumulative < s1_m)]
    start = point_at_arc(points, s0_m, cumulative)
    end = point_at_arc(points, s1_m, cumulative)
    return np.vstack([np.array([start]), inner, np.array([end])])


def densify(polyline: Points, *, step_m: float) -> Points:
    """Points along a polyline no further apart than `step_m` (every vertex kept)."""
    if len(polyline) < 2:
        return polyline
    pieces: list[Points] = []
    for a, b in zip(polyline[:-1], polyline[1:], strict=True):
        count = max(1, int(math.ceil(math.hypot(*(b - a)) / step_m)))
        t = np.arange(count)[:, None] / count
        pieces.append(a + t * (b - a))
    pieces.append(polyline[-1:])
    return np.vstack(pieces)


def polygon_parts(geometry: Any) -> list[Polygon]:
    """The non-empty polygons of a Polygon, MultiPolygon or GeometryCollection."""
    if isinstance(geometry, Polygon):
        return [geometry] if not geometry.is_empty else []
    return [part for part in getattr(geometry, "geoms", []) if isinstance(part, Polygon) and not part.is_empty]


def wrap_angle(angle_rad: float) -> float:
    """The angle in [-π, π)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
