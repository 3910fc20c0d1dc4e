"""C² cubic splines through a route's configuration points, timed under motion limits (paper §3.2.1.b,
eqs (22)-(23), Tables 2-3; DESIGN §3.6).

Given configuration points p_0..p_n with times t_0 < … < t_n (T_i = t_{i+1} − t_i), the
piecewise cubic Hermite curve with knot velocities p'_i is C² exactly when, for i = 1..n−1,

    T_i·p'_{i−1} + 2(T_{i−1} + T_i)·p'_i + T_{i−1}·p'_{i+1}
        = 3·[T_{i−1}/T_i·(p_{i+1} − p_i) + T_i/T_{i−1}·(p_i − p_{i−1})]          (eq 22)

clamped by p'_0 = v_start and p'_n = v_end (the first and last rows). The system is tridiagonal
and is solved for x and y at once with `scipy.linalg.solve_banded`; each segment is then the cubic
Hermite polynomial of its end points and velocities (eq 23's composite p(t), which interpolates
every p_j at t_j).

Timing. Knot times come from a trapezoidal speed profile along the polyline of configuration
points (accelerate at `accel_mps2` from v_start, cruise at `v_max_mps`, decelerate at
`decel_mps2` to v_end), plus `turn_time_s` for every orientation change — an interior point where
the heading turns by at least `min_turn_deg` — shared between its two segments. The spline is
then checked against the limits: a segment whose sampled speed exceeds v_max, or whose
acceleration magnitude exceeds max(accel, decel), is stretched in time and the spline refitted,
until all segments are within limits (up to `MAX_TIMING_ROUNDS`, then the whole path is stretched
at once). Stretches longer than the acceleration distance v_max²/(2a) get evenly spaced timing
knots on the route, so that one cubic never has to span a whole speed-up, cruise and slow-down
(a single cubic from rest to rest peaks at 1.5 × its mean speed); timing knots are no orientation
change and are not counted as nodes.

Staying in the AN. Every spline is sampled at most half a cell apart; if a sample falls outside
the AN, a configuration point is added on the route (at the middle, by arc length, of the
offending segment's stretch of route) and the spline is refitted. The route itself lies in the
AN, so densifying pins the curve to it. After `max_refinements` rounds `fit_spline` falls back:
first to a configuration point at every cell along the route, then to the route polyline itself
(at rest at each vertex: C⁰ in direction), flagged in `TimedPath.fallback`; a `SplineError` only
when the route itself leaves the AN.

Reported per path (the columns of Tables 2-3): nodes (configuration points of the final spline),
length (of the spline), execution time (t_n), complexity (Cf of the route, eq 21) and the least
clearance along the spline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import solve_banded

from corridor.traffic.geometry import densify, points_at_arc
from corridor.traffic.navarea import AreaOfNavigation
from corridor.traffic.roadmap import Route, RouteMode

Points = NDArray[np.float64]

MAX_TIMING_ROUNDS = 12
LIMIT_SLACK = 1.005


class SplineError(ValueError):
    """A spline inside the AN (or within the motion limits) could not be found; says which."""


@dataclass(frozen=True, slots=True, kw_only=True)
class MotionLimits:
    """Motion limits of an agent; the defaults are the paper's Tables 2-3 parameters."""

    v_max_mps: float = 3.0
    accel_mps2: float = 1.0
    decel_mps2: float = 1.0
    turn_time_s: float = 1.0
    min_turn_deg: float = 5.0

    def __post_init__(self) -> None:
        for label in ("v_max_mps", "accel_mps2", "decel_mps2"):
            value = getattr(self, label)
            if not (math.isfinite(value) and value > 0):
                raise SplineError(f"motion limit {label} must be positive, got {value}")
        if not (math.isfinite(self.turn_time_s) and self.turn_time_s >= 0):
            raise SplineError(f"turn_time_s must be >= 0, got {self.turn_time_s}")


