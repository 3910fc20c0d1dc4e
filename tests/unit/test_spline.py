"""C² timed splines (eqs 22-23, Tables 2-3): continuity, clamping, timing, staying in the AN."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from corridor.maps import load_workspace
from corridor.traffic.navarea import AgentType, AreaOfNavigation, area_from_workspace, area_of_navigation
from corridor.traffic.random_map import random_workspace
from corridor.traffic.roadmap import (
    Route,
    build_fast_roadmap,
    build_safe_roadmap,
    far_apart_pair,
    plan_fast,
    plan_safe,
)
from corridor.traffic.spline import (
    MotionLimits,
    SplineError,
    TimedPath,
    fit_spline,
    knot_times_s,
    profile_time_s,
    solve_knot_velocities,
)

RES = 0.1
PLAIN = AgentType(radius_m=0.4, absolute_error_m=0.1, relative_error=0.0, corner_error_m=0.0)


def open_room() -> AreaOfNavigation:
    free = np.ones((200, 400), dtype=np.bool_)  # 40 m × 20 m
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    return area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)


def straight_route(a: tuple[float, float], b: tuple[float, float]) -> Route:
    points = np.array([a, b])
    return Route(
        mode="fast",
        start_m=a,
        goal_m=b,
        polyline_m=points,
        waypoints_m=points,
        length_m=math.dist(a, b),
        complexity=math.dist(a, b),
        edge_cost=math.dist(a, b),
        turn_cost=0.0,
        min_clearance_m=1.0,
        edges=(),
    )


def assert_c2_at_knots(path: TimedPath) -> None:
    """Numeric first and second derivatives from both sides agree at every interior knot."""
    h = 1e-4
    for t in path.times_s[1:-1]:
        left = path.sample(np.array([t - 2 * h, t - h, t])).positions_m
        right = path.sample(np.array([t, t + h, t + 2 * h])).positions_m
        first_left = (left[2] - left[1]) / h
        first_right = (right[1] - right[0]) / h
        second_left = (left[2] - 2 * left[1] + left[0]) / h**2
        second_right = (right[2] - 2 * right[1] + right[0]) / h**2
        scale = 1.0 + float(np.abs(path.acceleration(np.array([t]))).max())
        assert np.allclose(first_left, first_right, atol=5e-3 * scale)
        assert np.allclose(second_left, second_right, atol=2e-2 * scale)


def test_tridiagonal_system_by_hand() -> None:
    # p = 0, 1, 3 at t = 0, 1, 2 (T0 = T1 = 1), clamped at rest: 4 p'_1 = 3 (2 + 1) → p'_1 = 2.25.
    velocities = solve_knot_velocities(np.array([[0.0], [1.0], [3.0]]), np.array([0.0, 1.0, 2.0]))
    assert velocities[:, 0] == pytest.approx([0.0, 2.25, 0.0])
    # Uneven times T0 = 1, T1 = 2: 2 p'_0 + 6 p'_1 + 1 p'_2 = 3 (1/2 · 2 + 2/1 · 1) = 9 → p'_1 = 1.5.
    uneven = solve_knot_velocities(np.array([[0.0], [1.0], [3.0]]), np.array([0.0, 1.0, 3.0]))
    assert uneven[1, 0] == pytest.approx(1.5)
    clamped = solve_knot_velocities(
        np.array([[0.0], [1.0], [3.0]]),
        np.array([0.0, 1.0, 2.0]),
        v_start_mps=np.array([1.0]),
        v_end_mps=np.array([0.5]),
    )
    assert clamped[0, 0] == 1.0 and clamped[2, 0] == 0.5
    with pytest.raises(SplineError, match="increasing"):
        solve_knot_velocities(np.array([[0.0], [1.0]]), np.array([1.0, 1.0]))


def test_trapezoidal_profile_by_hand() -> None:
    limits = MotionLimits()
    # 30 m at 3 m/s, 1 m/s²: 3 s up (4.5 m), 7 s cruise (21 m), 3 s down: 13 s.
    times = profile_time_s(np.array([0.0, 4.5, 25.5, 30.0]), 30.0, limits)
    assert times == pytest.approx([0.0, 3.0, 10.0, 13.0])
    # 4 m never reaches 3 m/s: a triangle peaking at 2 m/s after 2 s.
    assert profile_time_s(np.array([2.0, 4.0]), 4.0, limits) == pytest.approx([2.0, 4.0])
    # Each orientation change adds 1 s, half to each side of its point.
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    with_turn = knot_times_s(square, limits)
    without = knot_times_s(square, MotionLimits(turn_time_s=0.0))
    assert with_turn[1] - without[1] == pytest.approx(0.5)
    assert with_turn[-1] - without[-1] == pytest.approx(1.0)


def test_straight_spline_timing_by_hand() -> None:
    an = open_room()
    # 30 m: timing knots let the spline follow the 13 s trapezoid closely; one cubic from rest to
    # rest would peak at 1.5 × its mean speed and need T = 1.5 · 30 / 3 = 15 s.
    long = fit_spline(straight_route((5.0, 10.0), (35.0, 10.0)), an)
    assert 13.0 <= long.duration_s <= 13.0 * 1.06
    assert long.max_speed_mps <= 3.0 * 1.01
    assert long.report.nodes == 2 and long.timing_knots == 6
    single = fit_spline(straight_route((5.0, 10.0), (35.0, 10.0)), an, MotionLimits(v_max_mps=30.0))
    assert single.duration_s == pytest.approx(math.sqrt(6 * 30.0), rel=0.01)  # one cubic, a binds
    assert single.timing_knots == 0 and single.report.nodes == 2
    # Over 4 m the acceleration binds: 6 L / T² = 1 m/s² → T = √24 s.
    short = fit_spline(straight_route((5.0, 10.0), (9.0, 10.0)), an)
    assert short.duration_s == pytest.approx(math.sqrt(24.0), rel=0.01)
    assert short.max_accel_mps2 <= 1.0 * 1.02
    assert short.length_m == pytest.approx(4.0, abs=1e-6)
    assert short.report.nodes == 2


def test_clamped_rest_and_interpolation(hall_paths: dict[str, TimedPath]) -> None:
    for path in hall_paths.values():
        ends = path.sample(np.array([path.times_s[0], path.times_s[-1]]))
        assert np.allclose(ends.velocities_mps, 0.0, atol=1e-9)
        assert np.allclose(path.sample(path.times_s).positions_m, path.knots_m, atol=1e-9)


@pytest.fixture(scope="module")
def hall_setup() -> tuple[AreaOfNavigation, dict[str, Route]]:
    an = area_from_workspace(load_workspace("hall"))
    start, goal = far_apart_pair(an)
    routes = {
        "safe": plan_safe(an, build_safe_roadmap(an), start, goal),
        "fast": plan_fast(an, build_fast_roadmap(an), start, goal),
    }
    return an, routes


@pytest.fixture(scope="module")
def hall_paths(hall_setup: tuple[AreaOfNavigation, dict[str, Route]]) -> dict[str, TimedPath]:
    an, routes = hall_setup
    return {mode: fit_spline(route, an) for mode, route in routes.items()}


def test_hall_splines_in_the_an_and_c2(
    hall_setup: tuple[AreaOfNavigation, dict[str, Route]], hall_paths: dict[str, TimedPath]
) -> None:
    an, routes = hall_setup
    for mode, path in hall_paths.items():
        assert an.contains_points(path.points_m).all(), mode
        assert np.allclose(path.points_m[0], routes[mode].start_m)
        assert np.allclose(path.points_m[-1], routes[mode].goal_m)
        assert_c2_at_knots(path)
        assert path.max_speed_mps <= 3.0 * 1.01
        assert path.max_accel_mps2 <= 1.0 * 1.02
        assert path.complexity == routes[mode].complexity


def test_hall_table_fast_beats_safe(hall_paths: dict[str, TimedPath]) -> None:
    """The paper's claim (Tables 2-3): the fast path is shorter and quicker, with fewer nodes."""
    safe, fast = hall_paths["safe"].report, hall_paths["fast"].report
    assert fast.length_m < safe.length_m
    assert fast.execution_time_s < safe.execution_time_s
    assert fast.nodes < safe.nodes
    assert fast.complexity < safe.complexity
    assert safe.min_clearance_m >= fast.min_clearance_m


