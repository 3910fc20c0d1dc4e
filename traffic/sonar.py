"""Simulated ring of ultrasonic sensors (DESIGN §3.1; the paper's §2.1.1: 16 US sensors equally
placed around the body, measuring L⁰ = [D_1⁰, …, D_16⁰]).

Geometry. Sensor i points along heading + 2πi/n (sensor 0 along the heading). Each sensor is a
beam cone of half width `beam_half_angle_rad`; the cone is sampled by `rays_per_beam` rays and the
sensor returns the *nearest* echo in its cone, as a real sonar does. Rays are cast exactly through
the grid (Amanatides–Woo traversal, vectorised over all rays with numpy): the distance is the
length of the ray up to the face of the first occupied cell; outside the map counts as obstacle.

Error model (the paper's §3: "false echoes from the corners, non-perpendicular measuring angles,
and outer noises"), all drawn from the caller's seeded generator, a fixed number of draws per
sensor so that a scan's randomness never depends on which effect fired:
- range noise: Gaussian with σ = range_noise_m + range_noise_per_m · d (grows with range);
- specular misses: at incidence α (between the beam and the surface normal, estimated from a
  smoothed occupancy gradient so that discs and diagonals have sensible normals) beyond
  `specular_angle_rad`, the echo is lost with a probability rising linearly to
  `specular_miss_prob` at grazing incidence; a lost echo returns max range or, with probability
  `specular_long_echo_share`, a longer multipath echo (d · U(1.2, 2.0));
- false echoes near corners: when the hit lies within `corner_radius_m` of a convex or concave
  corner, with probability `corner_echo_prob` the reading is a phantom at d · U(0.5, 1.0);
- outer noise: with probability `outlier_prob` a reading uniform in [min range, max range].
Readings are clipped to [0, max_range_m] and always finite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.world import Workspace

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True)
class SonarConfig:
    """The sonar and its error model; shared with the area-of-navigation computation."""

    n_sensors: int = 16
    max_range_m: float = 10.0
    min_range_m: float = 0.02
    beam_half_angle_rad: float = math.pi / 16  # half of 360°/16
    rays_per_beam: int = 3
    range_noise_m: float = 0.01  # σ at zero range
    range_noise_per_m: float = 0.01  # σ grows by this much per metre of range
    specular_angle_rad: float = math.radians(60.0)
    specular_miss_prob: float = 0.5  # at grazing incidence (90°)
    specular_long_echo_share: float = 0.3
    corner_radius_m: float = 0.5
    corner_echo_prob: float = 0.1
    outlier_prob: float = 0.005

    def __post_init__(self) -> None:
        if self.n_sensors < 1:
            raise ValueError(f"n_sensors must be >= 1, got {self.n_sensors}")
        if self.rays_per_beam < 1:
            raise ValueError(f"rays_per_beam must be >= 1, got {self.rays_per_beam}")
        for name in ("max_range_m", "beam_half_angle_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError("min_range_m must lie in [0, max_range_m)")
        for name in ("specular_miss_prob", "specular_long_echo_share", "corner_echo_prob", "outlier_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {value}")

    def noiseless(self) -> SonarConfig:
        """The same geometry with every error source off (a perfect sonar)."""
        return replace(
            self,
            range_noise_m=0.0,
            range_noise_per_m=0.0,
            specular_miss_prob=0.0,
            corner_echo_prob=0.0,
            outlier_prob=0.0,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class RayHits:
    """Result of a cast: distance and, where a ray hit, the occupied cell and the crossed face."""

    distance_m: FloatArray
    hit: NDArray[np.bool_]
    hit_col: NDArray[np.int64]
    hit_row: NDArray[np.int64]
    face_axis: NDArray[np.int8]  # 0: crossed a vertical face (x step), 1: horizontal (y step)


def sensor_directions_rad(heading_rad: float, n_sensors: int) -> FloatArray:
    """Directions of an evenly spaced ring, sensor 0 along the heading, wrapped to [-π, π)."""
    angles = heading_rad + 2.0 * math.pi * np.arange(n_sensors) / n_sensors
    return np.asarray((angles + math.pi) % (2.0 * math.pi) - math.pi, dtype=np.float64)


def cast_rays(
    workspace: Workspace,
    origins_m: NDArray[np.float64],
    directions_rad: NDArray[np.float64],
    max_range_m: float,
) -> FloatArray:
    """Exact grid distances from each origin along each direction, capped at `max_range_m`.

    `origins_m` is (N, 2); `directions_rad` is (N,) or (N, K) (K rays per origin). Returns an
    array shaped like `directions_rad`. An origin inside an obstacle or outside the map gives 0.
    """
    return cast_rays_detailed(workspace, origins_m, directions_rad, max_range_m).distance_m


def cast_rays_detailed(
    workspace: Workspace,
    origins_m: NDArray[np.float64],
    directions_rad: NDArray[np.float64],
    max_range_m: float,
) -> RayHits:
    origins = np.asarray(origins_m, dtype=np.float64).reshape(-1, 2)
    directions = np.asarray(directions_rad, dtype=np.float64)
    if directions.shape[0] != origins.shape[0]:
        raise ValueError(f"{origins.shape[0]} origins but {directions.shape[0]} direction rows")
    shape = directions.shape
    per_origin = 1 if directions.ndim == 1 else int(np.prod(shape[1:]))
    angles = directions.reshape(-1)
    ox = np.repeat(origins[:, 0], per_origin)
    oy = np.repeat(origins[:, 1], per_origin)
    hits = _traverse(workspace, ox, oy, angles, max_range_m)
    return RayHits(
        distance_m=hits.distance_m.reshape(shape),
        hit=hits.hit.reshape(shape),
        hit_col=hits.hit_col.reshape(shape),
        hit_row=hits.hit_row.reshape(shape),
        face_axis=hits.face_axis.reshape(shape),
    )


def _traverse(
    workspace: Workspace, ox_m: FloatArray, oy_m: FloatArray, angles: FloatArray, max_range_m: float
) -> RayHits:
    """Amanatides–Woo traversal in cell units, all rays advanced together."""
    res = workspace.resolution_m
    occupied = workspace.occupied
    height, width = occupied.shape
    n = angles.size
    max_t = max_range_m / res
    gx, gy = ox_m / res, oy_m / res
    dx, dy = np.cos(angles), np.sin(angles)
    col = np.floor(gx).astype(np.int64)
    row = np.floor(gy).astype(np.int64)
    step_x = np.where(dx > 0, 1, -1).astype(np.int64)
    step_y = np.where(dy > 0, 1, -1).astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_x = np.where(np.abs(dx) > 1e-12, 1.0 / np.abs(dx), np.inf)
        inv_y = np.where(np.abs(dy) > 1e-12, 1.0 / np.abs(dy), np.inf)
        next_x = np.where(dx > 0, col + 1 - gx, gx - col) * inv_x
        next_y = np.where(dy > 0, row + 1 - gy, gy - row) * inv_y
    next_x = np.where(np.isfinite(next_x), next_x, np.inf)
    next_y = np.where(np.isfinite(next_y), next_y, np.inf)

    distance = np.full(n, max_range_m, dtype=np.float64)
    hit = np.zeros(n, dtype=np.bool_)
    hit_col = np.full(n, -1, dtype=np.int64)
    hit_row = np.full(n, -1, dtype=np.int64)
    face = np.zeros(n, dtype=np.int8)

    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    start_blocked = ~inside
    start_blocked[inside] = occupied[row[inside], col[inside]]
    distance[start_blocked] = 0.0
    hit[start_blocked] = True
    hit_col[start_blocked] = col[start_blocked]
    hit_row[start_blocked] = row[start_blocked]

    active = np.flatnonzero(~start_blocked)
    c, r = col[active], row[active]
    sx, sy = step_x[active], step_y[active]
    ix, iy = inv_x[active], inv_y[active]
    tx, ty = next_x[active], next_y[active]
    while active.size:
        along_x = tx < ty
        t = np.where(along_x, tx, ty)
        c = np.where(along_x, c + sx, c)
        r = np.where(along_x, r, r + sy)
        tx = np.where(along_x, tx + ix, tx)
        ty = np.where(along_x, ty, ty + iy)
        beyond = t >= max_t
        inb = (c >= 0) & (c < width) & (r >= 0) & (r < height)
        blocked = ~inb
        blocked[inb] = occupied[r[inb], c[inb]]
        blocked &= ~beyond
        if blocked.any():
            which = active[blocked]
            distance[which] = t[blocked] * res
            hit[which] = True
            hit_col[which] = c[blocked]
            hit_row[which] = r[blocked]
            face[which] = np.where(along_x[blocked], 0, 1)
        keep = ~(blocked | beyond)
        if not keep.all():
            active, c, r, sx, sy, ix, iy, tx, ty = (a[keep] for a in (active, c, r, sx, sy, ix, iy, tx, ty))
    return RayHits(distance_m=distance, hit=hit, hit_col=hit_col, hit_row=hit_row, face_axis=face)


# ---------------------------------------------------------------------------------------------
# Per-workspace surface data for the error model (normals, corner zones), cached by identity.


@dataclass(frozen=True, slots=True, kw_only=True)
class _Surface:
    normal_x: NDArray[np.float32]
    normal_y: NDArray[np.float32]
    corner_zone: NDArray[np.bool_]


def _surface(workspace: Workspace, corner_radius_m: float) -> _Surface:
    key = ("sonar-surface", corner_radius_m)
    cached = workspace.derived.get(key)
    if isinstance(cached, _Surface):
        return cached
    from scipy import ndimage

    occ = workspace.occupied
    padded = np.pad(occ, 1, constant_values=True).astype(np.float64)
    smooth = ndimage.gaussian_filter(padded, sigma=1.0)[1:-1, 1:-1]
    grad_row, grad_col = np.gradient(smooth)
    # Outward normal points from obstacle to free space: against the occupancy gradient.
    norm = np.hypot(grad_col, grad_row)
    with np.errstate(divide="ignore", invalid="ignore"):
        nx = np.where(norm > 1e-9, -grad_col / norm, 0.0)
        ny = np.where(norm > 1e-9, -grad_row / norm, 0.0)
    # Corners: an occupied cell with free neighbours across an x-face and a y-face (convex), or a
    # free cell with occupied neighbours across an x-face and a y-face (concave).
    p = np.pad(occ, 1, constant_values=True)
    left, right = p[1:-1, :-2], p[1:-1, 2:]
    down, up = p[:-2, 1:-1], p[2:, 1:-1]
    convex = occ & ((~left) | (~right)) & ((~down) | (~up))
    concave = (~occ) & (left | right) & (down | up)
    corners = convex | concave
    radius_cells = corner_radius_m / workspace.resolution_m
    if radius_cells > 0 and corners.any():
        distance = ndimage.distance_transform_edt(~corners)
        zone = np.asarray(distance <= radius_cells + 0.5)
    else:
        zone = corners
    surface = _Surface(normal_x=nx.astype(np.float32), normal_y=ny.astype(np.float32), corner_zone=zone)
    workspace.derived[key] = surface
    return surface


def simulate_scans(
    workspace: Workspace,
    *,
    positions_m: NDArray[np.float64],
    headings_rad: NDArray[np.float64],
    config: SonarConfig,
    rng: np.random.Generator,
) -> FloatArray:
    """Readings of many sonar rings at once: (N, n_sensors), all finite in [0, max_range_m]."""
    positions = np.asarray(positions_m, dtype=np.float64).reshape(-1, 2)
    headings = np.asarray(headings_rad, dtype=np.float64).reshape(-1)
    n_scans, n_sensors, k = positions.shape[0], config.n_sensors, config.rays_per_beam
    centres = headings[:, None] + 2.0 * math.pi * np.arange(n_sensors)[None, :] / n_sensors
    if k == 1:
        offsets = np.zeros(1)
    else:
        offsets = np.linspace(-config.beam_half_angle_rad, config.beam_half_angle_rad, k)
    angles = centres[:, :, None] + offsets[None, None, :]
    hits = cast_rays_detailed(workspace, positions, angles.reshape(n_scans, -1), config.max_range_m)
    dist = hits.distance_m.reshape(n_scans, n_sensors, k)
    nearest = np.argmin(dist, axis=2)
    take = (np.arange(n_scans)[:, None], np.arange(n_sensors)[None, :], nearest)
    d = dist[take]
    hit = hits.hit.reshape(n_scans, n_sensors, k)[take]
    hit_col = hits.hit_col.reshape(n_scans, n_sensors, k)[take]
    hit_row = hits.hit_row.reshape(n_scans, n_sensors, k)[take]
    face = hits.face_axis.reshape(n_scans, n_sensors, k)[take]
    ray_angle = angles[take]

    # Fixed draws per sensor: 1 normal + 7 uniforms.
    gauss = rng.standard_normal((n_scans, n_sensors))
    uni = rng.random((n_scans, n_sensors, 7))
    max_r = config.max_range_m

    readings = d + gauss * (config.range_noise_m + config.range_noise_per_m * d)

    surface = _surface(workspace, config.corner_radius_m)
    height, width = workspace.occupied.shape
    inb = hit & (hit_col >= 0) & (hit_col < width) & (hit_row >= 0) & (hit_row < height)
    nx = np.where(face == 0, 1.0, 0.0)
    ny = np.where(face == 0, 0.0, 1.0)
    cc, rr = np.clip(hit_col, 0, width - 1), np.clip(hit_row, 0, height - 1)
    gx = np.where(inb, surface.normal_x[rr, cc], 0.0)
    gy = np.where(inb, surface.normal_y[rr, cc], 0.0)
    smooth_ok = np.hypot(gx, gy) > 0.5
    nx = np.where(smooth_ok, gx, nx)
    ny = np.where(smooth_ok, gy, ny)
    cos_incidence = np.abs(np.cos(ray_angle) * nx + np.sin(ray_angle) * ny)
    incidence = np.arccos(np.clip(cos_incidence, 0.0, 1.0))
    span = max(math.pi / 2 - config.specular_angle_rad, 1e-9)
    p_miss = config.specular_miss_prob * np.clip((incidence - config.specular_angle_rad) / span, 0.0, 1.0)
    missed = hit & (uni[..., 0] < p_miss)
    long_echo = missed & (uni[..., 1] < config.specular_long_echo_share)
    readings = np.where(missed, max_r, readings)
    readings = np.where(long_echo, d * (1.2 + 0.8 * uni[..., 2]), readings)

    near_corner = inb & surface.corner_zone[rr, cc] & ~missed
    phantom = near_corner & (uni[..., 3] < config.corner_echo_prob)
    readings = np.where(phantom, d * (0.5 + 0.5 * uni[..., 4]), readings)

    outlier = uni[..., 5] < config.outlier_prob
    readings = np.where(outlier, config.min_range_m + (max_r - config.min_range_m) * uni[..., 6], readings)
    readings = np.where(np.isfinite(readings), readings, max_r)
    return np.asarray(np.clip(readings, 0.0, max_r), dtype=np.float64)


def simulate_scan(
    workspace: Workspace,
    *,
    x_m: float,
    y_m: float,
    heading_rad: float,
    config: SonarConfig,
    rng: np.random.Generator,
) -> FloatArray:
    """One ring of readings (n_sensors,), finite, in [0, max_range_m]."""
    scans = simulate_scans(
        workspace,
        positions_m=np.array([[x_m, y_m]]),
        headings_rad=np.array([heading_rad]),
        config=config,
        rng=rng,
    )
    return np.asarray(scans[0], dtype=np.float64)
