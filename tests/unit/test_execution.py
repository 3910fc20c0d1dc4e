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


def _random_fleet(n: int, seed: int, *, spread_m: float) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """n agents stepping between 1 m cells at 1 m/s (or standing) for 60 s, reported at 10 Hz."""
    rng = np.random.default_rng(seed)
    fleet = {}
    for i in range(n):
        t = np.arange(0.0, 60.0, 0.1) + rng.uniform(0.0, 0.1)
        moves = rng.integers(-1, 2, size=(len(t) // 10 + 1, 2)) * (rng.random((len(t) // 10 + 1, 1)) < 0.5)
        xy = np.cumsum(np.repeat(moves, 10, axis=0)[: len(t)] * 0.1, axis=0) + rng.uniform(0.0, spread_m, 2)
        fleet[f"a{i:02d}"] = (t, xy[:, 0], xy[:, 1])
    return fleet


def test_the_separation_of_a_large_fleet_by_neighbours_is_that_of_every_pair(monkeypatch) -> None:
    # 300 agents took the host's validator seconds, every pair compared at every sample; above
    # PAIRWISE_UP_TO agents only positions in neighbouring cells are: the same minimum, checked
    # against every pair here (dense and sparse fleets, and different radii)
    import corridor.traffic.execution as execution

    for seed, spread in ((1, 12.0), (2, 40.0), (3, 400.0)):
        fleet = _random_fleet(40, seed, spread_m=spread)
        radii = {a: 0.2 + 0.1 * (i % 3) for i, a in enumerate(sorted(fleet))}
        fast = min_separation(fleet, radii)
        monkeypatch.setattr(execution, "PAIRWISE_UP_TO", 10_000)
        every = min_separation(fleet, radii)
        monkeypatch.undo()
        assert math.isclose(fast.margin_m, every.margin_m, abs_tol=1e-9), (seed, fast, every)


def test_the_separation_conflicts_of_a_large_fleet_are_those_of_every_pair(monkeypatch) -> None:
    import corridor.traffic.validate as validate_module
    from corridor.traffic.validate import Trajectory, validate

    for seed, spread in ((4, 15.0), (5, 60.0)):
        fleet = _random_fleet(40, seed, spread_m=spread)
        tracks = {a: Trajectory(t_s=t, xy_m=np.column_stack([x, y]), parked=(i % 2 == 0), waiting_before=False)
                  for i, (a, (t, x, y)) in enumerate(sorted(fleet.items()))}  # fmt: skip
        radii = {a: 0.25 for a in fleet}
        pruned = validate([], trajectories=tracks, radii_m=radii)
        monkeypatch.setattr(validate_module, "PRUNE_ABOVE", 10_000)
        every = validate([], trajectories=tracks, radii_m=radii)
        monkeypatch.undo()
        assert every  # the fleets are dense enough to have conflicts
        key = lambda c: (c.agent_a, c.agent_b)  # noqa: E731
        assert sorted(map(key, pruned)) == sorted(map(key, every))
        assert [c.t_s for c in sorted(pruned, key=key)] == [c.t_s for c in sorted(every, key=key)]
