"""The validator finds constructed conflicts of every kind and nothing in clean solutions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from corridor.traffic.occupancy import Reservation
from corridor.traffic.validate import Trajectory, validate, validate_grid_paths


def _r(segment: int | str, agent: str, t_in: float, t_out: float) -> Reservation:
    return Reservation(segment_id=segment, agent_id=agent, plan_id=agent, t_in_s=t_in, t_out_s=t_out)


def test_overlapping_windows_on_one_segment() -> None:
    found = validate([_r("s", "a", 0, 2), _r("s", "b", 1, 3), _r("t", "c", 1, 3)])
    assert [(c.kind, c.agent_a, c.agent_b, c.segment_id) for c in found] == [("overlap", "a", "b", "s")]
    assert validate([_r("s", "a", 0, 2), _r("s", "b", 2, 3)]) == []  # hand-over at t = 2
    assert len(validate([_r("s", "a", 0, 2), _r("s", "b", 2.2, 3)], headway_s=0.5)) == 1
    assert len(validate([_r("s", "a", 5, math.inf), _r("s", "b", 100, 101)])) == 1  # parked agent crossed


def test_conflicting_segments_count_as_one_zone() -> None:
    rows = [_r("j/north", "a", 0, 2), _r("j/east", "b", 1, 3)]
    assert validate(rows) == []
    zone = {"j/north": ["j/east"], "j/east": ["j/north"]}
    found = validate(rows, conflicting=lambda s: zone.get(str(s), []))
    assert len(found) == 1 and found[0].kind == "overlap"


def test_swap_of_two_segments_at_one_instant() -> None:
    rows = [_r(1, "a", 0, 1), _r(2, "a", 1, math.inf), _r(2, "b", 0, 1), _r(1, "b", 1, math.inf)]
    found = validate(rows)
    assert [c.kind for c in found] == ["swap"] and found[0].t_s == pytest.approx(1.0)
    # Following (b enters 2 as a leaves it for 3) is not a swap.
    rows = [_r(2, "a", 0, 1), _r(3, "a", 1, math.inf), _r(1, "b", 0, 1), _r(2, "b", 1, math.inf)]
    assert validate(rows) == []


def test_continuous_separation_between_sampled_points() -> None:
    # Two agents cross at (5, 0) at t = 5 moving on perpendicular lines; knots only at 0 and 10.
    a = Trajectory(t_s=np.array([0.0, 10.0]), xy_m=np.array([[0.0, 0.0], [10.0, 0.0]]))
    b = Trajectory(t_s=np.array([0.0, 10.0]), xy_m=np.array([[5.0, -5.0], [5.0, 5.0]]))
    found = validate([], trajectories={"a": a, "b": b}, radii_m={"a": 0.3, "b": 0.3})
    assert len(found) == 1 and found[0].kind == "separation"
    assert found[0].t_s == pytest.approx(5.0) and found[0].distance_m == pytest.approx(0.0, abs=1e-9)
    # b one second later: closest approach sqrt(0.5^2 + 0.5^2) * ... check against the radii sum.
    late = Trajectory(t_s=np.array([1.0, 11.0]), xy_m=np.array([[5.0, -5.0], [5.0, 5.0]]))
    # relative motion: d(t) = (t - 5, 4 - (t - 1)) -> min |d| = 1/sqrt(2) at t = 5
    assert validate([], trajectories={"a": a, "b": late}, radii_m={"a": 0.3, "b": 0.3}) == []
    found = validate([], trajectories={"a": a, "b": late}, radii_m={"a": 0.4, "b": 0.4})
    assert len(found) == 1 and found[0].distance_m == pytest.approx(1 / math.sqrt(2))
    # An agent parked at its end point is still an obstacle afterwards.
    parked = Trajectory(t_s=np.array([0.0]), xy_m=np.array([[9.0, 0.0]]))
    assert len(validate([], trajectories={"a": a, "p": parked}, radii_m={"a": 0.3, "p": 0.3})) == 1
    with pytest.raises(ValueError):
        validate([], trajectories={"a": a}, radii_m={})


def test_grid_paths_vertex_swap_and_bad_moves() -> None:
    clean = [np.array([[0, 0], [1, 0], [2, 0]]), np.array([[0, 1], [0, 1], [1, 1]])]
    assert validate_grid_paths(clean) == []
    vertex = [np.array([[0, 0], [1, 0]]), np.array([[2, 0], [1, 0]])]
    assert [c.kind for c in validate_grid_paths(vertex)] == ["overlap"]
    swap = [np.array([[0, 0], [1, 0]]), np.array([[1, 0], [0, 0]])]
    assert [c.kind for c in validate_grid_paths(swap)] == ["swap"]
    follow = [np.array([[1, 0], [2, 0]]), np.array([[0, 0], [1, 0]])]
    assert validate_grid_paths(follow) == []
    parked_then_crossed = [np.array([[1, 0]]), np.array([[0, 0], [0, 1], [0, 1], [1, 1], [1, 0]])]
    assert [c.kind for c in validate_grid_paths(parked_then_crossed)] == ["overlap"]
    jump = [np.array([[0, 0], [2, 0]])]
    assert [c.detail for c in validate_grid_paths(jump)] == ["jump"]
    blocked = np.zeros((2, 3), dtype=np.bool_)
    blocked[0, 1] = True
    assert [c.detail for c in validate_grid_paths(clean, blocked=blocked)] == ["blocked"]


def test_an_agent_that_is_not_parked_is_gone_after_its_last_point() -> None:
    a = Trajectory(t_s=np.array([0.0, 10.0]), xy_m=np.array([[0.0, 0.0], [10.0, 0.0]]))
    gone = Trajectory(t_s=np.array([0.0, 1.0]), xy_m=np.array([[9.0, 1.0], [9.0, 0.0]]), parked=False)
    assert validate([], trajectories={"a": a, "g": gone}, radii_m={"a": 0.3, "g": 0.3}) == []
    stays = Trajectory(t_s=np.array([0.0, 1.0]), xy_m=np.array([[9.0, 1.0], [9.0, 0.0]]))
    assert len(validate([], trajectories={"a": a, "s": stays}, radii_m={"a": 0.3, "s": 0.3})) == 1