@dataclass(frozen=True, slots=True, kw_only=True)
class PathReport:
    """One row of the paper's Tables 2-3 (plus the least clearance)."""

    nodes: int
    length_m: float
    execution_time_s: float
    complexity: float
    min_clearance_m: float


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class SplineSample:
    positions_m: Points
    velocities_mps: Points


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TimedPath:
    """A timed C² path: knots p_i at `times_s` with velocities `knot_velocities_mps` (eq 22).

    `points_m` / `sample_times_s` are the dense samples (≤ half a cell apart) that were checked
    against the AN.
    """

    mode: RouteMode
    knots_m: Points
    times_s: NDArray[np.float64]
    knot_velocities_mps: Points
    points_m: Points
    sample_times_s: NDArray[np.float64]
    length_m: float
    complexity: float
    min_clearance_m: float
    refinements: int
    timing_knots: int
    max_speed_mps: float
    max_accel_mps2: float
    #: "" for the regular C² spline; "dense_knots" or "polyline" (C⁰) when `fit_spline` fell back.
    fallback: str = ""

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1] - self.times_s[0])

    @property
    def nodes(self) -> int:
        """Configuration points (route nodes and refinements; not the timing knots)."""
        return int(len(self.knots_m)) - self.timing_knots

    @property
    def report(self) -> PathReport:
        return PathReport(
            nodes=self.nodes,
            length_m=self.length_m,
            execution_time_s=self.duration_s,
            complexity=self.complexity,
            min_clearance_m=self.min_clearance_m,
        )

    def sample(self, t_s: float | NDArray[np.float64]) -> SplineSample:
        """Positions and velocities at times `t_s` (clamped to [t_0, t_n])."""
        positions, velocities, _ = _evaluate(self.knots_m, self.times_s, self.knot_velocities_mps, np.atleast_1d(t_s))
        return SplineSample(positions_m=positions, velocities_mps=velocities)

    def acceleration(self, t_s: float | NDArray[np.float64]) -> Points:
        _, _, accelerations = _evaluate(self.knots_m, self.times_s, self.knot_velocities_mps, np.atleast_1d(t_s))
        return accelerations


# ---------------------------------------------------------------------------------------------
# eq (22): the tridiagonal system


def solve_knot_velocities(
    points_m: Points,
    times_s: NDArray[np.float64],
    *,
    v_start_mps: Points | None = None,
    v_end_mps: Points | None = None,
) -> Points:
    """p'_0..p'_n of the C² cubic through `points_m` at `times_s`, clamped (eq 22)."""
    points = np.asarray(points_m, dtype=np.float64)
    times = np.asarray(times_s, dtype=np.float64)
    n = len(points) - 1
    if n < 1 or len(times) != n + 1 or np.any(np.diff(times) <= 0):
        raise SplineError("a spline needs at least two points with strictly increasing times")
    start = np.zeros(points.shape[1]) if v_start_mps is None else np.asarray(v_start_mps, dtype=np.float64)
    end = np.zeros(points.shape[1]) if v_end_mps is None else np.asarray(v_end_mps, dtype=np.float64)
    durations = np.diff(times)
    banded = np.zeros((3, n + 1))
    rhs = np.zeros((n + 1, points.shape[1]))
    banded[1, 0] = 1.0
    banded[1, n] = 1.0
    rhs[0] = start
    rhs[n] = end
    if n >= 2:
        before = durations[:-1]  # T_{i-1}, i = 1..n-1
        after = durations[1:]  # T_i
        i = np.arange(1, n)
        banded[1, i] = 2.0 * (before + after)
        banded[0, i + 1] = before  # coefficient of p'_{i+1} (upper diagonal)
        banded[2, i - 1] = after  # coefficient of p'_{i-1} (lower diagonal)
        rhs[i] = 3.0 * (
            (before / after)[:, None] * (points[i + 1] - points[i])
            + (after / before)[:, None] * (points[i] - points[i - 1])
        )
    velocities: Points = solve_banded((1, 1), banded, rhs)
    return velocities


def _evaluate(
    points: Points, times: NDArray[np.float64], velocities: Points, t_s: NDArray[np.float64]
) -> tuple[Points, Points, Points]:
    t = np.clip(np.asarray(t_s, dtype=np.float64), times[0], times[-1])
    segment = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    duration = (times[segment + 1] - times[segment])[:, None]
    tau = ((t - times[segment])[:, None]) / duration
    p0, p1 = points[segment], points[segment + 1]
    m0, m1 = velocities[segment] * duration, velocities[segment + 1] * duration
    tau2, tau3 = tau * tau, tau * tau * tau
    position = (
        (2 * tau3 - 3 * tau2 + 1) * p0 + (tau3 - 2 * tau2 + tau) * m0 + (-2 * tau3 + 3 * tau2) * p1 + (tau3 - tau2) * m1
    )
    velocity = (
        (6 * tau2 - 6 * tau) * p0
        + (3 * tau2 - 4 * tau + 1) * m0
        + (-6 * tau2 + 6 * tau) * p1
        + (3 * tau2 - 2 * tau) * m1
    ) / duration
    acceleration = ((12 * tau - 6) * p0 + (6 * tau - 4) * m0 + (-12 * tau + 6) * p1 + (6 * tau - 2) * m1) / (
        duration * duration
    )
    return position, velocity, acceleration


