"""The potential-field (PF) map of the paper, eqs (3)-(10) and (18) (DESIGN §3.2).

Association (eqs 3-5). A scan at P0 with readings D_i^0 (sensor directions e_i) is associated with
every grid location P_j whose centre lies within the association radius of P0. For each P_j,
T0 = |P_j − P0| and the distance sensor i would read at P_j is estimated as

    first-order, eq (3):  D̂_i^j = D_i^0 − T0 cos β_i = D_i^0 − (P_j − P0)·e_i
    exact (beyond the paper): D̂_i^j = the distance from P_j along e_i to the sensed boundary, the
        star polygon through the hit points P0 + D_i^0 e_i (the hit points re-cast from P_j).

(The first-order estimate is exactly the distance to a wall through the hit point perpendicular to
the beam.) A reading at max range is "no echo": that sensor adds no potential and no constraint.
The weight is w_j = exp(−η T0²) (eq 4). If any D̂_i^j < 0 (condition 5 fails; for the exact
variant: P_j lies outside the sensed polygon) the estimate is discarded (eq 8's "otherwise").
A discarded location counts as obstacle evidence only when it lies in the cone of the sensor it
is in front of and beyond that sensor's echo (the shadow of the sensed obstacle); one cut off only
by another sensor's half-plane — the first-order artefact around corners — gives no evidence and
stays non-visited. Otherwise û_j = Σ_i exp(−λ D̂_i^j) (eq 6).

Which association: with the default cone sonar (nearest echo of 3 rays over ±11.25°) eq (3) has
the lower eq-18 error and folds much faster than the exact re-cast (README, "Measured"); the exact
re-cast wins only for an ideal single-ray sensor, because a cone's nearest echo does not come from
the centre ray the re-cast puts it on, while eq (3)'s perpendicular wall is what a nearest-echo
reading of an oblique wall means. So eq (3) is the default; "exact" stays selectable.

Fusion (eqs 7-10). Ω_j collects every accepted û_j with its weight; u_j is the weight-normalised
mean Σ û w / Σ w (eqs 9-10), except that a measurement taken at the location itself (the scan's
P0 lies in cell j, w = 1) wins: then u_j is the mean of those. The map keeps only running sums
per cell (Σw, Σwû, Σw_obstacle, and the self-measurement sum and count), so folding a scan costs
O(cells touched), and `fold` is vectorised over a whole batch of scans: stencil offsets are
precomputed once; for headings on the sensor ring's own lattice (multiples of 2π/n, which the
exploration keeps) eq (6) factorises, Σ_i exp(−λ(A_i − S_ji)) = Σ_i exp(−λA_i)·exp(λS_ji), into one
(N, n) × (n, M) product over the batch; other headings take the general (N, M, n) path.

Distances inside the PF are in CELLS, as the gains of Table 1 are (η = 1/600, λ = 1, d_m = 8).

Error (eq 18): ε = sqrt(mean_j (u_j − ū_j)²) over estimated locations that are truly free, where
ū_j = Σ_i exp(−λ D_i^j) uses the true distances from the cell centre along the ring's lattice
directions (no cone, no noise). Coverage: share of truly free cells with an estimate. The 2D
projection (DESIGN §3.4): free where estimated, u_j ≤ `free_threshold` and the share of association
weight that put the cell in a shadow is below `obstacle_share_max`; obstacle where
associated but not free; unknown elsewhere (unknown is never free). Free-space IoU compares
projected free with true free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.sonar import SonarConfig, cast_rays
from corridor.traffic.world import Workspace

FloatArray = NDArray[np.float64]
Association = Literal["first-order", "exact"]
ASSOCIATIONS: tuple[Association, ...] = ("first-order", "exact")
_NO_ECHO_CELLS = 1.0e6  # the distance a no-echo reading stands for, in cells


@dataclass(frozen=True, slots=True, kw_only=True)
class PFParams:
    """Gains and association settings; distances in cells (Table 1)."""

    eta: float = 1.0 / 600.0
    lam: float = 1.0
    association_radius_cells: float = 8.0
    association: Association = "first-order"
    free_threshold: float = 6.0  # projection: u above this counts as obstacle
    obstacle_share_max: float = 0.9  # projection: free needs less than this share of weight "behind"

    def __post_init__(self) -> None:
        if self.association not in ASSOCIATIONS:
            raise ValueError(f"association must be one of {ASSOCIATIONS}, got {self.association!r}")
        if not 0.0 < self.obstacle_share_max <= 1.0:
            raise ValueError(f"obstacle_share_max must lie in (0, 1], got {self.obstacle_share_max}")
        for name in ("eta", "lam", "association_radius_cells", "free_threshold"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class PFSnapshot:
    """An immutable copy of the map. Grids are (rows, cols), row 0 at the bottom."""

    u: NDArray[np.float32]  # NaN where no estimate
    estimated: NDArray[np.bool_]
    obstacle_evidence: NDArray[np.float32]  # share of association weight that failed (5); 0 if none
    associated: NDArray[np.bool_]  # some scan reached this cell (estimate or obstacle evidence)
    visited: NDArray[np.bool_]  # a scan was taken in this cell
    n_scans: int
    resolution_m: float

    def __post_init__(self) -> None:
        for grid in (self.u, self.estimated, self.obstacle_evidence, self.associated, self.visited):
            grid.flags.writeable = False


@dataclass(frozen=True, slots=True, kw_only=True)
class MapMetrics:
    coverage: float
    pf_rms_error: float
    free_space_iou: float
    estimated_free_cells: int
    true_free_cells: int


@dataclass(frozen=True, slots=True)
class _Stencil:
    dc: NDArray[np.int64]  # (M,)
    dr: NDArray[np.int64]
    centre: int  # index of offset (0, 0)


def _stencil(radius_cells: float) -> _Stencil:
    reach = int(math.ceil(radius_cells + 1))
    grid_c, grid_r = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1))
    keep = np.hypot(grid_c, grid_r) <= radius_cells + math.sqrt(0.5) + 1e-9
    dc, dr = grid_c[keep].astype(np.int64), grid_r[keep].astype(np.int64)
    centre = int(np.flatnonzero((dc == 0) & (dr == 0))[0])
    return _Stencil(dc=dc, dr=dr, centre=centre)


class PFMap:
    """Running-sum PF map over a grid, eqs (3)-(10). Not thread-safe; snapshot() for readers."""

    def __init__(
        self,
        *,
        width_cells: int,
        height_cells: int,
        resolution_m: float,
        sonar: SonarConfig,
        params: PFParams,
    ) -> None:
        if width_cells < 1 or height_cells < 1:
            raise ValueError("the map needs at least one cell")
        if not (math.isfinite(resolution_m) and resolution_m > 0):
            raise ValueError(f"resolution_m must be positive, got {resolution_m}")
        self.width_cells, self.height_cells = width_cells, height_cells
        self.resolution_m = resolution_m
        self.sonar, self.params = sonar, params
        n_cells = width_cells * height_cells
        self._sum_w = np.zeros(n_cells)
        self._sum_wu = np.zeros(n_cells)
        self._obstacle_w = np.zeros(n_cells)
        self._self_u = np.zeros(n_cells)
        self._self_n = np.zeros(n_cells)
        self._n_scans = 0
        self._stencil = _stencil(params.association_radius_cells)
        n = sonar.n_sensors
        lattice = 2.0 * math.pi * np.arange(n) / n
        self._lattice_cos, self._lattice_sin = np.cos(lattice), np.sin(lattice)
        st = self._stencil
        # S[m, c] = (offset m)·e_c, the stencil's projections on the lattice directions (cells).
        self._s = st.dc[:, None] * self._lattice_cos[None, :] + st.dr[:, None] * self._lattice_sin[None, :]
        self._s32 = np.ascontiguousarray(self._s.T.astype(np.float32))  # (n, M)
        self._exp_s_t = np.ascontiguousarray(np.exp(params.lam * self._s).T)  # (n, M)

    @property
    def n_scans(self) -> int:
        return self._n_scans

    def fold(self, positions_m: FloatArray, headings_rad: FloatArray, ranges_m: FloatArray) -> None:
        """Fold a batch of N scans: positions (N, 2) m, headings (N,) rad, ranges (N, n_sensors) m.

        Error handling: ValueError on wrong shapes or non-finite values; the map is unchanged then.
        """
        positions = np.asarray(positions_m, dtype=np.float64).reshape(-1, 2)
        headings = np.asarray(headings_rad, dtype=np.float64).reshape(-1)
        ranges = np.asarray(ranges_m, dtype=np.float64)
        n_scans, n = positions.shape[0], self.sonar.n_sensors
        if headings.shape != (n_scans,) or ranges.shape != (n_scans, n):
            raise ValueError(
                f"fold expects positions (N, 2), headings (N,), ranges (N, {n}); got "
                f"{positions.shape}, {headings.shape}, {ranges.shape}"
            )
        if not (np.isfinite(positions).all() and np.isfinite(headings).all() and np.isfinite(ranges).all()):
            raise ValueError("fold: positions, headings and ranges must be finite")
        if n_scans == 0:
            return
        chunk = 512 if self.params.association == "first-order" else 32
        for start in range(0, n_scans, chunk):
            stop = min(start + chunk, n_scans)
            self._fold_chunk(positions[start:stop], headings[start:stop], ranges[start:stop])
        self._n_scans += n_scans

    def _fold_chunk(self, positions: FloatArray, headings: FloatArray, ranges: FloatArray) -> None:
        st, res = self._stencil, self.resolution_m
        eta, radius = self.params.eta, self.params.association_radius_cells
        gx, gy = positions[:, 0] / res, positions[:, 1] / res
        col0, row0 = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
        fx, fy = gx - (col0 + 0.5), gy - (row0 + 0.5)  # P0 relative to its cell centre, cells
        px: FloatArray = np.asarray(st.dc[None, :] - fx[:, None], dtype=np.float64)  # (N, M): P_j − P0
        py: FloatArray = np.asarray(st.dr[None, :] - fy[:, None], dtype=np.float64)
        t2 = px * px + py * py
        cols = col0[:, None] + st.dc[None, :]
        rows = row0[:, None] + st.dr[None, :]
        valid = (t2 <= radius * radius) & (cols >= 0) & (cols < self.width_cells)
        valid &= (rows >= 0) & (rows < self.height_cells)
        # A reading at max range is "no echo": no obstacle within range, so that sensor adds no
        # potential and no constraint (an infinitely far wall), rather than a wall at max range.
        no_echo = ranges >= self.sonar.max_range_m * (1.0 - 1e-9)
        d_cells = np.where(no_echo, _NO_ECHO_CELLS, ranges / res)
        if self.params.association == "exact":
            u_hat, behind = self._associate_exact(px, py, headings, d_cells)
        else:
            lattice_shift = self._lattice_shift(headings)
            if lattice_shift is not None:
                u_hat, behind = self._associate_lattice(fx, fy, lattice_shift, d_cells)
            else:
                u_hat, behind = self._associate_general(px, py, headings, d_cells)
        in_shadow = self._in_cone_beyond_echo(px, py, headings, d_cells, behind)
        n_cells = self._sum_w.size
        flat = np.where(valid, rows * self.width_cells + cols, n_cells).ravel()
        w = np.exp(-eta * t2)
        w_acc = np.where(behind, 0.0, w).ravel()
        self._sum_w += np.bincount(flat, weights=w_acc, minlength=n_cells + 1)[:n_cells]
        self._sum_wu += np.bincount(flat, weights=w_acc * u_hat.ravel(), minlength=n_cells + 1)[:n_cells]
        w_shadow = np.where(in_shadow, w, 0.0).ravel()
        self._obstacle_w += np.bincount(flat, weights=w_shadow, minlength=n_cells + 1)[:n_cells]
        own = flat.reshape(valid.shape)[:, st.centre]
        own_ok = (own < n_cells) & ~behind[:, st.centre]
        self._self_u += np.bincount(own[own_ok], weights=u_hat[own_ok, st.centre], minlength=n_cells)
        self._self_n += np.bincount(own[own_ok], minlength=n_cells)

    def _in_cone_beyond_echo(
        self,
        px: FloatArray,
        py: FloatArray,
        headings: FloatArray,
        d_cells: FloatArray,
        behind: NDArray[np.bool_],
    ) -> NDArray[np.bool_]:
        """Cells inside the cone of the sensor they lie in front of, beyond its echo.

        This is what makes a discarded estimate obstacle evidence: the echo came from that cone at
        distance D, so the cell sits on or behind the sensed obstacle. A location that fails (5)
        only through another sensor's half-plane (first-order artefacts around corners) gives no
        evidence either way and stays non-visited."""
        n = self.sonar.n_sensors
        step = 2.0 * math.pi / n
        out = np.zeros(px.shape, dtype=np.bool_)
        scan, cell = np.nonzero(behind)  # only discarded cells can be evidence
        x, y = px[scan, cell], py[scan, cell]
        bearing = np.arctan2(y, x) - headings[scan]
        sensor = np.round(bearing / step).astype(np.int64) % n
        off_axis = np.abs(np.mod(bearing - sensor * step + math.pi, 2.0 * math.pi) - math.pi)
        echo = d_cells[scan, sensor]
        along = np.hypot(x, y) * np.cos(off_axis)
        inside_cone = off_axis <= self.sonar.beam_half_angle_rad + 1e-9
        out[scan, cell] = inside_cone & (echo < _NO_ECHO_CELLS) & (along > echo - 1e-9)
        return out

    def _lattice_shift(self, headings: FloatArray) -> NDArray[np.int64] | None:
        """k with heading = 2πk/n for every scan, or None if some heading is off the lattice."""
        n = self.sonar.n_sensors
        k = headings * n / (2.0 * math.pi)
        k_round = np.round(k)
        if np.max(np.abs(k - k_round), initial=0.0) > 1e-7:
            return None
        return np.asarray(k_round.astype(np.int64) % n)

    def _associate_lattice(
        self, fx: FloatArray, fy: FloatArray, shift: NDArray[np.int64], d_cells: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Eqs (3), (5), (6) for lattice headings: D̂ = A_c − S_jc with A_c = D_c + f·e_c."""
        n = self.sonar.n_sensors
        lam = self.params.lam
        sensor_of = (np.arange(n)[None, :] - shift[:, None]) % n  # sensor i pointing along lattice c
        d_lattice = np.take_along_axis(d_cells, sensor_of, axis=1)
        a = d_lattice + fx[:, None] * self._lattice_cos[None, :] + fy[:, None] * self._lattice_sin[None, :]
        # û = exp(−λA) · exp(λS), an (N, n) × (n, M) product. numpy's own einsum loop, not BLAS:
        # with an inner dimension of 16 a threaded BLAS call costs far more than it saves on a
        # busy machine (an order of magnitude slower for a batch of 512 scans).
        u_hat = np.einsum("nc,cm->nm", np.exp(-lam * a), self._exp_s_t, optimize=False)
        a32 = a.astype(np.float32)
        behind = self._s32[0][None, :] > a32[:, 0:1]
        for c in range(1, n):
            behind |= self._s32[c][None, :] > a32[:, c : c + 1]
        return u_hat, behind

    def _associate_general(
        self, px: FloatArray, py: FloatArray, headings: FloatArray, d_cells: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Eqs (3), (5), (6) for any heading, (N, M, n) at once."""
        n = self.sonar.n_sensors
        angles = headings[:, None] + 2.0 * math.pi * np.arange(n)[None, :] / n
        cos_i, sin_i = np.cos(angles), np.sin(angles)
        d_hat = d_cells[:, None, :] - (
            px[:, :, None] * cos_i[:, None, :] + py[:, :, None] * sin_i[:, None, :]
        )
        behind = np.asarray((d_hat < 0).any(axis=2))
        u_hat = np.exp(-self.params.lam * d_hat).sum(axis=2)
        return u_hat, behind

    def _associate_exact(
        self, px: FloatArray, py: FloatArray, headings: FloatArray, d_cells: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Re-cast from P_j against the star polygon of hit points (beyond the paper)."""
        n = self.sonar.n_sensors
        angles = headings[:, None] + 2.0 * math.pi * np.arange(n)[None, :] / n
        cos_i, sin_i = np.cos(angles), np.sin(angles)
        no_echo = d_cells >= _NO_ECHO_CELLS
        # No-echo sensors get a polygon vertex beyond anything the stencil can reach.
        far = self.sonar.max_range_m / self.resolution_m + self.params.association_radius_cells + 2.0
        radius = np.where(no_echo, far, d_cells)
        vx, vy = radius * cos_i, radius * sin_i  # hit points relative to P0, (N, n)
        ex, ey = np.roll(vx, -1, axis=1) - vx, np.roll(vy, -1, axis=1) - vy  # edge k: V_k → V_{k+1}
        # Inside test: the edge of the polar sector holding P_j; P_j and P0 on the same side.
        polar = np.arctan2(py, px) - headings[:, None]
        sector = np.floor(np.mod(polar, 2.0 * math.pi) / (2.0 * math.pi / n)).astype(np.int64) % n
        svx, svy = np.take_along_axis(vx, sector, axis=1), np.take_along_axis(vy, sector, axis=1)
        sex, sey = np.take_along_axis(ex, sector, axis=1), np.take_along_axis(ey, sector, axis=1)
        side_p = sex * (py - svy) - sey * (px - svx)
        side_0 = sex * (-svy) - sey * (-svx)
        behind = side_p * side_0 < -1e-12
        # Ray P_j + t e_i against every edge k: shapes (N, M, n_dir, n_edge).
        rx = vx[:, None, None, :] - px[:, :, None, None]
        ry = vy[:, None, None, :] - py[:, :, None, None]
        dxi, dyi = cos_i[:, None, :, None], sin_i[:, None, :, None]
        exk, eyk = ex[:, None, None, :], ey[:, None, None, :]
        denom = dxi * eyk - dyi * exk
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (rx * eyk - ry * exk) / denom
            s = (rx * dyi - ry * dxi) / denom
        ok = (np.abs(denom) > 1e-12) & (t >= -1e-9) & (s >= -1e-9) & (s <= 1 + 1e-9)
        t = np.where(ok, t, np.inf).min(axis=3)  # (N, M, n_dir)
        first_order = d_cells[:, None, :] - (
            px[:, :, None] * cos_i[:, None, :] + py[:, :, None] * sin_i[:, None, :]
        )
        d_hat = np.where(np.isfinite(t), np.maximum(t, 0.0), np.maximum(first_order, 0.0))
        d_hat = np.where(no_echo[:, None, :], _NO_ECHO_CELLS, d_hat)
        u_hat = np.exp(-self.params.lam * d_hat).sum(axis=2)
        return u_hat, behind

    def snapshot(self) -> PFSnapshot:
        shape = (self.height_cells, self.width_cells)
        estimated = (self._sum_w > 0) | (self._self_n > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            fused = np.where(self._sum_w > 0, self._sum_wu / self._sum_w, np.nan)
            own = np.where(self._self_n > 0, self._self_u / self._self_n, np.nan)
            total = self._obstacle_w + self._sum_w
            evidence = np.where(total > 0, self._obstacle_w / total, 0.0)
        u = np.where(self._self_n > 0, own, fused)
        return PFSnapshot(
            u=u.astype(np.float32).reshape(shape),
            estimated=estimated.reshape(shape),
            obstacle_evidence=evidence.astype(np.float32).reshape(shape),
            associated=(estimated | (self._obstacle_w > 0)).reshape(shape),
            visited=(self._self_n > 0).reshape(shape),
            n_scans=self._n_scans,
            resolution_m=self.resolution_m,
        )


# ---------------------------------------------------------------------------------------------
# Truth and metrics


def true_pf(
    workspace: Workspace, sonar: SonarConfig, params: PFParams, mask: NDArray[np.bool_] | None = None
) -> FloatArray:
    """ū_j = Σ_i exp(−λ D_i^j) from true distances (cells) at each cell centre along the lattice
    directions 2πi/n; NaN outside `mask` (default: every truly free cell). Cached per workspace."""
    key = ("true-pf", sonar.n_sensors, sonar.max_range_m, params.lam)
    grid = workspace.derived.get(key)
    if grid is None:
        free = workspace.free
        rows, cols = np.nonzero(free)
        res = workspace.resolution_m
        origins = np.column_stack([(cols + 0.5) * res, (rows + 0.5) * res])
        n = sonar.n_sensors
        directions = np.broadcast_to(2.0 * math.pi * np.arange(n) / n, (rows.size, n))
        grid = np.full(free.shape, np.nan)
        for start in range(0, rows.size, 8192):
            stop = min(start + 8192, rows.size)
            dist = cast_rays(
                workspace,
                origins[start:stop],
                np.ascontiguousarray(directions[start:stop]),
                sonar.max_range_m,
            )
            grid[rows[start:stop], cols[start:stop]] = np.exp(-params.lam * dist / res).sum(axis=1)
        workspace.derived[key] = grid
    if mask is None:
        return grid.copy()
    return np.where(mask, grid, np.nan)


def project_free(
    snapshot: PFSnapshot, *, threshold: float, obstacle_share_max: float = 0.9
) -> NDArray[np.int8]:
    """The 2D map: 1 free, 0 unknown, −1 obstacle (unknown is never free).

    Free: estimated, u ≤ threshold, and less than `obstacle_share_max` of the association weight
    put the cell in a shadow. A scan accepting a cell is strong evidence (it passed all n
    constraints of (5)); a shadow can be a cone's edge grazing a corner. Measured on the hall after
    Table 1: a majority vote (½) gave IoU 0.90, 0.9 gave 0.975, both with no false free cell; PF
    thresholds from 5 up change nothing there (99 % of free cells have u < 3.1), 3 costs 0.01."""
    with np.errstate(invalid="ignore"):
        free = (
            snapshot.estimated & (snapshot.u <= threshold) & (snapshot.obstacle_evidence < obstacle_share_max)
        )
    out = np.zeros(snapshot.u.shape, dtype=np.int8)
    out[snapshot.associated] = -1
    out[free] = 1
    return out


def evaluate_map(
    snapshot: PFSnapshot, workspace: Workspace, sonar: SonarConfig, params: PFParams
) -> MapMetrics:
    """Coverage, eq-18 error (over estimated, truly free cells) and free-space IoU."""
    if snapshot.u.shape != workspace.occupied.shape:
        raise ValueError(
            f"snapshot grid {snapshot.u.shape} does not match workspace {workspace.occupied.shape}"
        )
    free = workspace.free
    estimated_free = snapshot.estimated & free
    n_free = int(free.sum())
    n_est = int(estimated_free.sum())
    if n_est:
        truth = true_pf(workspace, sonar, params)
        diff = snapshot.u[estimated_free].astype(np.float64) - truth[estimated_free]
        rms = float(np.sqrt(np.mean(diff * diff)))
    else:
        rms = 0.0
    projected = (
        project_free(snapshot, threshold=params.free_threshold, obstacle_share_max=params.obstacle_share_max)
        == 1
    )
    union = int((projected | free).sum())
    iou = float((projected & free).sum()) / union if union else 0.0
    return MapMetrics(
        coverage=n_est / n_free if n_free else 0.0,
        pf_rms_error=rms,
        free_space_iou=iou,
        estimated_free_cells=n_est,
        true_free_cells=n_free,
    )