@pytest.mark.parametrize("seed", [5, 6, 7])
def test_random_map_splines_stay_in_the_an(seed: int) -> None:
    workspace = random_workspace(width_cells=240, height_cells=200, obstacle_count=22, seed=seed)
    an = area_from_workspace(workspace)
    safe_roadmap, fast_roadmap = build_safe_roadmap(an), build_fast_roadmap(an)
    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(an.mask & (an.inner_distance_grid_m >= 2 * RES))
    xy = np.stack([(cols + 0.5) * RES, (rows + 0.5) * RES], axis=1)
    xy = xy[shapely.contains_xy(an.components[0], xy[:, 0], xy[:, 1])]
    for _ in range(4):
        a, b = xy[rng.integers(len(xy), size=2)]
        start, goal = (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
        for route in (plan_safe(an, safe_roadmap, start, goal), plan_fast(an, fast_roadmap, start, goal)):
            path = fit_spline(route, an)
            assert an.contains_points(path.points_m).all()
            steps = np.hypot(*np.diff(path.points_m, axis=0).T)
            assert steps.max() <= 0.5 * RES + 1e-9  # "sampled" means at most half a cell apart
            assert_c2_at_knots(path)
            assert np.allclose(path.points_m[[0, -1]], [start, goal])


def test_refinement_adds_configuration_points() -> None:
    """An L-shaped corridor: the spline through the corner alone would cut the inner corner."""
    free = np.zeros((200, 200), dtype=np.bool_)
    free[10:40, 10:190] = True  # horizontal arm, y in [1, 4) m
    free[10:190, 160:190] = True  # vertical arm, x in [16, 19) m
    an = area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)
    corner = (17.5, 2.5)
    points = np.array([[2.0, 2.5], corner, [17.5, 18.0]])
    route = Route(
        mode="fast",
        start_m=(2.0, 2.5),
        goal_m=(17.5, 18.0),
        polyline_m=points,
        waypoints_m=points,
        length_m=float(np.hypot(*np.diff(points, axis=0).T).sum()),
        complexity=0.0,
        edge_cost=0.0,
        turn_cost=0.0,
        min_clearance_m=1.0,
        edges=(),
    )
    assert an.covers_line(points)
    no_timing_knots = MotionLimits(v_max_mps=30.0, accel_mps2=1.0)  # spacing 450 m: none added
    path = fit_spline(route, an, no_timing_knots)
    assert path.refinements >= 1 and path.timing_knots == 0
    assert path.nodes > 3
    assert an.contains_points(path.points_m).all()
    assert_c2_at_knots(path)
    with pytest.raises(SplineError, match="leaves the area of navigation"):
        fit_spline(route, an, no_timing_knots, max_refinements=0, fallback=False)