# ---------------------------------------------------------------------------------------------
# Timing


def profile_time_s(
    s_m: NDArray[np.float64],
    total_m: float,
    limits: MotionLimits,
    *,
    v_start_mps: float = 0.0,
    v_end_mps: float = 0.0,
) -> NDArray[np.float64]:
    """Time to reach arc length `s_m` on a trapezoidal (or triangular) speed profile over `total_m`."""
    a, d, v_max = limits.accel_mps2, limits.decel_mps2, limits.v_max_mps
    v0, v1 = min(v_start_mps, v_max), min(v_end_mps, v_max)
    s_acc = (v_max**2 - v0**2) / (2 * a)
    s_dec = (v_max**2 - v1**2) / (2 * d)
    if s_acc + s_dec > total_m:
        peak = math.sqrt(max((2 * a * d * total_m + d * v0**2 + a * v1**2) / (a + d), 0.0))
        s_acc = max((peak**2 - v0**2) / (2 * a), 0.0)
        s_dec = max(total_m - s_acc, 0.0)
        v_peak = peak
    else:
        v_peak = v_max
    s = np.clip(np.asarray(s_m, dtype=np.float64), 0.0, total_m)
    t_acc = (v_peak - v0) / a
    t_cruise = (total_m - s_acc - s_dec) / v_peak if v_peak > 0 else 0.0
    accelerating = (-v0 + np.sqrt(np.maximum(v0**2 + 2 * a * np.minimum(s, s_acc), 0.0))) / a
    cruising = np.clip(s - s_acc, 0.0, max(total_m - s_acc - s_dec, 0.0)) / max(v_peak, 1e-12)
    into_dec = np.clip(s - (total_m - s_dec), 0.0, s_dec)
    decelerating = (v_peak - np.sqrt(np.maximum(v_peak**2 - 2 * d * into_dec, 0.0))) / d
    result: NDArray[np.float64] = np.where(
        s <= s_acc, accelerating, t_acc + cruising + np.where(into_dec > 0, decelerating, 0.0)
    )
    del t_cruise
    return result


def turn_angles_rad(points_m: Points) -> NDArray[np.float64]:
    """Heading change at each interior point of a polyline (0 at the ends)."""
    points = np.asarray(points_m, dtype=np.float64)
    angles = np.zeros(len(points))
    if len(points) >= 3:
        incoming = points[1:-1] - points[:-2]
        outgoing = points[2:] - points[1:-1]
        cross = incoming[:, 0] * outgoing[:, 1] - incoming[:, 1] * outgoing[:, 0]
        dot = np.sum(incoming * outgoing, axis=1)
        angles[1:-1] = np.abs(np.arctan2(cross, dot))
    return angles


def knot_times_s(
    points_m: Points,
    limits: MotionLimits,
    *,
    v_start_mps: float = 0.0,
    v_end_mps: float = 0.0,
    timing: NDArray[np.bool_] | None = None,
) -> NDArray[np.float64]:
    """Knot times: the trapezoidal profile along the chords plus the orientation-change times.

    `timing` marks knots added only to carry the speed profile: they are no orientation change,
    and the turn angle at a configuration point is taken between its configuration neighbours.
    """
    points = np.asarray(points_m, dtype=np.float64)
    chords = np.hypot(*np.diff(points, axis=0).T)
    cumulative = np.concatenate([[0.0], np.cumsum(chords)])
    times = profile_time_s(cumulative, float(cumulative[-1]), limits, v_start_mps=v_start_mps, v_end_mps=v_end_mps)
    angles = np.zeros(len(points))
    configuration = np.ones(len(points), dtype=np.bool_) if timing is None else ~timing
    angles[configuration] = turn_angles_rad(points[configuration])
    turns = np.where(angles >= math.radians(limits.min_turn_deg), limits.turn_time_s, 0.0)
    added = np.cumsum(turns) - 0.5 * turns
    result: NDArray[np.float64] = times + added
    # Guard against zero-length chords (coincident points are removed before, but be strict).
    for i in range(1, len(result)):
        if result[i] <= result[i - 1]:
            result[i] = result[i - 1] + 1e-3
    return result


# ---------------------------------------------------------------------------------------------
# Fitting


