"""Multi-agent exploration: the paper's motion strategies, eqs (11)-(17), and its loop (DESIGN §3.3).

The host holds the global PF map and every agent's position and plans each agent's next move
P_0^{k+1} = P_0^k + d_s·e^{jφ} (eq 11). The direction φ is a sensing sector: the n sectors are
the ring's lattice directions 2πc/n (agents start with heading 0 and always move along a sector
centre, so their sensor rings stay on the lattice and the PF map takes its fast path). For an
agent at P, sector c holds the cells whose bearing from P is within half a sector of 2πc/n.

- Directional-1 (eqs 12, 14, 15): Δ_c = std{u^k_j − u^{k−1}_j : j in sector c, |P_j − P| ≤ d_m}
  (eq 12; a location without an estimate counts as u = 0, so a newly seen region changes most).
  The agent takes the admissible sector of largest Δ_c (eq 14) and, in it, the farthest location
  its sensed range allows (eq 15: the location of largest L_i, capped at d_m).
- Directional-2 (eqs 13, 16): the same sector; in it, the location (every cell step along the
  sector centre up to the allowed length) of smallest Λ, the std of the estimated PF around it
  (eq 13's std over the window of sectors c−1..c+1 around the candidate, within d_m/2).
- Random (eq 17): φ uniform over the admissible sectors, d_s uniform in [1, d_m] cells.

Admissible sectors (eq 14's ∀j, P_j ∉ τ_i and the safety rule): no other agent (live, or the
last known pose of a lost one) within 2·d_m in the sector, counting the other agent's disc; not
the direction whose last move ended in contact; at least one cell of free travel. Every move
satisfies d_s ≤ D_i − r, the sensed free range of the sensor pointing that way (from the agent's
last scan) minus the robot radius, and is cut further where the robot's disc would sweep over any
echo of that scan (a centre ray alone lets the disc graze a corner its neighbours saw). Planned
moves also keep 2r + ½ cell from the other agents' positions and from the targets planned earlier
in the round (agents are planned in sorted id order, so the result is deterministic).

"Until non-visited location ≠ 0" (the paper's loop): a location is visited once some scan has been
associated with it (an estimate, or shadow evidence: it lay in a sensor's cone beyond its echo).
Beyond the paper, two rules keep the strategies productive: the directional strategies only
consider sectors that still hold non-visited locations their own sensor saw as open (within
d_m + the association radius and in front of that sector's echo); when no sector does, the agent
heads for the nearest frontier (a navigable cell next to a non-visited one) along the geodesic
over the global map (scikit-image's MCP). The loop ends when no frontier is reachable from any
agent, or when the step budget is spent.

Rounds: round 0 is the initial scan at the start poses; each later round is next_moves → move →
scan → fold_round. `step` counts folded rounds, so a budget of K steps ends after K + 1 rounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.geometry import wrap_angle
from corridor.traffic.pfmap import Association, MapMetrics, PFMap, PFParams, PFSnapshot, evaluate_map
from corridor.traffic.robot import MoveOrder, Pose, SimRobot, robot_seed, start_poses
from corridor.traffic.sonar import SonarConfig
from corridor.traffic.world import Workspace

FloatArray = NDArray[np.float64]


class Strategy(StrEnum):
    DIRECTIONAL_1 = "directional-1"
    DIRECTIONAL_2 = "directional-2"
    RANDOM = "random"


@dataclass(frozen=True, slots=True, kw_only=True)
class ExplorationConfig:
    n_agents: int = 6
    steps: int = 40  # move rounds after the initial scan (Table 1: maximum running step 40)
    strategy: Strategy = Strategy.DIRECTIONAL_1
    d_m_cells: float = 8.0  # maximum movement step (Table 1)
    robot_radius_m: float = 0.25
    seed: int = 0
    sonar: SonarConfig = field(default_factory=SonarConfig)
    pf: PFParams = field(default_factory=PFParams)

    def __post_init__(self) -> None:
        if self.n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {self.n_agents}")
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if not (math.isfinite(self.d_m_cells) and self.d_m_cells >= 1):
            raise ValueError(f"d_m_cells must be >= 1, got {self.d_m_cells}")
        if not (math.isfinite(self.robot_radius_m) and self.robot_radius_m > 0):
            raise ValueError(f"robot_radius_m must be positive, got {self.robot_radius_m}")


@dataclass(frozen=True, slots=True, kw_only=True)
class PaperParameters:
    """Table 1's distances and gains in metres, converted once to cells at a map's resolution
    (`paper_config`), so a map explores the same at 0.05 m per cell as at 0.5 m: the defaults are
    Table 1's cell values at 0.5 m per cell (d_m = 8 cells = 4 m, association radius 8 cells = 4 m,
    η = 1/600 per cell² = 1/150 per m², λ = 1 per cell = 2 per m). η and λ act on distances, so
    they scale with the resolution too (η·T0² and λ·D stay the same in metres), which keeps the
    PF values u_j, and with them the projection's free threshold, independent of the grid."""

    d_m_m: float = 4.0
    association_radius_m: float = 4.0
    eta_per_m2: float = 1.0 / 150.0
    lam_per_m: float = 2.0

    def __post_init__(self) -> None:
        for name in ("d_m_m", "association_radius_m", "eta_per_m2", "lam_per_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")


