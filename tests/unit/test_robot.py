"""Simulated robot: kinematics eq (2), stop at contact, start poses, seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from corridor.maps import load_workspace
from corridor.traffic.robot import MoveOrder, Pose, SimRobot, disc_collides, robot_seed, start_poses
from corridor.traffic.sonar import SonarConfig
from corridor.traffic.world import Workspace


def room() -> Workspace:
    occupied = np.zeros((20, 40), dtype=np.bool_)  # 0.5 m cells: 20 m × 10 m
    occupied[0, :] = occupied[-1, :] = occupied[:, 0] = occupied[:, -1] = True
    occupied[:, 30] = True  # a wall whose face is at x = 15 m
    return Workspace(name="room", occupied=occupied, resolution_m=0.5)


def robot(pose: Pose, *, seed: int = 0) -> SimRobot:
    return SimRobot(workspace=room(), pose=pose, sonar=SonarConfig(), radius_m=0.25, seed=seed)


def test_move_follows_eq_2_and_turns_to_the_direction() -> None:
    bot = robot(Pose(x_m=3.0, y_m=4.0, heading_rad=0.0))
    outcome = bot.move(MoveOrder(direction_rad=math.radians(30.0), distance_m=2.0))
    assert not outcome.contact
    assert outcome.travelled_m == pytest.approx(2.0)
    assert outcome.pose.x_m == pytest.approx(3.0 + 2.0 * math.cos(math.radians(30.0)))
    assert outcome.pose.y_m == pytest.approx(4.0 + 2.0 * math.sin(math.radians(30.0)))
    assert outcome.pose.heading_rad == pytest.approx(math.radians(30.0))
    assert bot.pose == outcome.pose


def test_robot_stops_at_contact_with_a_true_obstacle() -> None:
    bot = robot(Pose(x_m=12.0, y_m=5.0, heading_rad=0.0))
    outcome = bot.move(MoveOrder(direction_rad=0.0, distance_m=5.0))  # the wall face is 3 m ahead
    assert outcome.contact
    assert outcome.pose.x_m == pytest.approx(15.0 - 0.25, abs=1e-4)
    assert outcome.travelled_m == pytest.approx(3.0 - 0.25, abs=1e-4)
    assert not disc_collides(room(), np.array([outcome.pose.x_m]), np.array([outcome.pose.y_m]), 0.25)[0]
    # Pressing on does not move it through the wall.
    again = bot.move(MoveOrder(direction_rad=0.0, distance_m=1.0))
    assert again.contact and again.travelled_m == pytest.approx(0.0, abs=1e-4)


def test_zero_move_only_turns() -> None:
    bot = robot(Pose(x_m=5.0, y_m=5.0, heading_rad=0.0))
    outcome = bot.move(MoveOrder(direction_rad=math.pi / 2, distance_m=0.0))
    assert not outcome.contact and outcome.travelled_m == 0.0
    assert (outcome.pose.x_m, outcome.pose.y_m) == (5.0, 5.0)
    assert outcome.pose.heading_rad == pytest.approx(math.pi / 2)


def test_bad_orders_are_rejected() -> None:
    with pytest.raises(ValueError, match="distance"):
        MoveOrder(direction_rad=0.0, distance_m=-1.0)
    with pytest.raises(ValueError, match="finite"):
        MoveOrder(direction_rad=math.nan, distance_m=1.0)


def test_disc_collision_is_exact_for_squares() -> None:
    ws = room()  # wall cells at x in [15, 15.5)
    assert not disc_collides(ws, np.array([14.74]), np.array([5.0]), 0.25)[0]
    assert disc_collides(ws, np.array([14.76]), np.array([5.0]), 0.25)[0]


def test_scan_is_seeded_per_robot() -> None:
    pose = Pose(x_m=5.0, y_m=5.0, heading_rad=0.0)
    a, b, c = robot(pose, seed=1).scan(), robot(pose, seed=1).scan(), robot(pose, seed=2).scan()
    assert a.shape == (16,)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_robot_seeds_are_deterministic_and_distinct() -> None:
    assert robot_seed(0, 0) == robot_seed(0, 0)
    seeds = {robot_seed(s, i) for s in range(3) for i in range(6)}
    assert len(seeds) == 18


def test_start_poses_are_deterministic_free_and_apart() -> None:
    ws = load_workspace("hall")
    poses = start_poses(ws, n_agents=6, seed=4, radius_m=0.25)
    assert poses == start_poses(ws, n_agents=6, seed=4, radius_m=0.25)
    assert poses != start_poses(ws, n_agents=6, seed=5, radius_m=0.25)
    xs, ys = np.array([p.x_m for p in poses]), np.array([p.y_m for p in poses])
    assert not disc_collides(ws, xs, ys, 0.25 + ws.resolution_m).any()
    gaps = np.hypot(xs[:, None] - xs[None, :], ys[:, None] - ys[None, :]) + np.eye(6) * 1e9
    assert gaps.min() > 2 * 0.25
    assert all(p.heading_rad == 0.0 for p in poses)


def test_start_poses_fail_clearly_when_there_is_no_room() -> None:
    occupied = np.ones((5, 5), dtype=np.bool_)
    occupied[2, 2] = False
    ws = Workspace(name="cell", occupied=occupied, resolution_m=0.1)
    with pytest.raises(ValueError, match="no free cell leaves room"):
        start_poses(ws, n_agents=1, seed=0, radius_m=0.25)


def test_a_fleet_larger_than_the_open_floor_starts_in_the_one_cell_aisles() -> None:
    """warehouse-10-20-10-2-1 has few cells a cell away from every wall: 300 robots did not fit
    there and every agent process of the 300-agent bench row died ("no room for 300 robots")."""
    from corridor.traffic.mapgen import as_workspace, movingai_warehouse

    workspace = as_workspace(movingai_warehouse(), name="warehouse-10-20-10-2-1", resolution_m=1.0)
    poses = start_poses(workspace, n_agents=300, seed=0, radius_m=0.25)
    xy = np.array([(p.x_m, p.y_m) for p in poses])
    assert len(poses) == 300
    gaps = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1]) + np.eye(300) * 1e9
    assert gaps.min() >= 2 * 0.25  # no two bodies overlap
    cells = np.floor(xy).astype(int)
    assert workspace.free[cells[:, 1], cells[:, 0]].all()  # every one on a free cell