def _samples_per_segment(points: Points, step_m: float) -> NDArray[np.int64]:
    chords = np.hypot(*np.diff(points, axis=0).T)
    result: NDArray[np.int64] = np.maximum(8, np.ceil(chords / step_m).astype(np.int64) * 2)
    return result


def _dense(
    points: Points, times: NDArray[np.float64], velocities: Points, counts: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.int64], Points, Points, Points]:
    pieces = []
    owners = []
    for i, count in enumerate(counts.tolist()):
        pieces.append(times[i] + (times[i + 1] - times[i]) * np.arange(count) / count)
        owners.append(np.full(count, i, dtype=np.int64))
    pieces.append(times[-1:])
    owners.append(np.array([len(times) - 2], dtype=np.int64))
    t = np.concatenate(pieces)
    owner = np.concatenate(owners)
    position, velocity, acceleration = _evaluate(points, times, velocities, t)
    return t, owner, position, velocity, acceleration


def _dense_within(
    points: Points, times: NDArray[np.float64], velocities: Points, step_m: float
) -> tuple[NDArray[np.float64], NDArray[np.int64], Points, Points, Points]:
    """Samples no further apart than `step_m` along the curve (more where a segment needs them)."""
    counts = _samples_per_segment(points, step_m)
    for _ in range(6):
        t, owner, position, velocity, acceleration = _dense(points, times, velocities, counts)
        steps = np.hypot(*np.diff(position, axis=0).T)
        longest = np.zeros(len(counts))
        np.maximum.at(longest, owner[:-1], steps)
        if np.all(longest <= step_m):
            break
        counts = np.where(longest > step_m, np.ceil(counts * longest / step_m * 1.2).astype(np.int64) + 1, counts)
    return t, owner, position, velocity, acceleration


def _retime(
    points: Points,
    times: NDArray[np.float64],
    limits: MotionLimits,
    step_m: float,
    v_start: Points,
    v_end: Points,
) -> tuple[NDArray[np.float64], Points]:
    """Stretch segments whose sampled speed or acceleration exceeds the limits; refit (eq 22)."""
    a_max = max(limits.accel_mps2, limits.decel_mps2)
    counts = _samples_per_segment(points, step_m)
    velocities = solve_knot_velocities(points, times, v_start_mps=v_start, v_end_mps=v_end)
    for _ in range(MAX_TIMING_ROUNDS):
        _, owner, _, velocity, acceleration = _dense(points, times, velocities, counts)
        speed = np.hypot(*velocity.T)
        accel = np.hypot(*acceleration.T)
        segments = len(points) - 1
        max_speed = np.zeros(segments)
        max_accel = np.zeros(segments)
        np.maximum.at(max_speed, owner, speed)
        np.maximum.at(max_accel, owner, accel)
        factor = np.maximum(max_speed / limits.v_max_mps, np.sqrt(max_accel / a_max))
        if np.all(factor <= LIMIT_SLACK):
            break
        stretch = np.clip(np.where(factor > LIMIT_SLACK, factor, 1.0), 1.0, 2.0)
        durations = np.diff(times) * stretch
        times = np.concatenate([[times[0]], times[0] + np.cumsum(durations)])
        velocities = solve_knot_velocities(points, times, v_start_mps=v_start, v_end_mps=v_end)
    else:
        # Not settled segment by segment: stretch the whole path. With the ends at rest the curve
        # keeps its shape, speeds scale by 1/k and accelerations by 1/k², so one step suffices.
        _, owner, _, velocity, acceleration = _dense(points, times, velocities, counts)
        k = max(
            1.0,
            float(np.hypot(*velocity.T).max()) / limits.v_max_mps,
            math.sqrt(float(np.hypot(*acceleration.T).max()) / a_max),
        )
        times = times[0] + (times - times[0]) * k
        velocities = solve_knot_velocities(points, times, v_start_mps=v_start, v_end_mps=v_end)
    return times, velocities