def paper_config(
    resolution_m: float,
    *,
    paper: PaperParameters | None = None,
    association: Association = "first-order",
    **options: object,
) -> ExplorationConfig:
    """The ExplorationConfig of `paper` (metres) on a map of `resolution_m` metres per cell; the
    other ExplorationConfig fields (n_agents, steps, strategy, seed, ...) pass through."""
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"resolution must be positive, got {resolution_m}")
    paper = paper if paper is not None else PaperParameters()
    pf = PFParams(
        eta=paper.eta_per_m2 * resolution_m**2,
        lam=paper.lam_per_m * resolution_m,
        association_radius_cells=max(1.0, paper.association_radius_m / resolution_m),
        association=association,
    )
    return ExplorationConfig(d_m_cells=max(1.0, paper.d_m_m / resolution_m), pf=pf, **options)  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ScanRecord:
    agent_id: str
    pose: Pose
    ranges_m: FloatArray
    contact: bool


@dataclass(frozen=True, slots=True, kw_only=True)
class StepReport:
    step: int  # round index: 0 is the initial scan
    coverage: float
    pf_rms_error: float
    free_space_iou: float
    n_scans: int  # scans folded so far
    contacts: int  # scans of this round that reported contact


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class RoundRecord:
    """What a recorder needs to re-log a round: the PF grid after it and its scans."""

    step: int
    u: NDArray[np.float32]  # NaN where no estimate
    scans: tuple[ScanRecord, ...]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ExplorationResult:
    config: ExplorationConfig
    snapshot: PFSnapshot
    metrics: MapMetrics
    reports: tuple[StepReport, ...]
    rounds: tuple[RoundRecord, ...]
    trajectories: dict[str, list[Pose]]
    finished_by: str  # "explored" (no reachable non-visited location) or "budget"

    @property
    def move_rounds(self) -> int:
        return max(0, len(self.rounds) - 1)

    @property
    def n_scans(self) -> int:
        return self.snapshot.n_scans


@dataclass(frozen=True, slots=True)
class _Frontier:
    cost: FloatArray  # geodesic distance (cells) to the nearest frontier cell; inf if none
    traceback: Callable[[tuple[int, int]], list[tuple[int, int]]]


