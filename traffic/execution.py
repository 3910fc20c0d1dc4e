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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
MAX_SEPARATION_SAMPLES = 100_000  # clock points of min_separation (28 h of mission time at 1 s)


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
    a_pts = points_m[start : stop - 1]
    b_pts = points_m[start + 1 : stop]
    t_a = times_s[start : stop - 1]
    t_b = times_s[start + 1 : stop]
    d = b_pts - a_pts
    length2 = (d * d).sum(axis=1)
    p = np.array(position_m, dtype=np.float64)
    moving = length2 > 1e-12
    frac = np.zeros(len(d))
    frac[moving] = np.clip(((p - a_pts[moving]) * d[moving]).sum(axis=1) / length2[moving], 0.0, 1.0)
    nearest = a_pts + frac[:, None] * d
    dist = np.hypot(nearest[:, 0] - p[0], nearest[:, 1] - p[1])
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


def executed_motion(
    t_s: FloatArray,
    xy_m: FloatArray,
    plan_t_s: FloatArray,
    plan_ids: Sequence[str],
    plans: Mapping[str, tuple[FloatArray, FloatArray]],
) -> tuple[FloatArray, FloatArray]:
    """An agent's executed motion from its state reports (t, xy), each matched to time `plan_t_s`
    of the plan `plan_ids` it was executing (NaN: not matched).

    Between two reports on one plan the agent followed that plan from the first matched time to
    the second, so the plan's own samples are inserted in between (their times mapped linearly
    onto the reports' times, their positions shifted by the reports' deviation from the plan,
    interpolated): at a report every 2 s of mission time the motion around a corner is the plan's
    corner, not a chord across it. Every report is kept as it was; between reports on different
    plans, or unmatched ones, the motion is the straight line. Times are strictly increasing."""
    out_t: list[float] = []
    out_p: list[tuple[float, float]] = []
    n = len(t_s)
    for i in range(n):
        out_t.append(float(t_s[i]))
        out_p.append((float(xy_m[i, 0]), float(xy_m[i, 1])))
        if i + 1 >= n or plan_ids[i] != plan_ids[i + 1] or plan_ids[i] not in plans:
            continue
        tau0, tau1 = float(plan_t_s[i]), float(plan_t_s[i + 1])
        if not (math.isfinite(tau0) and math.isfinite(tau1) and tau1 > tau0):
            continue
        times, points = plans[plan_ids[i]]
        inside = (times > tau0) & (times < tau1)
        if not inside.any():
            continue
        tau = times[inside]
        dev0 = xy_m[i] - _at(times, points, tau0)
        dev1 = xy_m[i + 1] - _at(times, points, tau1)
        share = (tau - tau0) / (tau1 - tau0)
        t_new = t_s[i] + share * (t_s[i + 1] - t_s[i])
        p_new = points[inside] + dev0 + share[:, None] * (dev1 - dev0)
        for t, p in zip(t_new, p_new, strict=True):
            if out_t[-1] < t < t_s[i + 1]:
                out_t.append(float(t))
                out_p.append((float(p[0]), float(p[1])))
    return np.asarray(out_t, dtype=np.float64), np.asarray(out_p, dtype=np.float64).reshape(-1, 2)


def _at(times: FloatArray, points: FloatArray, t: float) -> FloatArray:
    return np.array([np.interp(t, times, points[:, 0]), np.interp(t, times, points[:, 1])])


ON_PLAN_M = 0.05  # a robot this close to a new plan's path is on it (it goes on from there)


def start_offset_s(
    times_s: FloatArray, points_m: FloatArray, here_m: tuple[float, float], now_s: float, motion_start_s: float
) -> float:
    """How late a robot is on a plan that just reached it at mission time `now_s`, standing at
    `here_m` (where it is at this instant); it then follows the plan at `t − offset`.

    A robot cannot jump to where a plan already is. If it stands on the plan's path (a re-plan
    that keeps the way driven so far, or one that starts where the robot stood), it goes on from
    there, late by however far behind that point's time it is, never ahead. Off the path it sets
    off from where the motion begins, late by the delay. Standing still at the head (the
    delivery margin) is simply cut short: a plan that arrives before its motion begins is on
    time. The host measures the lateness and re-plans beyond its slack."""
    if now_s <= motion_start_s:
        return 0.0
    match = match_on_plan(times_s, points_m, here_m, now_s, window=len(times_s))
    if match.distance_m <= ON_PLAN_M:
        return max(match.lateness_s, 0.0)
    return now_s - motion_start_s
