"""Exploration: determinism, coverage growth, the move rules (eq 14 and the range rule), the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from corridor.maps import load_workspace
from corridor.traffic.exploration import (
    ExplorationConfig,
    ExplorationSession,
    ScanRecord,
    Strategy,
    run_exploration,
)
from corridor.traffic.geometry import wrap_angle
from corridor.traffic.robot import MoveOrder, Pose, SimRobot, robot_seed, start_poses
from corridor.traffic.world import Workspace


@pytest.fixture(scope="module")
def hall() -> Workspace:
    return load_workspace("hall")


def test_same_seed_same_map_other_seed_other_map(hall: Workspace) -> None:
    config = ExplorationConfig(n_agents=3, steps=6, seed=11)
    a, b = run_exploration(hall, config), run_exploration(hall, config)
    assert np.array_equal(a.snapshot.u, b.snapshot.u, equal_nan=True)
    assert a.trajectories == b.trajectories
    c = run_exploration(hall, ExplorationConfig(n_agents=3, steps=6, seed=12))
    assert not np.array_equal(a.snapshot.u, c.snapshot.u, equal_nan=True)


def test_coverage_grows_and_the_budget_ends_the_loop(hall: Workspace) -> None:
    config = ExplorationConfig(n_agents=4, steps=10, seed=0)
    result = run_exploration(hall, config)
    coverage = [r.coverage for r in result.reports]
    assert [r.step for r in result.reports] == list(range(len(result.reports)))
    assert all(later >= earlier - 1e-12 for earlier, later in zip(coverage, coverage[1:], strict=False))
    assert coverage[-1] > 2 * coverage[0]
    assert result.finished_by == "budget" and result.move_rounds == 10
    assert result.n_scans == 4 * 11
    assert all(len(poses) == 11 for poses in result.trajectories.values())
    assert len(result.rounds) == 11 and result.rounds[-1].u.dtype == np.float32


def test_table1_reaches_the_targets_in_process(hall: Workspace) -> None:
    result = run_exploration(hall, ExplorationConfig())  # 6 agents, 40 steps, d_m 8, η 1/600, λ 1
    assert result.metrics.coverage >= 0.8
    assert result.metrics.free_space_iou >= 0.8
    assert math.isfinite(result.metrics.pf_rms_error) and result.metrics.pf_rms_error > 0


@pytest.mark.parametrize("strategy", list(Strategy))
def test_moves_respect_range_and_other_agents(hall: Workspace, strategy: Strategy) -> None:
    config = ExplorationConfig(n_agents=6, steps=8, strategy=strategy, seed=3)
    session = ExplorationSession(
        width_cells=hall.width_cells,
        height_cells=hall.height_cells,
        resolution_m=hall.resolution_m,
        config=config,
    )
    poses = start_poses(hall, n_agents=6, seed=3, radius_m=config.robot_radius_m)
    robots = {
        f"r{i + 1}": SimRobot(
            workspace=hall, pose=p, sonar=config.sonar, radius_m=config.robot_radius_m, seed=robot_seed(3, i)
        )
        for i, p in enumerate(poses)
    }
    scans = {agent_id: bot.scan() for agent_id, bot in robots.items()}
    session.fold_round(
        [ScanRecord(agent_id=a, pose=robots[a].pose, ranges_m=scans[a], contact=False) for a in robots]
    )
    sector = 2 * math.pi / 16
    moved = 0.0
    while not session.done:
        current = {a: bot.pose for a, bot in robots.items()}
        orders = session.next_moves(current)
        assert sorted(orders) == sorted(robots)
        for agent_id, order in orders.items():
            pose = current[agent_id]
            sensor = round(wrap_angle(order.direction_rad - pose.heading_rad) / sector) % 16
            assert order.distance_m <= scans[agent_id][sensor] - config.robot_radius_m + 1e-9
            assert order.distance_m <= config.d_m_cells * hall.resolution_m + 1e-9
            if order.distance_m == 0:
                continue
            for other_id, other in current.items():
                if other_id == agent_id:
                    continue
                bearing = math.atan2(other.y_m - pose.y_m, other.x_m - pose.x_m)
                near = math.hypot(other.x_m - pose.x_m, other.y_m - pose.y_m) <= 2 * config.d_m_cells * 0.5
                in_sector = abs(wrap_angle(bearing - order.direction_rad)) <= sector / 2
                assert not (near and in_sector), f"{agent_id} moves into the sector holding {other_id}"
        records = []
        for agent_id, bot in robots.items():
            outcome = bot.move(orders[agent_id])
            moved += outcome.travelled_m
            scans[agent_id] = bot.scan()
            records.append(
                ScanRecord(
                    agent_id=agent_id, pose=outcome.pose, ranges_m=scans[agent_id], contact=outcome.contact
                )
            )
        session.fold_round(records)
    assert session.step == config.steps + 1
    assert moved > 0


def test_a_sector_holding_another_agent_is_excluded() -> None:
    config = ExplorationConfig(n_agents=2, steps=5)
    session = ExplorationSession(width_cells=40, height_cells=40, resolution_m=0.5, config=config)
    a = Pose(x_m=10.0, y_m=10.0, heading_rad=0.0)
    b = Pose(x_m=12.0, y_m=10.0, heading_rad=0.0)  # 2 m due east of a
    ranges = np.full(16, 10.0)
    ranges[8] = 9.5  # west is (slightly) closer: the map alone would not forbid east
    session.fold_round(
        [
            ScanRecord(agent_id="a", pose=a, ranges_m=ranges, contact=False),
            ScanRecord(agent_id="b", pose=b, ranges_m=ranges, contact=False),
        ]
    )
    for _ in range(3):
        order = session.next_moves({"a": a})["a"]
        assert order.distance_m == 0 or abs(wrap_angle(order.direction_rad)) > math.pi / 16


def test_a_blocked_agent_stays_put() -> None:
    config = ExplorationConfig(n_agents=1, steps=3)
    session = ExplorationSession(width_cells=20, height_cells=20, resolution_m=0.5, config=config)
    pose = Pose(x_m=5.0, y_m=5.0, heading_rad=0.0)
    session.fold_round([ScanRecord(agent_id="r1", pose=pose, ranges_m=np.full(16, 0.3), contact=True)])
    order = session.next_moves({"r1": pose})["r1"]
    assert order == MoveOrder(direction_rad=0.0, distance_m=0.0)


def test_fold_order_does_not_matter_and_duplicates_are_refused() -> None:
    config = ExplorationConfig(n_agents=2)
    scans = [
        ScanRecord(
            agent_id="r2",
            pose=Pose(x_m=6.0, y_m=5.0, heading_rad=0.0),
            ranges_m=np.full(16, 3.0),
            contact=False,
        ),
        ScanRecord(
            agent_id="r1",
            pose=Pose(x_m=4.0, y_m=5.0, heading_rad=0.0),
            ranges_m=np.full(16, 2.0),
            contact=False,
        ),
    ]
    one = ExplorationSession(width_cells=20, height_cells=20, resolution_m=0.5, config=config)
    two = ExplorationSession(width_cells=20, height_cells=20, resolution_m=0.5, config=config)
    one.fold_round(scans)
    two.fold_round(scans[::-1])
    assert np.array_equal(one.snapshot().u, two.snapshot().u, equal_nan=True)
    with pytest.raises(ValueError, match="two scans of one agent"):
        one.fold_round([scans[0], scans[0]])


def test_a_small_closed_room_is_explored_before_the_budget() -> None:
    occupied = np.zeros((16, 16), dtype=np.bool_)
    occupied[0, :] = occupied[-1, :] = occupied[:, 0] = occupied[:, -1] = True
    room = Workspace(name="room", occupied=occupied, resolution_m=0.5)
    result = run_exploration(room, ExplorationConfig(n_agents=2, steps=30))
    assert result.finished_by == "explored"
    assert result.move_rounds < 30
    assert result.metrics.coverage > 0.9
