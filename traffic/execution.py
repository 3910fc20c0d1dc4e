"""Execution monitoring, pure (DESIGN §3.8): how late an agent is on its reserved trajectory, and
how close agents came to each other on what they actually did.

Lateness: a plan is a polyline with times (t_k, p_k). An agent reporting position p at mission time
t is matched to the nearest point of the plan at or after its previous match (monotone, so a
route that passes a place twice is not confused); if that point is scheduled at time τ, the agent
is t − τ late. Positive lateness beyond the slack triggers a re-plan.

Separation: every agent's reported states form a track (t, x, y). Tracks are resampled on a
common clock (linear interpolation, each track only inside its own time span) and the smallest
pairwise distance minus the sum of the two radii is the separation margin: negative means two
bodies overlapped.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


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

    Only plan samples in [from_index, from_index + window) are searched: matches never go backwards.
    """
    start = min(max(from_index, 0), len(times_s) - 1)
    stop = min(start + window, len(times_s))
    segment = points_m[start:stop]
    dist = np.hypot(segment[:, 0] - position_m[0], segment[:, 1] - position_m[1])
    # Among near-equal distances (standing still on a sample that repeats) take the latest
    # scheduled one that is not in the future, so an agent parked on time is not late.
    best = float(dist.min())
    candidates = np.flatnonzero(dist <= best + 1e-6)
    scheduled = times_s[start + candidates]
    on_time = candidates[scheduled <= now_s]
    pick = int(on_time[-1] if on_time.size else candidates[0])
    index = start + pick
    return Lateness(lateness_s=float(now_s - times_s[index]), index=index, distance_m=float(dist[pick]))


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
