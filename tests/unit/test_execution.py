"""traffic.execution: lateness on a plan and separation of executed tracks, by hand."""

from __future__ import annotations

import math

import numpy as np

from corridor.traffic.execution import match_on_plan, min_separation


def straight_plan() -> tuple[np.ndarray, np.ndarray]:
    times = np.arange(11, dtype=np.float64)  # 1 m/s along x from 0 to 10
    points = np.column_stack([times, np.zeros(11)])
    return times, points


def test_on_time_agent_is_not_late() -> None:
    times, points = straight_plan()
    match = match_on_plan(times, points, (4.0, 0.0), 4.0)
    assert match.index == 4 and match.lateness_s == 0.0 and match.distance_m == 0.0


def test_agent_behind_schedule_is_late_by_the_gap() -> None:
    times, points = straight_plan()
    match = match_on_plan(times, points, (3.0, 0.1), 7.5)
    assert match.index == 3
    assert math.isclose(match.lateness_s, 4.5)
    assert math.isclose(match.distance_m, 0.1)


def test_matching_never_goes_backwards() -> None:
    # a route out and back: position (2, 0) is passed at t=2 and t=8
    xs = np.array([0, 1, 2, 3, 4, 5, 4, 3, 2, 1, 0], dtype=np.float64)
    times = np.arange(11, dtype=np.float64)
    points = np.column_stack([xs, np.zeros(11)])
    early = match_on_plan(times, points, (2.0, 0.0), 2.0)
    assert early.index == 2
    late_leg = match_on_plan(times, points, (2.0, 0.0), 8.0, from_index=6)
    assert late_leg.index == 8 and late_leg.lateness_s == 0.0


def test_parked_agent_on_repeated_samples_is_on_time() -> None:
    times = np.array([0.0, 1.0, 2.0, 3.0])
    points = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    assert match_on_plan(times, points, (1.0, 0.0), 3.0).lateness_s == 0.0


def test_separation_of_crossing_tracks() -> None:
    t = np.linspace(0.0, 10.0, 101)
    # a moves along x at y=0, b along y at x=5: at t=5 both are at (5, 0)... offset b by 1 m
    a = (t, t.copy(), np.zeros_like(t))
    b = (t, np.full_like(t, 5.0), t - 5.0 + 1.0)
    sep = min_separation({"a": a, "b": b}, {"a": 0.3, "b": 0.3}, dt_s=0.01)
    # distance^2 = (t-5)^2 + (t-4)^2, minimal at t=4.5: sqrt(0.5) ~ 0.7071
    assert math.isclose(sep.margin_m, math.sqrt(0.5) - 0.6, abs_tol=1e-3)
    assert sep.agents == ("a", "b") and math.isclose(sep.t_s, 4.5, abs_tol=0.02)


def test_overlap_is_negative_and_single_track_is_infinite() -> None:
    t = np.array([0.0, 1.0])
    same = (t, np.zeros(2), np.zeros(2))
    assert min_separation({"a": same, "b": same}, {"a": 0.5, "b": 0.5}).margin_m == -1.0
    assert min_separation({"a": same}, {"a": 0.5}).margin_m == math.inf
