"""Execution monitoring, pure (DESIGN §3.8): how late an agent is on its reserved trajectory, and
how close agents came to each other on what they actually did.

Lateness: a plan is a polyline with times (t_k, p_k). An agent reporting position p at mission time
t is projected on the nearest piece of the plan at or after its previous match (monotone, so a
route that passes a place twice is not confused); if that point is scheduled at time τ
(interpolated along the piece), the agent is t − τ late. Positive lateness beyond the slack triggers a re-plan.

Separation: every agent's reported states form a track (t, x, y). Tracks are resampled on a
common clock (linear interpolation, each track only inside its own time span) and the smallest
pairwise distance minus the sum of the two radii is the separation margin: negative means two
bodies overlapped.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
MAX_SEPARATION_SAMPLES = 100_000  # clock points of min_separation (28 h of mission time at 1 s)
PAIRWISE_UP_TO = 24  # agents: min_separation compares every pair; above, nearby ones (`near_pairs_minimum`)
NEAR_M = 1.0  # ... within this gap of each other at a sample (farther pairs only when none is that near)


@dataclass(frozen=True, slots=True, kw_only=True)
class Lateness:
    lateness_s: float
    index: int  # index of the matched plan sample
    distance_m: float  # distance from the reported position to the matched plan point


def match_on_plan(
    times_s: FloatArray,
    points_m: FloatArray,
    position_m: tuple[float, float],
    now_s: float,
    *,
    from_index: int = 0,
    window: int = 400,
) -> Lateness:
    """Lateness of an agent at `position_m` at mission time `now_s` (see module docstring).

    The position is projected on the plan's pieces (sample i to i+1) in [from_index, from_index +
    window): matches never go backwards. On a piece the scheduled time is interpolated; on a piece
    of zero length (waiting) it is `now_s` clamped to the wait, so an agent waiting on time is not
    late. Among equally near pieces, the latest one not scheduled after now wins.
    """
    n = len(times_s)
    start = min(max(from_index, 0), n - 1)
    stop = min(start + window, n)
    if stop - start < 2:
        dist = float(math.hypot(points_m[start, 0] - position_m[0], points_m[start, 1] - position_m[1]))
        return Lateness(lateness_s=float(now_s - times_s[start]), index=start, distance_m=dist)
    t_a = times_s[start : stop - 1]
    t_b = times_s[start + 1 : stop]
    dist, frac, moving = _project(points_m[start:stop], np.array(position_m, dtype=np.float64))
    scheduled = np.where(moving, t_a + frac * (t_b - t_a), np.clip(now_s, t_a, t_b))
    best = float(dist.min())
    candidates = np.flatnonzero(dist <= best + 1e-6)
    on_time = candidates[scheduled[candidates] <= now_s + 1e-9]
    pick = int(on_time[-1] if on_time.size else candidates[0])
    return Lateness(lateness_s=float(now_s - scheduled[pick]), index=start + pick, distance_m=float(dist[pick]))


@dataclass(frozen=True, slots=True, kw_only=True)
class Separation:
    margin_m: float  # min over time and pairs of distance − (r_a + r_b); +inf with < 2 tracks
    agents: tuple[str, str] | None
    t_s: float


def min_separation(
    tracks: Mapping[str, tuple[FloatArray, FloatArray, FloatArray]],
    radii_m: Mapping[str, float],
    *,
    dt_s: float = 0.05,
) -> Separation:
    """Smallest distance minus summed radii between any two tracks over their common times."""
    ids = sorted(agent_id for agent_id, (t, _, _) in tracks.items() if len(t) >= 1)
    if len(ids) < 2:
        return Separation(margin_m=math.inf, agents=None, t_s=math.nan)
    t_lo = min(float(tracks[a][0][0]) for a in ids)
    t_hi = max(float(tracks[a][0][-1]) for a in ids)
    # Bounded memory (issue 10): at most MAX_SEPARATION_SAMPLES clock points, whatever the span of
    # the tracks (one report at sim time 1e9 s asked for 149 GiB); past that the step grows.
    dt_s = max(dt_s, (t_hi - t_lo) / MAX_SEPARATION_SAMPLES)
    clock = np.arange(t_lo, t_hi + dt_s, dt_s)
    xs = np.full((len(ids), clock.size), np.nan)
    ys = np.full((len(ids), clock.size), np.nan)
    for row, agent_id in enumerate(ids):
        t, x, y = tracks[agent_id]
        inside = (clock >= t[0]) & (clock <= t[-1])
        xs[row, inside] = np.interp(clock[inside], t, x)
        ys[row, inside] = np.interp(clock[inside], t, y)
    radius = np.array([radii_m[a] for a in ids], dtype=np.float64)
    if len(ids) > PAIRWISE_UP_TO:
        cell_m = 2.0 * float(radius.max()) + NEAR_M
        margin, i, j, k = near_pairs_minimum(xs, ys, radius, cell_m)
        if margin <= NEAR_M:  # every pair farther than NEAR_M apart at each sample has a larger margin
            return Separation(margin_m=margin, agents=(ids[i], ids[j]), t_s=float(clock[k]))
    best = Separation(margin_m=math.inf, agents=None, t_s=math.nan)
    for i in range(len(ids)):
        for j in range(i + 1, len(ids)):
            gap = np.hypot(xs[i] - xs[j], ys[i] - ys[j]) - (radii_m[ids[i]] + radii_m[ids[j]])
            if np.all(np.isnan(gap)):
                continue
            k = int(np.nanargmin(gap))
            if gap[k] < best.margin_m:
                best = Separation(margin_m=float(gap[k]), agents=(ids[i], ids[j]), t_s=float(clock[k]))
    return best


def _near_chunks(
    xs: FloatArray, ys: FloatArray, radius_m: FloatArray, cell_m: float
) -> Iterator[tuple[NDArray[np.int64], NDArray[np.int64], FloatArray, NDArray[np.int64]]]:
    """(row a, row b, gap, sample) of every two positions nearer than `cell_m` at one sample, in
    chunks (see `near_pairs_minimum`); a pair appears once per sample, never with itself."""
    rows, cols = np.nonzero(~np.isnan(xs))
    if rows.size < 2:
        return
    x, y = xs[rows, cols], ys[rows, cols]
    cx = np.floor((x - x.min()) / cell_m).astype(np.int64)
    cy = np.floor((y - y.min()) / cell_m).astype(np.int64) + 1  # room for the neighbour below
    height = int(cy.max()) + 2
    width = int(cx.max()) + 2
    key = (cols.astype(np.int64) * width + cx) * height + cy
    order = np.argsort(key, kind="stable")  # everything in key order: the look-ups below are sorted too
    key, rows, cols, x, y = key[order], rows[order], cols[order], x[order], y[order]
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1), (1, -1)):
        target = key + (dx * height + dy)
        lo = np.searchsorted(key, target, side="left")
        counts = np.searchsorted(key, target, side="right") - lo
        total = int(counts.sum())
        if not total:
            continue
        src = np.repeat(np.arange(key.size), counts)
        dst = np.repeat(lo, counts) + (np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts))
        a, b = rows[src], rows[dst]
        keep = a < b if (dx, dy) == (0, 0) else a != b
        if not keep.any():
            continue
        src, dst, a, b = src[keep], dst[keep], a[keep], b[keep]
        gap = np.hypot(x[src] - x[dst], y[src] - y[dst]) - radius_m[a] - radius_m[b]
        yield np.minimum(a, b), np.maximum(a, b), gap, cols[src]


def near_pairs_minimum(
    xs: FloatArray, ys: FloatArray, radius_m: FloatArray, cell_m: float
) -> tuple[float, int, int, int]:
    """The least distance minus summed radii between two rows of `xs, ys` (agents × clock samples,
    NaN where an agent has no position) at one sample, among the pairs nearer than `cell_m` there:
    (margin, row a, row b, sample), or (+inf, -1, -1, -1) when no two are that near.

    Spatial hashing instead of every pair: each (agent, sample) falls in a square cell of side
    `cell_m`; two positions nearer than that lie in the same or adjacent cells at the same sample,
    so each position is compared with those in its own cell and four of its neighbours (the other
    four are the neighbours' turn). Sorting the cell keys once makes it a few vector operations."""
    best = (math.inf, -1, -1, -1)
    for a, b, gap, sample in _near_chunks(xs, ys, radius_m, cell_m):
        n = int(np.argmin(gap))
        if gap[n] < best[0]:
            best = (float(gap[n]), int(a[n]), int(b[n]), int(sample[n]))
    return best


def near_pairs(xs: FloatArray, ys: FloatArray, radius_m: FloatArray, gap_m: float) -> set[tuple[int, int]]:
    """The pairs of rows (a < b) whose distance minus summed radii is below `gap_m` at some common
    sample (found as in `near_pairs_minimum`)."""
    n = xs.shape[0]
    near = np.zeros((n, n), dtype=np.bool_)  # marks, not a sort of every (pair, sample)
    for a, b, gap, _ in _near_chunks(xs, ys, radius_m, 2.0 * float(radius_m.max()) + gap_m):
        close = gap < gap_m
        near[a[close], b[close]] = True
    return {(int(a), int(b)) for a, b in np.argwhere(near)}


def executed_motion(
    t_s: FloatArray,
    xy_m: FloatArray,
    plan_t_s: FloatArray,
    plan_ids: Sequence[str],
    plans: Mapping[str, tuple[FloatArray, FloatArray]],
) -> tuple[FloatArray, FloatArray]:
    """An agent's executed motion from its state reports (t, xy), each matched to time `plan_t_s`
    of the plan `plan_ids` it was executing (NaN: not matched by the caller; matched here when the
    report lies on its plan's path, within `ON_PLAN_M`, as a parked robot at its plan's end does).

    Between two reports the agent followed its plan, so the plan's own samples are inserted in
    between: at a report every 2 s of mission time the motion around a corner is the plan's corner,
    not a chord across it (and a gap of several seconds in the reports, a best-effort stream under
    load, is not a straight line through the neighbours' cells). Three cases:

    - both reports on one plan, the second short of its end: the samples between the two matched
      times, mapped linearly onto the reports' times, shifted by the reports' deviation from the plan;
    - the second at the plan's end (parked): the agent went on as late as it was at the first report
      and then stood at the end (a robot gets later only by standing still);
    - the second on a new plan whose path passes where the first report stood (a plan from rest at
      the old plan's end, or a re-plan that keeps the way driven): the agent stood there, then
      followed the new plan as late as the second report says (parked at the new plan's end, it
      says nothing: as late as it must have been to stand where the first report stood, no later).

    Otherwise (a plan not known, a report off its plan) the motion between is the straight line.
    Every report is kept as it was; times are strictly increasing."""
    taus = _matched(t_s, xy_m, plan_t_s, plan_ids, plans)
    out_t: list[float] = []
    out_p: list[tuple[float, float]] = []
    n = len(t_s)
    for i in range(n):
        out_t.append(float(t_s[i]))
        out_p.append((float(xy_m[i, 0]), float(xy_m[i, 1])))
        if i + 1 >= n:
            continue
        t0, t1 = float(t_s[i]), float(t_s[i + 1])
        for t, p in _between(t0, xy_m[i], taus[i], plan_ids[i], t1, xy_m[i + 1], taus[i + 1], plan_ids[i + 1], plans):
            if out_t[-1] < t < t1:
                out_t.append(float(t))
                out_p.append((float(p[0]), float(p[1])))
    return np.asarray(out_t, dtype=np.float64), np.asarray(out_p, dtype=np.float64).reshape(-1, 2)


def _matched(
    t_s: FloatArray,
    xy_m: FloatArray,
    plan_t_s: FloatArray,
    plan_ids: Sequence[str],
    plans: Mapping[str, tuple[FloatArray, FloatArray]],
) -> FloatArray:
    """`plan_t_s` with the caller's gaps filled: a report on a known plan, on its path (within
    `ON_PLAN_M`), gets the time of that point (monotone along each run of reports on one plan)."""
    taus = np.array(plan_t_s, dtype=np.float64, copy=True)
    # never ahead of the plan: a report matched after its own time is a robot waiting at the head
    # of a plan that has not begun (plan times are clamped at the ends), on the plan at its own time
    early = np.isfinite(taus) & (taus > t_s)
    taus[early] = t_s[early]
    index, current = 0, ""
    for i, plan_id in enumerate(plan_ids):
        if plan_id != current:
            index, current = 0, plan_id
        if plan_id not in plans:
            continue
        times, points = plans[plan_id]
        if math.isfinite(taus[i]):
            continue
        if t_s[i] <= times[0] and xy_m[i, 0] == points[0, 0] and xy_m[i, 1] == points[0, 1]:
            taus[i] = t_s[i]  # waiting at the head of a plan that has not begun
            continue
        if i and plan_ids[i - 1] == plan_id and xy_m[i, 0] == xy_m[i - 1, 0] and xy_m[i, 1] == xy_m[i - 1, 1]:
            taus[i] = taus[i - 1]  # standing where it stood (parked: thousands of reports): the same point
            continue
        match = match_on_plan(times, points, (float(xy_m[i, 0]), float(xy_m[i, 1])), float(t_s[i]),
                              from_index=index, window=len(times))  # fmt: skip
        if match.distance_m <= ON_PLAN_M:
            index = match.index
            taus[i] = float(t_s[i]) - match.lateness_s
    return taus


def _between(
    t0: float,
    p0: FloatArray,
    tau0: float,
    plan0: str,
    t1: float,
    p1: FloatArray,
    tau1: float,
    plan1: str,
    plans: Mapping[str, tuple[FloatArray, FloatArray]],
) -> list[tuple[float, FloatArray]]:
    """The motion strictly between two reports (see `executed_motion`); [] for the straight line."""
    if plan1 not in plans or not math.isfinite(tau1):
        return []
    times, points = plans[plan1]
    if plan0 == plan1:
        if not (math.isfinite(tau0) and tau1 > tau0):
            return []
        end_s = float(times[-1])
        late_s = t0 - tau0
        if tau1 >= end_s - 1e-9 and end_s + late_s <= t1:  # parked: on as late as it was, then stood
            inside = (times > tau0) & (times <= end_s)
            return [(float(tau + late_s), p) for tau, p in zip(times[inside], points[inside], strict=True)]
        inside = (times > tau0) & (times < tau1)
        if not inside.any():
            return []
        tau = times[inside]
        dev0 = p0 - _at(times, points, tau0)
        dev1 = p1 - _at(times, points, tau1)
        share = (tau - tau0) / (tau1 - tau0)
        t_new = t0 + share * (t1 - t0)
        p_new = points[inside] + dev0 + share[:, None] * (dev1 - dev0)
        return list(zip((float(t) for t in t_new), p_new, strict=True))
    # a new plan: where on it the first report stood (its latest such point not after tau1)
    joined = _latest_on_path(times, points, p0, tau1)
    if joined is None:
        return []
    end_s = float(times[-1])
    late_s, inside = t1 - tau1, (times > joined) & (times < tau1)
    if tau1 >= end_s - 1e-9:  # parked at its end already: as late as it must have been, no later
        late_s = max(0.0, t0 - joined)
        if end_s + late_s > t1:
            late_s = t1 - tau1
        inside = (times > joined) & (times <= end_s)
    found: list[tuple[float, FloatArray]] = []
    if t0 < joined + late_s < t1:
        found.append((joined + late_s, p0))  # stood where it was until the new plan took it on
    found += [(float(tau + late_s), p) for tau, p in zip(times[inside], points[inside], strict=True)]
    return found


def _project(points: FloatArray, p: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """`p` projected on each piece (sample k to k+1) of a polyline: (distance, fraction along the
    piece, whether the piece has length; a piece of zero length is a wait: fraction 0)."""
    a = points[:-1]
    d = points[1:] - a
    length2 = (d * d).sum(axis=1)
    moving = length2 > 1e-12
    frac = np.zeros(len(d))
    frac[moving] = np.clip(((p - a[moving]) * d[moving]).sum(axis=1) / length2[moving], 0.0, 1.0)
    nearest = a + frac[:, None] * d
    return np.hypot(nearest[:, 0] - p[0], nearest[:, 1] - p[1]), frac, moving


def _latest_on_path(times: FloatArray, points: FloatArray, p: FloatArray, until_s: float) -> float | None:
    """The latest plan time ≤ `until_s` at which the plan passes within `ON_PLAN_M` of `p`."""
    if len(times) == 1:
        near = math.hypot(points[0, 0] - p[0], points[0, 1] - p[1]) <= ON_PLAN_M
        return float(times[0]) if near and times[0] <= until_s else None
    ta, tb = times[:-1], times[1:]
    dist, frac, moving = _project(points, p)
    # on a waiting piece (zero length) the robot may join at any time of the wait: its end
    scheduled = np.where(moving, ta + frac * (tb - ta), tb)
    scheduled = np.minimum(scheduled, np.where(ta <= until_s, until_s, -math.inf))
    ok = (dist <= ON_PLAN_M) & (ta <= until_s)
    if not ok.any():
        return None
    return float(scheduled[ok].max())


def _at(times: FloatArray, points: FloatArray, t: float) -> FloatArray:
    return np.array([np.interp(t, times, points[:, 0]), np.interp(t, times, points[:, 1])])


ON_PLAN_M = 0.05  # a robot this close to a new plan's path is on it (it goes on from there)
JOIN_M = 0.25  # the longest step a robot takes to join a plan that just reached it (else it stops)


def start_offset_s(
    times_s: FloatArray, points_m: FloatArray, here_m: tuple[float, float], now_s: float, motion_start_s: float
) -> float | None:
    """How late a robot is on a plan that just reached it at mission time `now_s`, standing at
    `here_m` (where it is at this instant); it then follows the plan at `t − offset`. None: it
    cannot follow this plan from where it is, and stops there.

    A robot cannot jump to where a plan already is. If it stands on the plan's path, or within
    `JOIN_M` of it (a re-plan that keeps the way driven so far, or one that starts where the
    robot stood), it goes on from the nearest point there, late by however far behind that
    point's time it is, never ahead. Off the path, a plan that arrives before its motion begins
    is on time; one that arrives later is followed from where its motion begins, late by the
    delay. Either way, the step from where the robot is to where the plan then has it must be
    short (`JOIN_M`: a correction made in place, not a drive). Otherwise it stops
    where it is, its reports say so, and the host plans it again from there
    (`Dispatcher.on_off_plan`; it used to take that step whatever its length: measured in
    process, robots whose stop plans reached them after they had passed the stop jumped back up
    to 4.7 m, one of them onto a dock another robot had just parked on)."""
    match = match_on_plan(times_s, points_m, here_m, now_s, window=len(times_s))
    if match.distance_m <= JOIN_M:
        offset_s = max(match.lateness_s, 0.0)
    elif now_s <= motion_start_s:
        offset_s = 0.0
    else:
        offset_s = now_s - motion_start_s
    joins = _at(times_s, points_m, now_s - offset_s)
    if math.hypot(joins[0] - here_m[0], joins[1] - here_m[1]) <= JOIN_M:
        return offset_s
    return None
