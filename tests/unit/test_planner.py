"""SIPP and prioritised planning against the occupancy table (generic planner and grid kernel)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from corridor.traffic.grid import GridGraph, ScenarioTask, random_tasks, solve_grid_mapf
from corridor.traffic.occupancy import OccupancyTable, Reservation
from corridor.traffic.planner import Request, plan_prioritized, plan_sipp
from corridor.traffic.validate import validate, validate_grid_paths


def _open_grid(width: int, height: int) -> GridGraph:
    return GridGraph(np.zeros((height, width), dtype=np.bool_))


def test_single_agent_on_an_empty_table_takes_the_shortest_path() -> None:
    graph = _open_grid(6, 4)
    table = OccupancyTable()
    plan = plan_sipp(graph, table, agent_id="a", start=0, goal=3 * 6 + 5, t_start_s=0.0, speed=1.0)
    assert plan is not None and plan.arrival_s == 8.0  # Manhattan distance (5, 3)
    assert plan.windows[-1][2] == math.inf and plan.parked
    assert [w[1] for w in plan.windows] == [float(k) for k in range(9)]  # no waiting


def test_sipp_waits_for_a_crossing_agent_instead_of_colliding() -> None:
    # A 1-wide corridor 0..4; agent b passes through cell 2 during [2, 3).
    graph = GridGraph(np.zeros((1, 5), dtype=np.bool_))
    table = OccupancyTable()
    table.reserve_plan("b", "pb", [(2, 2.0, 3.0)])
    plan = plan_sipp(graph, table, agent_id="a", start=0, goal=4, t_start_s=0.0, speed=1.0)
    assert plan is not None
    rows = [Reservation(segment_id=s, agent_id="a", plan_id="a", t_in_s=i, t_out_s=o) for s, i, o in plan.windows]
    rows += table.reservations()
    assert validate(rows) == []
    # a reaches cell 2 at t = 2 at the earliest, when b holds it: it waits one step in cell 1.
    assert plan.arrival_s == 5.0
    assert plan.windows[1] == (1, 1.0, 3.0)


def test_goal_held_forever_is_never_crossed() -> None:
    # 3 rows x 5 columns; a parks on the middle cell of row 1; b crosses row 1 from left to right.
    blocked = np.zeros((3, 5), dtype=np.bool_)
    graph = GridGraph(blocked)
    table = OccupancyTable()
    a = plan_sipp(graph, table, agent_id="a", start=2, goal=1 * 5 + 2, t_start_s=0.0, speed=1.0)
    assert a is not None
    table.reserve_plan("a", "a", a.windows)
    b = plan_sipp(graph, table, agent_id="b", start=1 * 5 + 0, goal=1 * 5 + 4, t_start_s=0.0, speed=1.0)
    assert b is not None
    held_from = a.arrival_s
    assert all(not (s == 7 and t_out > held_from) for s, _t_in, t_out in b.windows)
    assert b.arrival_s > 4.0  # had to go around
    # In a 1-wide corridor the parked agent seals the way: no plan at all.
    corridor = GridGraph(np.zeros((1, 5), dtype=np.bool_))
    table = OccupancyTable()
    table.reserve_plan("a", "a", [(2, 0.0, math.inf)])
    assert plan_sipp(corridor, table, agent_id="b", start=0, goal=4, t_start_s=0.0, speed=1.0) is None
    # ... and the grid kernel agrees.
    tasks = [
        ScenarioTask(start_x=1, start_y=0, goal_x=2, goal_y=0),
        ScenarioTask(start_x=0, start_y=0, goal_x=4, goal_y=0),
    ]
    result = solve_grid_mapf(corridor, tasks, order=[0, 1], time_limit_s=1.0)
    assert not result.solved or all(
        not (int(c) == corridor.cell(2, 0) and t > 0)
        for c, t in zip(result.waypoint_cells[1], result.waypoint_steps[1], strict=True)
    )


def test_swap_in_a_corridor_is_refused() -> None:
    # b goes 2 -> 1 arriving at t = 1; a wants 1 -> 2 at the same time.
    graph = GridGraph(np.zeros((1, 3), dtype=np.bool_))
    table = OccupancyTable()
    table.reserve_plan("b", "pb", [(2, 0.0, 1.0), (1, 1.0, 2.0), (0, 2.0, math.inf)])
    plan = plan_sipp(graph, table, agent_id="a", start=1, goal=2, t_start_s=0.0, speed=1.0)
    assert plan is None or all(not (s == 2 and t_in == 1.0) for s, t_in, _ in plan.windows)


@pytest.mark.parametrize("seed", range(4))
def test_seeded_random_grid_instances_always_validate(seed: int) -> None:
    rng = np.random.default_rng(seed)
    blocked = rng.random((16, 16)) < 0.15
    graph = GridGraph(blocked)
    tasks = random_tasks(blocked, 30, seed=seed)
    result = solve_grid_mapf(graph, tasks, time_limit_s=10.0, seed=seed)
    assert result.solved
    paths = [result.positions(i) for i in range(len(tasks))]
    assert validate_grid_paths(paths, blocked=blocked) == []
    for path, task in zip(paths, tasks, strict=True):
        assert tuple(path[0]) == (task.start_x, task.start_y) and tuple(path[-1]) == (
            task.goal_x,
            task.goal_y,
        )
    assert result.sum_of_costs >= result.lower_bound
    # The same windows go into the general table without a conflict.
    table = OccupancyTable()
    for agent in range(len(tasks)):
        table.reserve_plan(f"a{agent}", f"a{agent}", result.windows(agent))
    assert validate(table.reservations()) == []


@pytest.mark.parametrize("seed", range(3))
def test_generic_prioritised_planner_validates_on_random_grids(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    blocked = rng.random((10, 10)) < 0.15
    graph = GridGraph(blocked)
    tasks = random_tasks(blocked, 12, seed=seed)
    requests = [
        Request(agent_id=f"a{i}", start=t.start_y * 10 + t.start_x, goal=t.goal_y * 10 + t.goal_x)
        for i, t in enumerate(tasks)
    ]
    table = OccupancyTable()
    result = plan_prioritized(graph, table, requests, time_limit_s=10.0, seed=seed)
    assert result.solved and len(result.plans) == len(requests)
    assert validate(table.reservations()) == []
    for request in requests:
        plan = result.plans[request.agent_id]
        assert plan.windows[0][0] == request.start and plan.windows[-1][0] == request.goal
        assert plan.windows[-1][2] == math.inf
        for (s0, _, out0), (s1, in1, _) in zip(plan.windows, plan.windows[1:], strict=False):
            assert out0 == in1 and s1 in graph.successors(s0)


def test_kernel_and_generic_sipp_agree_on_single_agent_costs() -> None:
    rng = np.random.default_rng(7)
    blocked = rng.random((12, 12)) < 0.2
    graph = GridGraph(blocked)
    for task in random_tasks(blocked, 8, seed=3):
        kernel = solve_grid_mapf(graph, [task], time_limit_s=5.0)
        start, goal = task.start_y * 12 + task.start_x, task.goal_y * 12 + task.goal_x
        plan = plan_sipp(graph, OccupancyTable(), agent_id="a", start=start, goal=goal, t_start_s=0.0, speed=1.0)
        assert plan is not None and kernel.solved
        assert plan.arrival_s == kernel.sum_of_costs == kernel.lower_bound


def test_failed_multi_plan_leaves_no_reservation() -> None:
    # Two agents whose goals are each other's only way out of a dead end cannot both park.
    corridor = GridGraph(np.zeros((1, 3), dtype=np.bool_))
    table = OccupancyTable()
    table.reserve_plan("x", "px", [(1, 0.0, math.inf)])  # someone parked in the middle
    requests = [Request(agent_id="a", start=0, goal=2), Request(agent_id="b", start=2, goal=0)]
    result = plan_prioritized(corridor, table, requests, time_limit_s=1.0)
    assert not result.solved and result.failure
    assert [r.agent_id for r in table.reservations()] == ["x"]