def fit_spline(
    route: Route,
    an: AreaOfNavigation,
    limits: MotionLimits | None = None,
    *,
    v_start_mps: tuple[float, float] = (0.0, 0.0),
    v_end_mps: tuple[float, float] = (0.0, 0.0),
    max_refinements: int = 12,
    clearance_floor_m: float | None = None,
    fallback: bool = True,
) -> TimedPath:
    """The timed C² spline of a route, every sample inside the AN (see the module docstring).

    `clearance_floor_m`: samples with less clearance are refined the same way, as a goal: when the
    rounds run out, the last spline inside the AN is returned even if it misses the floor.
    Default: for a safe route, its own least clearance less a twentieth of a cell, so it keeps
    the centreline's safety; for other routes none.

    Fallbacks (`fallback=True`, the default), when no spline inside the AN was found after
    `max_refinements` rounds: (1) "dense_knots": the spline again with a configuration point at
    every vertex of the route polyline (densified to a cell) and as many rounds again; (2)
    "polyline": the route polyline itself, stopping at every vertex (knot velocities zero: each
    cubic then runs straight along its chord, so the path is C¹ in time and only C⁰ in
    direction). `TimedPath.fallback` says which one was used ("" = the regular spline).

    Error handling: raises SplineError when no spline inside the AN is found (with
    `fallback=False`, after `max_refinements` rounds; else only when the route polyline itself
    leaves the AN).
    """
    limits = MotionLimits() if limits is None else limits
    polyline = np.asarray(route.polyline_m, dtype=np.float64)
    v_start = np.asarray(v_start_mps, dtype=np.float64)
    v_end = np.asarray(v_end_mps, dtype=np.float64)
    if clearance_floor_m is None and route.mode == "safe":
        clearance_floor_m = route.min_clearance_m - 0.05 * an.resolution_m
    fitted = _fit(route, an, limits, polyline, np.asarray(route.waypoints_m, dtype=np.float64),
                  v_start, v_end, max_refinements, clearance_floor_m, "")  # fmt: skip
    if fitted is not None or not fallback:
        if fitted is None:
            raise SplineError(
                f"the {route.mode} spline from ({route.start_m[0]:g}, {route.start_m[1]:g}) to "
                f"({route.goal_m[0]:g}, {route.goal_m[1]:g}) leaves the area of navigation "
                f"after {max_refinements} refinements"
            )
        return fitted
    dense = densify(polyline, step_m=an.resolution_m)
    fitted = _fit(route, an, limits, dense, dense, v_start, v_end, max_refinements, clearance_floor_m, "dense_knots")
    if fitted is not None:
        return fitted
    return _polyline_path(route, an, limits, polyline)


def _fit(
    route: Route,
    an: AreaOfNavigation,
    limits: MotionLimits,
    polyline: Points,
    waypoints: Points,
    v_start: Points,
    v_end: Points,
    max_refinements: int,
    clearance_floor_m: float | None,
    fallback: str,
) -> TimedPath | None:
    """The refinement rounds of `fit_spline` on one polyline; None when none stays in the AN."""
    cumulative = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(polyline, axis=0).T))])
    knots_s = _arc_positions(polyline, cumulative, waypoints)
    step = 0.5 * an.resolution_m
    fitted: TimedPath | None = None
    for refinement in range(max_refinements + 1):
        knots = points_at_arc(polyline, cumulative, knots_s)
        keep = np.ones(len(knots), dtype=np.bool_)
        last_kept = 0
        for i in range(1, len(knots) - 1):
            if min(np.hypot(*(knots[i] - knots[last_kept])), np.hypot(*(knots[-1] - knots[i]))) <= 1e-6:
                keep[i] = False
            else:
                last_kept = i
        knots, knots_s = knots[keep], knots_s[keep]
        if len(knots) < 2:
            knots = np.vstack([polyline[0], polyline[-1]])
            knots_s = np.array([0.0, cumulative[-1]])
        configuration_count = len(knots)
        knots_all_s, timing = _with_timing_knots(knots_s, limits)
        knots = points_at_arc(polyline, cumulative, knots_all_s)
        times = knot_times_s(
            knots,
            limits,
            v_start_mps=float(np.hypot(*v_start)),
            v_end_mps=float(np.hypot(*v_end)),
            timing=timing,
        )
        times, velocities = _retime(knots, times, limits, step, v_start, v_end)
        t, owner, position, velocity, acceleration = _dense_within(knots, times, velocities, step)
        in_area = an.contains_points(position)
        clearance = an.clearance_points(position)
        ok = in_area if clearance_floor_m is None else in_area & (clearance >= clearance_floor_m)
        if in_area.all():
            lengths = np.hypot(*np.diff(position, axis=0).T)
            fitted = TimedPath(
                mode=route.mode,
                knots_m=knots,
                times_s=times,
                knot_velocities_mps=velocities,
                points_m=position,
                sample_times_s=t,
                length_m=float(lengths.sum()),
                complexity=route.complexity,
                min_clearance_m=float(clearance.min()),
                refinements=refinement,
                timing_knots=len(knots) - configuration_count,
                max_speed_mps=float(np.hypot(*velocity.T).max()),
                max_accel_mps2=float(np.hypot(*acceleration.T).max()),
                fallback=fallback,
            )
            if ok.all():
                return fitted
        bad_segments = np.unique(owner[~ok])
        middles = 0.5 * (knots_all_s[bad_segments] + knots_all_s[bad_segments + 1])
        knots_s = np.sort(np.concatenate([knots_s, middles]))
    return fitted  # inside the AN (the clearance floor is a goal, not a guarantee), or None