class ExplorationSession:
    """The host's exploration brain, pure and deterministic: fold rounds, plan moves."""

    def __init__(self, *, width_cells: int, height_cells: int, resolution_m: float, config: ExplorationConfig) -> None:
        self._config = config
        self._res = resolution_m
        self._shape = (height_cells, width_cells)
        self._map = PFMap(
            width_cells=width_cells,
            height_cells=height_cells,
            resolution_m=resolution_m,
            sonar=config.sonar,
            params=config.pf,
        )
        self._rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0xE4B1]))
        self._snapshot = self._map.snapshot()
        self._u_now = np.zeros(self._shape)
        self._u_before = np.zeros(self._shape)
        self._last_scans: dict[str, ScanRecord] = {}
        self._trajectories: dict[str, list[Pose]] = {}
        self._rounds = 0
        self._frontier: tuple[int, _Frontier | None] | None = None
        n = config.sonar.n_sensors
        self._sector_rad = 2.0 * math.pi / n
        look = config.d_m_cells + config.pf.association_radius_cells
        reach = int(math.ceil(look + 1))
        oc, orow = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1))
        keep = np.hypot(oc, orow) <= look + 1
        self._off_c, self._off_r = oc[keep].astype(np.int64), orow[keep].astype(np.int64)

    # -- state ----------------------------------------------------------------------------------

    @property
    def config(self) -> ExplorationConfig:
        return self._config

    @property
    def step(self) -> int:
        """Rounds folded so far (the initial scan round counts)."""
        return self._rounds

    @property
    def move_rounds(self) -> int:
        return max(0, self._rounds - 1)

    def snapshot(self) -> PFSnapshot:
        return self._snapshot

    def trajectories(self) -> dict[str, list[Pose]]:
        return {agent_id: list(poses) for agent_id, poses in sorted(self._trajectories.items())}

    @property
    def budget_spent(self) -> bool:
        return self._rounds > self._config.steps

    @property
    def explored(self) -> bool:
        """No reachable non-visited location is left (only meaningful after the first round)."""
        if self._rounds == 0:
            return False
        frontier = self._frontier_field()
        if frontier is None:
            return True
        return all(self._frontier_start(frontier, scan.pose) is None for scan in self._last_scans.values())

    @property
    def done(self) -> bool:
        return self.budget_spent or self.explored

    # -- folding --------------------------------------------------------------------------------

    def fold_round(self, scans: Sequence[ScanRecord]) -> None:
        """Fold one round's scans as ONE batch, in agent_id order."""
        ordered = sorted(scans, key=lambda s: s.agent_id)
        ids = [s.agent_id for s in ordered]
        if len(set(ids)) != len(ids):
            raise ValueError(f"a round holds two scans of one agent: {ids}")
        if ordered:
            positions = np.array([[s.pose.x_m, s.pose.y_m] for s in ordered])
            headings = np.array([s.pose.heading_rad for s in ordered])
            ranges = np.stack([np.asarray(s.ranges_m, dtype=np.float64) for s in ordered])
            self._map.fold(positions, headings, ranges)
        self._snapshot = self._map.snapshot()
        self._u_before = self._u_now
        self._u_now = np.nan_to_num(self._snapshot.u.astype(np.float64), nan=0.0)
        for scan in ordered:
            self._last_scans[scan.agent_id] = scan
            self._trajectories.setdefault(scan.agent_id, []).append(scan.pose)
        self._rounds += 1
        self._frontier = None

    # -- planning -------------------------------------------------------------------------------

    def next_moves(self, poses: Mapping[str, Pose]) -> dict[str, MoveOrder]:
        """Moves for the agents given (the live ones), in sorted id order."""
        known: dict[str, Pose] = {agent_id: scan.pose for agent_id, scan in self._last_scans.items()}
        known.update(poses)
        planned_targets: list[tuple[float, float]] = []
        orders: dict[str, MoveOrder] = {}
        for agent_id in sorted(poses):
            pose = poses[agent_id]
            others = [(p.x_m, p.y_m) for other, p in sorted(known.items()) if other != agent_id]
            order = self._plan_agent(agent_id, pose, others, planned_targets)
            orders[agent_id] = order
            planned_targets.append(
                (
                    pose.x_m + order.distance_m * math.cos(order.direction_rad),
                    pose.y_m + order.distance_m * math.sin(order.direction_rad),
                )
            )
        return orders

    def _plan_agent(
        self, agent_id: str, pose: Pose, others: list[tuple[float, float]], planned: list[tuple[float, float]]
    ) -> MoveOrder:
        cfg = self._config
        n = cfg.sonar.n_sensors
        res = self._res
        stay = MoveOrder(direction_rad=pose.heading_rad, distance_m=0.0)
        scan = self._last_scans.get(agent_id)
        if scan is None:
            return stay
        max_step = self._max_steps(scan, pose, others, planned)  # (n,) metres, 0 if inadmissible
        admissible = max_step >= res - 1e-9
        if not admissible.any():
            return stay
        stats = self._sector_stats(pose, scan)
        if cfg.strategy is Strategy.RANDOM:
            choices = np.flatnonzero(admissible)
            c = int(choices[self._rng.integers(choices.size)])
            d_s = float(self._rng.integers(1, int(cfg.d_m_cells) + 1)) * res
            return MoveOrder(direction_rad=self._direction(c), distance_m=min(d_s, float(max_step[c])))
        informative = admissible & (stats.gain > 0)
        if informative.any():
            # eq (14): largest Δ; ties by more non-visited cells, then lowest sector index.
            candidates = np.flatnonzero(informative)
            order = np.lexsort((candidates, -stats.gain[candidates], -np.round(stats.delta[candidates], 9)))
            c = int(candidates[order[0]])
            return MoveOrder(
                direction_rad=self._direction(c), distance_m=self._step_length(pose, c, float(max_step[c]))
            )
        target = self._frontier_waypoint(pose)
        if target is not None:
            bearing = math.atan2(target[1] - pose.y_m, target[0] - pose.x_m)
            length = math.hypot(target[0] - pose.x_m, target[1] - pose.y_m)
            diffs = np.abs([wrap_angle(bearing - self._direction(c)) for c in range(n)])
            diffs = np.where(admissible, diffs, np.inf)
            c = int(np.argmin(diffs))
            if diffs[c] <= math.pi / 4 + 1e-9:
                d_s = min(float(max_step[c]), max(res, length * math.cos(float(diffs[c]))))
                return MoveOrder(direction_rad=self._direction(c), distance_m=d_s)
        choices = np.flatnonzero(admissible)
        c = int(choices[self._rng.integers(choices.size)])
        return MoveOrder(direction_rad=self._direction(c), distance_m=float(max_step[c]))

    def _direction(self, sector: int) -> float:
        return wrap_angle(sector * self._sector_rad)

    def _sector_of(self, direction_rad: float) -> int:
        n = self._config.sonar.n_sensors
        return int(round(wrap_angle(direction_rad) / self._sector_rad)) % n

    def _sensor_for(self, heading_rad: float, sector: int) -> int:
        n = self._config.sonar.n_sensors
        return int(round(wrap_angle(sector * self._sector_rad - heading_rad) / self._sector_rad)) % n

    def _max_steps(
        self,
        scan: ScanRecord,
        pose: Pose,
        others: list[tuple[float, float]],
        planned: list[tuple[float, float]],
    ) -> FloatArray:
        """Longest admissible move per sector (m): min(d_m, D_i − r), cut by other agents."""
        cfg = self._config
        n, res, r = cfg.sonar.n_sensors, self._res, cfg.robot_radius_m
        d_m = cfg.d_m_cells * res
        ranges = np.asarray(scan.ranges_m, dtype=np.float64)
        out = np.zeros(n)
        excluded = np.zeros(n, dtype=np.bool_)
        exclusion_m = 2.0 * d_m
        for ox, oy in others:
            dx, dy = ox - pose.x_m, oy - pose.y_m
            dist = math.hypot(dx, dy)
            if dist > exclusion_m + 2 * r:
                continue
            bearing = math.atan2(dy, dx)
            half = math.pi if dist <= 2 * r else math.asin(min(1.0, 2 * r / dist))
            for c in range(n):
                if abs(wrap_angle(bearing - self._direction(c))) <= self._sector_rad / 2 + half:
                    excluded[c] = True
        if scan.contact:  # the last move in this direction hit something the sonar missed
            excluded[self._sector_of(scan.pose.heading_rad)] = True
        # Every echo is a sensed obstacle point: the disc may not sweep over one (the centre ray
        # alone would let a disc graze a corner the neighbouring sensors saw).
        echo = ranges < cfg.sonar.max_range_m * (1.0 - 1e-9)
        angles = scan.pose.heading_rad + self._sector_rad * np.arange(n)
        hit_x = scan.pose.x_m + ranges * np.cos(angles) - pose.x_m
        hit_y = scan.pose.y_m + ranges * np.sin(angles) - pose.y_m
        hit_x, hit_y = hit_x[echo], hit_y[echo]
        sweep_r = r + res / 10
        keep_off = 2 * r + res / 2
        obstacles = np.array(others + planned, dtype=np.float64).reshape(-1, 2)
        for c in range(n):
            if excluded[c]:
                continue
            free = float(ranges[self._sensor_for(scan.pose.heading_rad, c)]) - r
            length = min(d_m, free)
            ux, uy = math.cos(self._direction(c)), math.sin(self._direction(c))
            if hit_x.size:
                forward = hit_x * ux + hit_y * uy
                lateral = np.abs(hit_x * uy - hit_y * ux)
                touching = (forward > 0) & (lateral < sweep_r)
                if touching.any():
                    reach = forward[touching] - np.sqrt(sweep_r**2 - lateral[touching] ** 2)
                    length = min(length, float(reach.min()))
            if length < res:
                continue
            if obstacles.size:
                ts = np.arange(0.0, length + 1e-9, res / 4)
                px, py = pose.x_m + ts * ux, pose.y_m + ts * uy
                gap = np.hypot(px[:, None] - obstacles[None, :, 0], py[:, None] - obstacles[None, :, 1]).min(axis=1)
                near_start = np.hypot(obstacles[:, 0] - pose.x_m, obstacles[:, 1] - pose.y_m).min()
                bad = (gap < keep_off) & (gap < near_start - 1e-9)  # never worse than standing still
                if bad.any():
                    first = int(np.argmax(bad))
                    length = float(ts[first - 1]) if first > 0 else 0.0
            out[c] = length if length >= res else 0.0
        return out

    @dataclass(frozen=True, slots=True)
    class _SectorStats:
        delta: FloatArray  # eq (12) per sector
        gain: NDArray[np.int64]  # non-visited cells per sector in front of the sensed echo

    def _sector_stats(self, pose: Pose, scan: ScanRecord) -> _SectorStats:
        cfg = self._config
        n, res = cfg.sonar.n_sensors, self._res
        gx, gy = pose.x_m / res, pose.y_m / res
        col0, row0 = int(math.floor(gx)), int(math.floor(gy))
        cols, rows = col0 + self._off_c, row0 + self._off_r
        height, width = self._shape
        inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
        cols, rows = cols[inside], rows[inside]
        px, py = cols + 0.5 - gx, rows + 0.5 - gy
        dist = np.hypot(px, py)
        sector = np.round(np.arctan2(py, px) / self._sector_rad).astype(np.int64) % n
        # A sector gains what its sensor saw as open but the map has not associated yet: cells
        # within d_m + the association radius and in front of that sector's echo.
        echo_cells = np.array(
            [float(scan.ranges_m[self._sensor_for(scan.pose.heading_rad, c)]) / res for c in range(n)]
        )
        look = np.minimum(cfg.d_m_cells + cfg.pf.association_radius_cells, echo_cells)
        ahead = (dist <= look[sector]) & (dist > 0.5)
        non_visited = ~self._snapshot.associated[rows, cols]
        gain = np.bincount(sector[ahead & non_visited], minlength=n)
        near = (dist <= cfg.d_m_cells) & (dist > 0.5)
        change = (self._u_now - self._u_before)[rows, cols]
        count = np.bincount(sector[near], minlength=n).astype(np.float64)
        total = np.bincount(sector[near], weights=change[near], minlength=n)
        square = np.bincount(sector[near], weights=change[near] ** 2, minlength=n)
        with np.errstate(divide="ignore", invalid="ignore"):
            mean = np.where(count > 0, total / count, 0.0)
            var = np.where(count > 0, square / count - mean * mean, 0.0)
        delta = np.sqrt(np.maximum(var, 0.0))
        return self._SectorStats(delta=delta, gain=gain.astype(np.int64))

    def _step_length(self, pose: Pose, sector: int, max_step_m: float) -> float:
        """Eq (15) for Directional-1 (the farthest allowed location); eq (16) for Directional-2."""
        cfg, res = self._config, self._res
        if cfg.strategy is Strategy.DIRECTIONAL_1:
            return max_step_m
        ux, uy = math.cos(self._direction(sector)), math.sin(self._direction(sector))
        lengths = list(np.arange(res, max_step_m + 1e-9, res))
        if not lengths or lengths[-1] < max_step_m - 1e-9:
            lengths.append(max_step_m)
        window = cfg.d_m_cells / 2
        best, best_lambda = max_step_m, math.inf
        u, estimated = self._snapshot.u, self._snapshot.estimated
        height, width = self._shape
        reach = int(math.ceil(window))
        for length in lengths:
            cx, cy = (pose.x_m + length * ux) / res, (pose.y_m + length * uy) / res
            c0, r0 = int(math.floor(cx)), int(math.floor(cy))
            c_lo, c_hi = max(0, c0 - reach), min(width, c0 + reach + 1)
            r_lo, r_hi = max(0, r0 - reach), min(height, r0 + reach + 1)
            if c_lo >= c_hi or r_lo >= r_hi:
                continue
            cc, rr = np.meshgrid(np.arange(c_lo, c_hi), np.arange(r_lo, r_hi))
            px, py = cc + 0.5 - cx, rr + 0.5 - cy
            bearing = np.round(np.arctan2(py, px) / self._sector_rad).astype(np.int64)
            in_window = (
                np.abs(((bearing - sector + cfg.sonar.n_sensors // 2) % cfg.sonar.n_sensors) - cfg.sonar.n_sensors // 2)
                <= 1
            )
            take = (np.hypot(px, py) <= window) & in_window & estimated[rr, cc]
            if take.sum() < 2:
                continue
            lam_value = float(np.std(u[rr[take], cc[take]].astype(np.float64)))
            if lam_value < best_lambda - 1e-12 or (abs(lam_value - best_lambda) <= 1e-12 and length > best):
                best, best_lambda = float(length), lam_value
        return best

    # -- frontier (global map) ------------------------------------------------------------------

    def _navigable(self) -> NDArray[np.bool_]:
        snap = self._snapshot
        return np.asarray(snap.estimated & (snap.obstacle_evidence < self._config.pf.obstacle_share_max))

    def _frontier_field(self) -> _Frontier | None:
        if self._frontier is not None and self._frontier[0] == self._rounds:
            return self._frontier[1]
        from skimage.graph import MCP_Geometric

        nav = self._navigable()
        unseen = ~self._snapshot.associated
        padded = np.pad(unseen, 1, constant_values=False)
        touches = padded[:-2, 1:-1] | padded[2:, 1:-1] | padded[1:-1, :-2] | padded[1:-1, 2:]
        frontier = nav & touches
        result: _Frontier | None = None
        if frontier.any():
            costs = np.where(nav, 1.0, np.inf)
            mcp = MCP_Geometric(costs)
            starts = [tuple(int(v) for v in rc) for rc in np.argwhere(frontier)]
            cumulative, _ = mcp.find_costs(starts)
            result = _Frontier(cost=np.asarray(cumulative, dtype=np.float64), traceback=mcp.traceback)
        self._frontier = (self._rounds, result)
        return result

    def _frontier_start(self, frontier: _Frontier, pose: Pose) -> tuple[int, int] | None:
        """The agent's cell, or the nearest cell within 2 cells that reaches a frontier."""
        height, width = self._shape
        col, row = int(math.floor(pose.x_m / self._res)), int(math.floor(pose.y_m / self._res))
        best: tuple[float, tuple[int, int]] | None = None
        for dr in range(-2, 3):
            for dc in range(-2, 3):
                r, c = row + dr, col + dc
                if 0 <= r < height and 0 <= c < width and math.isfinite(frontier.cost[r, c]):
                    key = (math.hypot(dr, dc), (r, c))
                    if best is None or key < best:
                        best = key
        return None if best is None else best[1]

    def _frontier_waypoint(self, pose: Pose) -> tuple[float, float] | None:
        """A point up to d_m ahead on the geodesic to the nearest frontier, in line of sight."""
        frontier = self._frontier_field()
        if frontier is None:
            return None
        start = self._frontier_start(frontier, pose)
        if start is None:
            return None
        path = frontier.traceback(start)[::-1]  # agent → frontier
        res, d_m = self._res, self._config.d_m_cells
        nav = self._navigable()
        gx, gy = pose.x_m / res, pose.y_m / res
        best: tuple[float, float] | None = None
        for r, c in path[1:]:
            if math.hypot(c + 0.5 - gx, r + 0.5 - gy) > d_m:
                break
            ts = np.linspace(0.0, 1.0, 16)
            xs = gx + ts * (c + 0.5 - gx)
            ys = gy + ts * (r + 0.5 - gy)
            if nav[np.floor(ys).astype(np.int64), np.floor(xs).astype(np.int64)][1:].all():
                best = ((c + 0.5) * res, (r + 0.5) * res)
        if best is None and len(path) > 1:
            r, c = path[1]
            best = ((c + 0.5) * res, (r + 0.5) * res)
        return best


# ---------------------------------------------------------------------------------------------
# In-process loop


def agent_ids(n_agents: int) -> list[str]:
    return [f"r{i + 1}" for i in range(n_agents)]


def run_exploration(
    workspace: Workspace, config: ExplorationConfig, *, on_step: Callable[[StepReport], None] | None = None
) -> ExplorationResult:
    """The whole exploration in one process: round 0 scans at the start poses, then
    next_moves → move → scan → fold_round until done. Deterministic in config.seed."""
    poses = start_poses(workspace, n_agents=config.n_agents, seed=config.seed, radius_m=config.robot_radius_m)
    ids = agent_ids(config.n_agents)
    robots = {
        agent_id: SimRobot(
            workspace=workspace,
            pose=pose,
            sonar=config.sonar,
            radius_m=config.robot_radius_m,
            seed=robot_seed(config.seed, index),
        )
        for index, (agent_id, pose) in enumerate(zip(ids, poses, strict=True))
    }
    session = ExplorationSession(
        width_cells=workspace.width_cells,
        height_cells=workspace.height_cells,
        resolution_m=workspace.resolution_m,
        config=config,
    )
    reports: list[StepReport] = []
    rounds: list[RoundRecord] = []

    def fold(scans: list[ScanRecord]) -> None:
        session.fold_round(scans)
        snapshot = session.snapshot()
        metrics = evaluate_map(snapshot, workspace, config.sonar, config.pf)
        report = StepReport(
            step=session.step - 1,
            coverage=metrics.coverage,
            pf_rms_error=metrics.pf_rms_error,
            free_space_iou=metrics.free_space_iou,
            n_scans=snapshot.n_scans,
            contacts=sum(1 for s in scans if s.contact),
        )
        reports.append(report)
        rounds.append(RoundRecord(step=report.step, u=snapshot.u, scans=tuple(scans)))
        if on_step is not None:
            on_step(report)

    fold([ScanRecord(agent_id=i, pose=robots[i].pose, ranges_m=robots[i].scan(), contact=False) for i in ids])
    while not session.done:
        orders = session.next_moves({agent_id: robots[agent_id].pose for agent_id in ids})
        scans = []
        for agent_id in ids:
            outcome = robots[agent_id].move(orders[agent_id])
            scans.append(
                ScanRecord(
                    agent_id=agent_id,
                    pose=outcome.pose,
                    ranges_m=robots[agent_id].scan(),
                    contact=outcome.contact,
                )
            )
        fold(scans)
    snapshot = session.snapshot()
    return ExplorationResult(
        config=config,
        snapshot=snapshot,
        metrics=evaluate_map(snapshot, workspace, config.sonar, config.pf),
        reports=tuple(reports),
        rounds=tuple(rounds),
        trajectories=session.trajectories(),
        finished_by="budget" if session.budget_spent else "explored",
    )