def test_bad_limits() -> None:
    with pytest.raises(SplineError, match="v_max_mps"):
        MotionLimits(v_max_mps=0.0)
    with pytest.raises(SplineError, match="turn_time_s"):
        MotionLimits(turn_time_s=-1.0)


def test_fallback_when_the_refinements_run_out() -> None:
    free = np.zeros((200, 200), dtype=np.bool_)
    free[10:40, 10:190] = True  # the L-shaped corridor of the test above
    free[10:190, 160:190] = True
    an = area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)
    points = np.array([[2.0, 2.5], [17.5, 2.5], [17.5, 18.0]])
    route = Route(
        mode="fast",
        start_m=(2.0, 2.5),
        goal_m=(17.5, 18.0),
        polyline_m=points,
        waypoints_m=points,
        length_m=float(np.hypot(*np.diff(points, axis=0).T).sum()),
        complexity=0.0,
        edge_cost=0.0,
        turn_cost=0.0,
        min_clearance_m=1.0,
        edges=(),
    )
    assert an.covers_line(points)
    limits = MotionLimits(v_max_mps=30.0, accel_mps2=1.0)
    with pytest.raises(SplineError):
        fit_spline(route, an, limits, max_refinements=0, fallback=False)
    path = fit_spline(route, an, limits, max_refinements=0)
    assert path.fallback in ("dense_knots", "polyline")
    if path.fallback == "dense_knots":
        assert an.contains_points(path.points_m).all()
    assert np.allclose(path.points_m[-1], points[-1])
