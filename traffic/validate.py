"""An independent check of multi-agent solutions (DESIGN §3.7); shares no code with the planner.

Three kinds of conflict are looked for:
- **overlap**: two agents' windows on one segment (or on two segments declared conflicting, e.g.
  parts of one junction zone) closer than the headway: [a, b) and [c, d) with a < d + h, c < b + h;
- **swap**: two agents exchanging two segments at the same instant (agent A leaves u for v at t
  while B leaves v for u at t), which half-open windows alone would let through;
- **separation**: on the timed trajectories (piecewise linear between samples, each agent held at
  its last point afterwards), two agents closer than the sum of their radii at some time. The
  distance between two linear motions is a quadratic in time, so its minimum over every piece is
  found exactly, not by sampling.

Grid solutions (one cell per time step, parked at the last cell) have their own check,
`validate_grid_paths`: vertex and swap conflicts plus moves that are not a wait or a 4-neighbour
step onto a free cell.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.execution import MAX_SEPARATION_SAMPLES, near_pairs
from corridor.traffic.occupancy import Reservation, SegmentId

ConflictKind = Literal["overlap", "swap", "separation", "move"]
TIME_EPS_S = 1e-6


@dataclass(frozen=True, slots=True, kw_only=True)
class Conflict:
    kind: ConflictKind
    agent_a: str
    agent_b: str
    t_s: float
    segment_id: SegmentId | None = None
    other_segment_id: SegmentId | None = None
    distance_m: float = math.nan
    detail: str = ""


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Trajectory:
    """Timed positions: `t_s` (K,) increasing, `xy_m` (K, 2); linear in between. The agent waits
    at its first point before t_s[0] unless `waiting_before` is False (then it is not there yet),
    and stays at its last point after t_s[-1] unless `parked` is False (then it is gone)."""

    t_s: NDArray[np.float64]
    xy_m: NDArray[np.float64]
    parked: bool = True
    waiting_before: bool = True

    @property
    def until_s(self) -> float:
        return math.inf if self.parked else float(self.t_s[-1])

    @property
    def since_s(self) -> float:
        return -math.inf if self.waiting_before else float(self.t_s[0])

    def __post_init__(self) -> None:
        if self.t_s.ndim != 1 or self.xy_m.shape != (len(self.t_s), 2) or len(self.t_s) == 0:
            raise ValueError("a trajectory needs t_s of shape (K,) and xy_m of shape (K, 2), K >= 1")
        if (np.diff(self.t_s) < 0).any():
            raise ValueError("trajectory times must not decrease")

    def at(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.interp(t_s, self.t_s, self.xy_m[:, 0])
        y = np.interp(t_s, self.t_s, self.xy_m[:, 1])
        return np.stack([x, y], axis=1)


def validate(
    windows: Iterable[Reservation],
    *,
    headway_s: float = 0.0,
    conflicting: Callable[[SegmentId], Iterable[SegmentId]] | None = None,
    trajectories: Mapping[str, Trajectory] | None = None,
    radii_m: Mapping[str, float] | None = None,
) -> list[Conflict]:
    """Every overlap, swap and (with trajectories and radii) separation conflict."""
    rows = list(windows)
    found = _overlaps(rows, headway_s, conflicting)
    found += _swaps(rows)
    if trajectories is not None:
        if radii_m is None:
            raise ValueError("separation needs radii_m for every agent with a trajectory")
        found += _separations(trajectories, radii_m)
    return found


def _overlaps(
    rows: list[Reservation], headway_s: float, conflicting: Callable[[SegmentId], Iterable[SegmentId]] | None
) -> list[Conflict]:
    by_segment: dict[SegmentId, list[Reservation]] = defaultdict(list)
    for r in rows:
        by_segment[r.segment_id].append(r)
    found: list[Conflict] = []
    for segment_id, group in by_segment.items():
        group.sort(key=lambda r: r.t_in_s)
        active: list[Reservation] = []
        for r in group:
            active = [a for a in active if a.t_out_s + headway_s > r.t_in_s]
            for a in active:
                if a.agent_id != r.agent_id:
                    found.append(_overlap(a, r, segment_id, segment_id))
            active.append(r)
    if conflicting is not None:
        seen: set[tuple[SegmentId, SegmentId]] = set()
        for segment_id in by_segment:
            for other in conflicting(segment_id):
                if other == segment_id or other not in by_segment or (other, segment_id) in seen:
                    continue
                seen.add((segment_id, other))
                for a in by_segment[segment_id]:
                    for b in by_segment[other]:
                        if (
                            a.agent_id != b.agent_id
                            and a.t_in_s < b.t_out_s + headway_s
                            and b.t_in_s < a.t_out_s + headway_s
                        ):
                            found.append(_overlap(a, b, segment_id, other))
    return found


def _overlap(a: Reservation, b: Reservation, segment_a: SegmentId, segment_b: SegmentId) -> Conflict:
    return Conflict(
        kind="overlap",
        agent_a=a.agent_id,
        agent_b=b.agent_id,
        t_s=max(a.t_in_s, b.t_in_s),
        segment_id=segment_a,
        other_segment_id=segment_b,
        detail=f"[{a.t_in_s:g}, {a.t_out_s:g}) and [{b.t_in_s:g}, {b.t_out_s:g})",
    )


def _swaps(rows: list[Reservation]) -> list[Conflict]:
    by_agent: dict[str, list[Reservation]] = defaultdict(list)
    for r in rows:
        by_agent[r.agent_id].append(r)
    moves: dict[tuple[SegmentId, SegmentId, int], list[str]] = defaultdict(list)
    for agent_id, group in by_agent.items():
        group.sort(key=lambda r: r.t_in_s)
        for first, second in zip(group, group[1:], strict=False):
            if abs(first.t_out_s - second.t_in_s) <= TIME_EPS_S and first.segment_id != second.segment_id:
                moves[(first.segment_id, second.segment_id, round(second.t_in_s / TIME_EPS_S))].append(agent_id)
    found: list[Conflict] = []
    for (u, v, tick), agents in moves.items():
        for b in moves.get((v, u, tick), ()):
            for a in agents:
                if a != b and (str(u), a) < (str(v), b):
                    found.append(
                        Conflict(
                            kind="swap",
                            agent_a=a,
                            agent_b=b,
                            t_s=tick * TIME_EPS_S,
                            segment_id=u,
                            other_segment_id=v,
                        )
                    )
    return found


def _separations(trajectories: Mapping[str, Trajectory], radii_m: Mapping[str, float]) -> list[Conflict]:
    ids = sorted(trajectories)
    missing = [agent for agent in ids if agent not in radii_m]
    if missing:
        raise ValueError(f"no radius for agents {missing}")
    near = _near_pairs(ids, trajectories, radii_m)
    if near is not None:  # a large fleet: only pairs that came near at a sample (exact below)
        pairs = ((ids[i], ids[j]) for i, j in sorted(near))
        approaches = (
            _closest_approach(a, trajectories[a], b, trajectories[b], radii_m[a] + radii_m[b]) for a, b in pairs
        )
        return [c for c in approaches if c is not None]
    boxes = {
        agent: (
            trajectories[agent].xy_m.min(axis=0) - radii_m[agent],
            trajectories[agent].xy_m.max(axis=0) + radii_m[agent],
        )
        for agent in ids
    }
    found: list[Conflict] = []
    for i, a in enumerate(ids):
        lo_a, hi_a = boxes[a]
        for b in ids[i + 1 :]:
            lo_b, hi_b = boxes[b]
            if (hi_a < lo_b).any() or (hi_b < lo_a).any():
                continue
            conflict = _closest_approach(a, trajectories[a], b, trajectories[b], radii_m[a] + radii_m[b])
            if conflict is not None:
                found.append(conflict)
    return found


PRUNE_ABOVE = 24  # agents: above this many, separation pairs are found by sampling first (`_near_pairs`)
PRUNE_SAMPLE_S = 0.1  # the sampling step ...
PRUNE_MAX_PAD_M = 1.0  # ... and the most two bodies may close in between samples for it to be used


def _near_pairs(
    ids: Sequence[str], trajectories: Mapping[str, Trajectory], radii_m: Mapping[str, float]
) -> set[tuple[int, int]] | None:
    """The pairs (indices into `ids`) that may come nearer than their summed radii, or None: test
    every pair (a small fleet, or motion too fast for the sampling to bound).

    Every trajectory is sampled on one clock (step `PRUNE_SAMPLE_S`, held where it is parked or
    waiting); between two samples an agent moves at most v·step, v its fastest piece, so two bodies
    that overlap at some instant were nearer than their radii plus 2·v_max·step at the sample before.
    Those pairs, found by spatial hashing (`near_pairs`), get the exact test: a fleet of 300 over
    three minutes tests a few hundred pairs instead of 45,000."""
    if len(ids) <= PRUNE_ABOVE:
        return None
    v_max = 0.0
    for agent in ids:
        tr = trajectories[agent]
        if len(tr.t_s) < 2:
            continue
        dt = np.diff(tr.t_s)
        step = np.hypot(*np.diff(tr.xy_m, axis=0).T)
        if ((dt <= 0) & (step > 0)).any():
            return None  # a jump in no time: no speed bounds it
        moving = dt > 0
        if moving.any():
            v_max = max(v_max, float((step[moving] / dt[moving]).max()))
    t_lo = min(float(trajectories[a].t_s[0]) for a in ids)
    t_hi = max(float(trajectories[a].t_s[-1]) for a in ids)
    dt_s = max(PRUNE_SAMPLE_S, (t_hi - t_lo) / MAX_SEPARATION_SAMPLES)
    pad_m = 2.0 * v_max * dt_s + 1e-6
    if pad_m > PRUNE_MAX_PAD_M:
        return None
    clock = np.arange(t_lo, t_hi + dt_s, dt_s)
    xs = np.full((len(ids), clock.size), np.nan)
    ys = np.full((len(ids), clock.size), np.nan)
    for row, agent in enumerate(ids):
        tr = trajectories[agent]
        inside = (clock >= tr.since_s) & (clock <= tr.until_s)
        xs[row, inside] = np.interp(clock[inside], tr.t_s, tr.xy_m[:, 0])
        ys[row, inside] = np.interp(clock[inside], tr.t_s, tr.xy_m[:, 1])
    radius = np.array([radii_m[a] for a in ids], dtype=np.float64)
    return near_pairs(xs, ys, radius, pad_m)


def _closest_approach(a: str, ta: Trajectory, b: str, tb: Trajectory, limit_m: float) -> Conflict | None:
    """The time of least distance between two piecewise-linear motions, if it is below `limit_m`."""
    times = np.union1d(ta.t_s, tb.t_s)
    until = min(ta.until_s, tb.until_s)
    since = max(ta.since_s, tb.since_s)
    if since > until:
        return None
    times = times[(times >= since) & (times <= until)]
    if len(times) == 0:
        return None
    d = ta.at(times) - tb.at(times)  # relative position at every knot, linear in between
    if len(times) == 1:
        gap_m = float(np.hypot(d[0, 0], d[0, 1]))
        return _separation(a, b, float(times[0]), gap_m) if gap_m < limit_m else None
    d0, d1 = d[:-1], d[1:]
    delta = d1 - d0
    denominator = (delta**2).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(denominator > 0, -(d0 * delta).sum(axis=1) / denominator, 0.0)
    s = np.clip(s, 0.0, 1.0)
    closest = d0 + s[:, None] * delta
    distance = np.hypot(closest[:, 0], closest[:, 1])
    k = int(np.argmin(distance))
    if distance[k] >= limit_m:
        return None
    t = float(times[k] + s[k] * (times[k + 1] - times[k]))
    return _separation(a, b, t, float(distance[k]))


def _separation(a: str, b: str, t_s: float, distance_m: float) -> Conflict:
    return Conflict(kind="separation", agent_a=a, agent_b=b, t_s=t_s, distance_m=distance_m)


# ---------------------------------------------------------------------------------------------
# Grid solutions


def validate_grid_paths(
    paths: Sequence[NDArray[np.integer[Any]]],
    *,
    blocked: NDArray[np.bool_] | None = None,
    max_reports: int = 100,
) -> list[Conflict]:
    """Vertex, swap and bad-move conflicts of grid paths: paths[i] is (T_i + 1, 2) of (x, y), one
    row per step; agent i stays at its last cell afterwards. `blocked[y, x]` (row 0 on top) adds
    the check that every cell is free. At most `max_reports` conflicts are listed."""
    found: list[Conflict] = []
    if not paths:
        return found
    lengths = [len(p) for p in paths]
    if min(lengths) == 0:
        raise ValueError("every path needs at least its start position")
    horizon = max(lengths)
    width = int(max(int(np.max(p[:, 0])) for p in paths)) + 2
    flat = np.empty((len(paths), horizon), dtype=np.int64)
    for i, p in enumerate(paths):
        cells = p[:, 1].astype(np.int64) * width + p[:, 0].astype(np.int64)
        flat[i, : len(p)] = cells
        flat[i, len(p) :] = cells[-1]
    for i, p in enumerate(paths):
        step = np.abs(np.diff(p.astype(np.int64), axis=0)).sum(axis=1)
        for t in np.flatnonzero(step > 1)[:max_reports]:
            found.append(Conflict(kind="move", agent_a=str(i), agent_b=str(i), t_s=float(t + 1), detail="jump"))
        if blocked is not None:
            xs, ys = p[:, 0], p[:, 1]
            outside = (xs < 0) | (ys < 0) | (xs >= blocked.shape[1]) | (ys >= blocked.shape[0])
            bad = outside.copy()
            bad[~outside] = blocked[ys[~outside], xs[~outside]]
            for t in np.flatnonzero(bad)[:max_reports]:
                found.append(Conflict(kind="move", agent_a=str(i), agent_b=str(i), t_s=float(t), detail="blocked"))
    # Vertex conflicts: equal cells in one column of `flat`.
    order = np.argsort(flat, axis=0, kind="stable")
    ranked = np.take_along_axis(flat, order, axis=0)
    same = ranked[1:] == ranked[:-1]
    for k, t in zip(*np.nonzero(same), strict=True):
        if len(found) >= max_reports:
            return found
        a, b = int(order[k, t]), int(order[k + 1, t])
        y, x = divmod(int(flat[a, t]), width)
        found.append(
            Conflict(kind="overlap", agent_a=str(a), agent_b=str(b), t_s=float(t), detail=f"vertex at ({x}, {y})")
        )
    # Swap conflicts: a move u -> v at step t while another agent moves v -> u.
    u, v = flat[:, :-1], flat[:, 1:]
    moving = u != v
    agents, steps = np.nonzero(moving)
    n_keys = int(flat.max()) + 1
    um, vm = u[moving], v[moving]
    forward = (steps * n_keys + um) * n_keys + vm
    backward = (steps * n_keys + vm) * n_keys + um
    hit = np.isin(forward, backward)
    index_of = {int(key): int(k) for k, key in enumerate(forward)}
    for k in np.flatnonzero(hit):
        other = index_of[int(backward[k])]
        a, b = int(agents[k]), int(agents[other])
        if a < b and len(found) < max_reports:
            y0, x0 = divmod(int(um[k]), width)
            y1, x1 = divmod(int(vm[k]), width)
            found.append(
                Conflict(
                    kind="swap",
                    agent_a=str(a),
                    agent_b=str(b),
                    t_s=float(steps[k] + 1),
                    detail=f"swap ({x0}, {y0}) <-> ({x1}, {y1})",
                )  # fmt: skip
            )
    return found