def _polyline_path(route: Route, an: AreaOfNavigation, limits: MotionLimits, polyline: Points) -> TimedPath:
    """The C⁰ fallback: the route polyline, at rest at every vertex. A cubic Hermite segment
    from rest to rest over a chord L in time T runs straight along the chord, peaks at 1.5·L/T
    and accelerates at most 6·L/T², so T = max(1.5·L/v_max, √(6·L/a)); a turn at a vertex adds
    the turn time."""
    keep = np.concatenate([[True], np.hypot(*np.diff(polyline, axis=0).T) > 1e-9])
    knots = polyline[keep]
    if len(knots) < 2:
        knots = np.vstack([polyline[0], polyline[0] + 1e-6])
    chords = np.hypot(*np.diff(knots, axis=0).T)
    a_max = min(limits.accel_mps2, limits.decel_mps2)
    durations = np.maximum(1.5 * chords / limits.v_max_mps, np.sqrt(6.0 * chords / a_max))
    turns = turn_angles_rad(knots)[1:] >= math.radians(limits.min_turn_deg)
    durations = durations + np.where(turns, limits.turn_time_s, 0.0)
    times = np.concatenate([[0.0], np.cumsum(np.maximum(durations, 1e-3))])
    velocities = np.zeros_like(knots)
    t, _, position, velocity, acceleration = _dense_within(knots, times, velocities, 0.5 * an.resolution_m)
    if not an.covers_line(knots):
        raise SplineError(
            f"the {route.mode} route from ({route.start_m[0]:g}, {route.start_m[1]:g}) to "
            f"({route.goal_m[0]:g}, {route.goal_m[1]:g}) leaves the area of navigation: no path to fit"
        )
    return TimedPath(
        mode=route.mode,
        knots_m=knots,
        times_s=times,
        knot_velocities_mps=velocities,
        points_m=position,
        sample_times_s=t,
        length_m=float(np.hypot(*np.diff(position, axis=0).T).sum()),
        complexity=route.complexity,
        min_clearance_m=float(an.clearance_points(position).min()),
        refinements=0,
        timing_knots=0,
        max_speed_mps=float(np.hypot(*velocity.T).max()),
        max_accel_mps2=float(np.hypot(*acceleration.T).max()),
        fallback="polyline",
    )


def _with_timing_knots(
    knots_s: NDArray[np.float64], limits: MotionLimits
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Arc positions of the configuration knots plus evenly spaced timing knots on every stretch
    longer than the acceleration distance v_max² / (2 a), so one cubic never spans a whole
    speed-up, cruise and slow-down; and the mask of the timing knots."""
    spacing = limits.v_max_mps**2 / (2.0 * max(limits.accel_mps2, limits.decel_mps2))
    positions: list[float] = [float(knots_s[0])]
    timing: list[bool] = [False]
    for a, b in zip(knots_s[:-1].tolist(), knots_s[1:].tolist(), strict=True):
        pieces = max(1, int(math.ceil((b - a) / spacing - 1e-9)))
        for k in range(1, pieces):
            positions.append(a + (b - a) * k / pieces)
            timing.append(True)
        positions.append(b)
        timing.append(False)
    return np.array(positions), np.array(timing, dtype=np.bool_)


def _arc_positions(polyline: Points, cumulative: NDArray[np.float64], points: Points) -> NDArray[np.float64]:
    """Arc length along the polyline of each configuration point (vertices of it, in order)."""
    result = np.zeros(len(points))
    start = 0
    for k, point in enumerate(points):
        distances = np.hypot(*(polyline[start:] - point).T)
        exact = np.nonzero(distances < 1e-9)[0]
        index = start + int(exact[0] if len(exact) else np.argmin(distances))
        result[k] = cumulative[index]
        start = index
    result[0] = 0.0
    result[-1] = cumulative[-1]
    return np.maximum.accumulate(result)
