"""LaCAM with PIBT and the LNS improvement on dense grids: complete where prioritised planning is
not, every solution conflict-free (independent validator) and no worse after LNS."""

from __future__ import annotations

import numpy as np
import pytest

from corridor.traffic import _grid_kernel as grid_kernel
from corridor.traffic.grid import GridGraph, ScenarioTask, random_tasks, solve_grid_mapf
from corridor.traffic.lacam import lacam, waypoints_of
from corridor.traffic.mapgen import aisle_warehouse, random_grid
from corridor.traffic.validate import validate_grid_paths


def _arrays(graph: GridGraph, tasks: list[ScenarioTask]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    starts = np.array([graph.cell(t.start_x, t.start_y) for t in tasks], dtype=np.int32)
    goals = np.array([graph.cell(t.goal_x, t.goal_y) for t in tasks], dtype=np.int32)
    h_rows = np.empty((len(tasks), graph.n_cells), dtype=np.int32)
    grid_kernel.bfs_many(goals, graph.nbr, h_rows)
    return starts, goals, h_rows


def _check_configs(graph: GridGraph, configs: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> None:
    assert (configs[0] == starts).all() and (configs[-1] == goals).all()
    for before, after in zip(configs[:-1], configs[1:], strict=True):
        assert len(set(after.tolist())) == len(after)  # no vertex conflict
        moved = before != after
        for agent in np.flatnonzero(moved):
            assert after[agent] in graph.nbr[before[agent]]  # one step to a neighbour
        for agent in np.flatnonzero(moved):  # no swap
            other = np.flatnonzero(before == after[agent])
            assert not (len(other) and after[other[0]] == before[agent])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lacam_solves_dense_random_grids(seed: int) -> None:
    blocked = random_grid(seed=seed, width_cells=16, height_cells=16, density=0.2)
    graph = GridGraph(blocked)
    tasks = random_tasks(blocked, graph.n_cells // 3, seed=seed)  # a third of the free cells
    starts, goals, h_rows = _arrays(graph, tasks)
    result = lacam(starts, goals, graph.nbr, h_rows, np.arange(len(tasks), dtype=np.int32), seed=seed)
    assert result.configs is not None, result.failure
    _check_configs(graph, result.configs, starts, goals)
    cells, steps = waypoints_of(result.configs, goals)
    for agent in range(len(tasks)):
        assert cells[agent][0] == starts[agent] and cells[agent][-1] == goals[agent] and steps[agent][0] == 0


def test_lacam_passes_agents_through_one_cell_aisles() -> None:
    blocked = aisle_warehouse(seed=0, shelf_columns=3, shelf_rows=4, margin_cells=2)
    graph = GridGraph(blocked)
    tasks = random_tasks(blocked, graph.n_cells // 2, seed=3)
    starts, goals, h_rows = _arrays(graph, tasks)
    result = lacam(starts, goals, graph.nbr, h_rows, np.arange(len(tasks), dtype=np.int32), seed=3)
    assert result.configs is not None, result.failure
    _check_configs(graph, result.configs, starts, goals)


def test_lacam_reports_an_unsolvable_instance() -> None:
    blocked = np.ones((1, 3), dtype=np.bool_)
    blocked[0, :] = False  # a 3-cell corridor: two agents cannot swap ends
    graph = GridGraph(blocked)
    tasks = [
        ScenarioTask(start_x=0, start_y=0, goal_x=2, goal_y=0),
        ScenarioTask(start_x=2, start_y=0, goal_x=0, goal_y=0),
    ]
    starts, goals, h_rows = _arrays(graph, tasks)
    result = lacam(starts, goals, graph.nbr, h_rows, np.arange(2, dtype=np.int32))
    assert result.configs is None and "no solution" in result.failure


def test_fallback_then_lns_keeps_the_solution_valid_and_no_worse() -> None:
    blocked = random_grid(seed=4, width_cells=20, height_cells=20, density=0.15)
    graph = GridGraph(blocked)
    tasks = random_tasks(blocked, graph.n_cells // 3, seed=4)
    # max_restarts=0: straight to the fallback, so the LNS part is exercised for sure.
    result = solve_grid_mapf(graph, tasks, time_limit_s=60.0, max_restarts=0, lns_iterations=300, seed=4)
    assert result.solved and result.method == "lacam+lns" and result.lns_iterations == 300
    assert result.lower_bound <= result.sum_of_costs <= result.initial_cost
    paths = [result.positions(agent) for agent in range(len(tasks))]
    assert validate_grid_paths(paths, blocked=blocked) == []
    for path, task in zip(paths, tasks, strict=True):
        assert path[0].tolist() == [task.start_x, task.start_y] and path[-1].tolist() == [task.goal_x, task.goal_y]
    again = solve_grid_mapf(graph, tasks, time_limit_s=60.0, max_restarts=0, lns_iterations=300, seed=4)
    assert again.sum_of_costs == result.sum_of_costs  # the iteration budget makes it repeatable
