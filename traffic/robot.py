"""The simulated agent: kinematics eqs (1)-(2) and its sonar ring (DESIGN §3.1).

Eq (1) P(j) = F(P(0), u(0)) + v(0) with the control u(0) = [T(0), Δθ(0)] and, as in the paper,
no position noise (v = 0). Eq (2): x_j = x_0 + T cos Δθ, y_j = y_0 + T sin Δθ — the agent turns to
the commanded direction and travels T along it; its heading becomes that direction.

The robot is a disc of radius r. A commanded move is checked against the TRUE workspace (the
sonar is wrong sometimes, so the host can command a move into an obstacle): the disc slides along
the segment and stops at the last position where it overlaps no occupied cell (found by sampling
the segment at a quarter cell and refining the first collision by bisection); the outcome says
`contact=True`. Overlap test: the distance from the disc centre to each nearby occupied cell's
square is below r (exact for squares).

`start_poses` places N agents deterministically from a seed: free positions with clearance, on
the largest connected free region, spread out by a farthest-point rule, heading 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.geometry import wrap_angle
from corridor.traffic.sonar import SonarConfig, simulate_scan
from corridor.traffic.world import Workspace


@dataclass(frozen=True, slots=True, kw_only=True)
class Pose:
    x_m: float
    y_m: float
    heading_rad: float


@dataclass(frozen=True, slots=True, kw_only=True)
class MoveOrder:
    """Eq (2): turn to `direction_rad` (the heading becomes it), then travel `distance_m`."""

    direction_rad: float
    distance_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.direction_rad) and math.isfinite(self.distance_m)):
            raise ValueError("a move's direction and distance must be finite")
        if self.distance_m < 0:
            raise ValueError(f"a move's distance must be >= 0, got {self.distance_m}")


@dataclass(frozen=True, slots=True, kw_only=True)
class MoveOutcome:
    pose: Pose
    travelled_m: float
    contact: bool  # stopped early because the move would hit a true obstacle


def disc_collides(
    workspace: Workspace, xs_m: NDArray[np.float64], ys_m: NDArray[np.float64], radius_m: float
) -> NDArray[np.bool_]:
    """For each centre, does a disc of `radius_m` overlap an occupied cell (or leave the map)?"""
    res = workspace.resolution_m
    xs = np.asarray(xs_m, dtype=np.float64).reshape(-1)
    ys = np.asarray(ys_m, dtype=np.float64).reshape(-1)
    reach = int(math.ceil(radius_m / res)) + 1
    offsets = np.arange(-reach, reach + 1)
    col0 = np.floor(xs / res).astype(np.int64)
    row0 = np.floor(ys / res).astype(np.int64)
    cols = col0[:, None, None] + offsets[None, None, :]
    rows = row0[:, None, None] + offsets[None, :, None]
    cols, rows = np.broadcast_arrays(cols, rows)
    height, width = workspace.occupied.shape
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    blocked = ~inside
    blocked[inside] = workspace.occupied[rows[inside], cols[inside]]
    half = res / 2
    ex = np.maximum(np.abs(xs[:, None, None] - (cols + 0.5) * res) - half, 0.0)
    ey = np.maximum(np.abs(ys[:, None, None] - (rows + 0.5) * res) - half, 0.0)
    close = ex * ex + ey * ey < radius_m * radius_m
    return np.asarray((blocked & close).any(axis=(1, 2)))


class SimRobot:
    """A simulated agent in a known (true) workspace, with its own seeded sonar generator."""

    def __init__(
        self, *, workspace: Workspace, pose: Pose, sonar: SonarConfig, radius_m: float, seed: int
    ) -> None:
        if not (math.isfinite(radius_m) and radius_m > 0):
            raise ValueError(f"radius_m must be positive, got {radius_m}")
        self._workspace = workspace
        self._pose = pose
        self._sonar = sonar
        self._radius_m = radius_m
        self._rng = np.random.default_rng(seed)

    @property
    def pose(self) -> Pose:
        return self._pose

    @property
    def radius_m(self) -> float:
        return self._radius_m

    def move(self, order: MoveOrder) -> MoveOutcome:
        """Eq (2), stopping at contact with a true obstacle."""
        heading = wrap_angle(order.direction_rad)
        x0, y0 = self._pose.x_m, self._pose.y_m
        ux, uy = math.cos(heading), math.sin(heading)
        travelled = self._free_travel(x0, y0, ux, uy, order.distance_m)
        contact = travelled < order.distance_m - 1e-9
        self._pose = Pose(x_m=x0 + travelled * ux, y_m=y0 + travelled * uy, heading_rad=heading)
        return MoveOutcome(pose=self._pose, travelled_m=travelled, contact=contact)

    def _free_travel(self, x0: float, y0: float, ux: float, uy: float, distance_m: float) -> float:
        ws, r = self._workspace, self._radius_m
        if distance_m <= 0:
            return 0.0
        step = ws.resolution_m / 4
        n = int(math.ceil(distance_m / step))
        ts = np.linspace(0.0, distance_m, n + 1)
        collide = disc_collides(ws, x0 + ts * ux, y0 + ts * uy, r)
        if not collide.any():
            return distance_m
        first = int(np.argmax(collide))
        if first == 0:
            return 0.0
        lo, hi = float(ts[first - 1]), float(ts[first])
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            if disc_collides(ws, np.array([x0 + mid * ux]), np.array([y0 + mid * uy]), r)[0]:
                hi = mid
            else:
                lo = mid
        return lo

    def scan(self) -> NDArray[np.float64]:
        """One ring of sonar readings at the current pose (the robot's own seeded generator)."""
        return simulate_scan(
            self._workspace,
            x_m=self._pose.x_m,
            y_m=self._pose.y_m,
            heading_rad=self._pose.heading_rad,
            config=self._sonar,
            rng=self._rng,
        )


def robot_seed(seed: int, agent_index: int) -> int:
    """A per-agent sonar seed, deterministic in (seed, agent_index)."""
    return int(np.random.SeedSequence([seed, agent_index, 0x50A4]).generate_state(1, dtype=np.uint64)[0] >> 1)


def start_poses(workspace: Workspace, *, n_agents: int, seed: int, radius_m: float) -> list[Pose]:
    """N deterministic start poses: free cell centres with clearance ≥ r + one cell, on the largest
    connected region of such cells, spread out (each new agent is the farthest of 64 seeded
    candidates from those already placed), heading 0. When that region has no room for N (a map of
    one-cell aisles has few cells a cell away from every wall), cells with clearance ≥ r are taken.

    Error handling: ValueError when the map has no room for N agents.
    """
    from scipy import ndimage

    if n_agents < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    res = workspace.resolution_m
    clearance_m = (
        ndimage.distance_transform_edt(np.pad(workspace.free, 1, constant_values=False))[1:-1, 1:-1] * res
    )
    clearance_m = clearance_m - res / 2
    roomy = clearance_m >= radius_m + res
    if roomy.any():
        try:
            return _spread(workspace, roomy, n_agents=n_agents, seed=seed, radius_m=radius_m)
        except ValueError:
            pass  # too few roomy cells: any cell that holds the robot
    return _spread(workspace, clearance_m >= radius_m + 0.01 * res, n_agents=n_agents, seed=seed, radius_m=radius_m)


def _spread(
    workspace: Workspace, allowed: NDArray[np.bool_], *, n_agents: int, seed: int, radius_m: float
) -> list[Pose]:
    """N cells of `allowed`'s largest region, spread out (see `start_poses`)."""
    from scipy import ndimage

    res = workspace.resolution_m
    labels, count = ndimage.label(allowed, structure=np.ones((3, 3)))
    if count == 0:
        raise ValueError(f"{workspace.name}: no free cell leaves room for a robot of radius {radius_m} m")
    sizes = np.bincount(labels.ravel())[1:]
    region = labels == int(np.argmax(sizes)) + 1
    rows, cols = np.nonzero(region)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x57A7]))
    min_gap_cells = 2 * radius_m / res + 1
    chosen: list[int] = [int(rng.integers(rows.size))]
    while len(chosen) < n_agents:
        candidates = rng.integers(rows.size, size=64)
        cr, cc = rows[candidates], cols[candidates]
        d = np.min(np.hypot(cr[:, None] - rows[chosen][None, :], cc[:, None] - cols[chosen][None, :]), axis=1)
        best = int(np.argmax(d))
        if d[best] < min_gap_cells:
            free_left = np.min(
                np.hypot(rows[:, None] - rows[chosen][None, :], cols[:, None] - cols[chosen][None, :]), axis=1
            )
            best_any = int(np.argmax(free_left))
            if free_left[best_any] < min_gap_cells:
                raise ValueError(f"{workspace.name}: no room for {n_agents} robots of radius {radius_m} m")
            chosen.append(best_any)
            continue
        chosen.append(int(candidates[best]))
    return [Pose(x_m=(cols[i] + 0.5) * res, y_m=(rows[i] + 0.5) * res, heading_rad=0.0) for i in chosen]
