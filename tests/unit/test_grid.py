"""MovingAI scenario reading, generated instances and the grid graph."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from corridor.maps import read_scen
from corridor.traffic.grid import (
    GridGraph,
    ScenarioError,
    ScenarioTask,
    check_tasks,
    lower_bound,
    random_tasks,
    solve_grid_mapf,
    warehouse_grid,
)
from corridor.traffic.validate import validate_grid_paths

SCEN = "version 1\n0\tm.map\t4\t3\t0\t0\t3\t2\t5\n0\tm.map\t4\t3\t3\t0\t0\t2\t5.0\n"


def test_read_scen_and_check_tasks(tmp_path: Path) -> None:
    path = tmp_path / "m.scen"
    path.write_text(SCEN)
    tasks = read_scen(path)
    assert tasks == [
        ScenarioTask(start_x=0, start_y=0, goal_x=3, goal_y=2, optimal_length=5.0),
        ScenarioTask(start_x=3, start_y=0, goal_x=0, goal_y=2, optimal_length=5.0),
    ]
    blocked = np.zeros((3, 4), dtype=np.bool_)
    check_tasks(blocked, tasks)
    blocked[2, 3] = True  # row 2 = y 2, column 3 = x 3: the first goal
    with pytest.raises(ScenarioError, match=r"task 0: goal \(3, 2\) is a blocked cell"):
        check_tasks(blocked, tasks)
    with pytest.raises(ScenarioError, match="outside"):
        check_tasks(np.zeros((2, 2), dtype=np.bool_), tasks)
    with pytest.raises(ScenarioError, match="also another agent's start"):
        check_tasks(np.zeros((3, 4), dtype=np.bool_), [tasks[0], tasks[0]])


def test_read_scen_errors_name_file_and_line(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="does not exist"):
        read_scen(tmp_path / "missing.scen")
    bad = tmp_path / "bad.scen"
    bad.write_text("version 1\n0\tm.map\t4\t3\t0\t0\t3\n")
    with pytest.raises(ScenarioError, match="line 2: expected 9 fields"):
        read_scen(bad)
    bad.write_text("version 1\n0\tm.map\t4\t3\ta\t0\t3\t2\t5\n")
    with pytest.raises(ScenarioError, match="line 2: coordinates"):
        read_scen(bad)
    bad.write_text("version 1\n")
    with pytest.raises(ScenarioError, match="no task"):
        read_scen(bad)


def test_warehouse_grid_has_the_benchmark_shape() -> None:
    blocked = warehouse_grid()
    assert blocked.shape == (63, 161)
    assert blocked.sum() == 10 * 20 * 10  # 200 shelves of 10 x 1 cells
    _, components = ndimage.label(~blocked)
    assert components == 1


def test_random_tasks_are_distinct_and_connected() -> None:
    blocked = np.zeros((10, 10), dtype=np.bool_)
    blocked[:, 5] = True  # two halves; the right one (4 columns) is smaller
    tasks = random_tasks(blocked, 20, seed=3)
    assert tasks == random_tasks(blocked, 20, seed=3)
    assert len({(t.start_x, t.start_y) for t in tasks}) == 20
    assert len({(t.goal_x, t.goal_y) for t in tasks}) == 20
    assert all(t.start_x < 5 and t.goal_x < 5 for t in tasks)
    with pytest.raises(ScenarioError):
        random_tasks(blocked, 60, seed=0)


def test_grid_graph_neighbours_and_positions() -> None:
    blocked = np.array([[False, False, True], [False, False, False]])
    graph = GridGraph(blocked)
    assert graph.n_cells == 5 and graph.cell(2, 0) == -1 and graph.xy(graph.cell(2, 1)) == (2, 1)
    assert sorted(graph.successors(0)) == [1, 3]  # (0,0) -> (1,0) and (0,1)
    assert graph.heuristic_s(5, 1.0)[0] == 3.0  # (0,0) -> (2,1)
    tasks = [ScenarioTask(start_x=0, start_y=0, goal_x=2, goal_y=1)]
    result = solve_grid_mapf(graph, tasks)
    assert result.solved and result.sum_of_costs == 3 == lower_bound(graph, tasks)
    path = result.positions(0)
    assert path.tolist()[0] == [0, 0] and path.tolist()[-1] == [2, 1] and len(path) == 4


def test_corridor_with_a_pocket_costs_are_hand_computed() -> None:
    # Row 0: a corridor of 5 cells; row 1: one pocket under x = 3.
    blocked = np.ones((2, 5), dtype=np.bool_)
    blocked[0, :] = False
    blocked[1, 3] = False
    graph = GridGraph(blocked)
    tasks = [
        ScenarioTask(start_x=0, start_y=0, goal_x=4, goal_y=0),
        ScenarioTask(start_x=4, start_y=0, goal_x=0, goal_y=0),
    ]
    result = solve_grid_mapf(graph, tasks, time_limit_s=5.0)
    assert result.solved
    # Agent 0 (first on the tie) goes straight in 4; agent 1 ducks into the pocket at t = 2, leaves
    # it at t = 4 right behind agent 0 and arrives at t = 7.
    assert result.lower_bound == 8 and result.costs == [4, 7]
    assert result.positions(1).tolist() == [[4, 0], [3, 0], [3, 1], [3, 1], [3, 0], [2, 0], [1, 0], [0, 0]]
    # With the pocket in the middle neither order works for prioritised planning: alone it gives up
    # and says which agents are unplanned ...
    blocked[1, 3], blocked[1, 2] = True, False
    result = solve_grid_mapf(GridGraph(blocked), tasks, time_limit_s=0.2, fallback=False)
    assert not result.solved and "SIPP stopped" in result.failure and result.unplanned
    assert result.method == "" and result.initial_cost == -1
    # ... and the LaCAM fallback solves it: agent 1 ducks into the pocket at x = 2 (or 0 does).
    result = solve_grid_mapf(GridGraph(blocked), tasks, time_limit_s=5.0, max_restarts=2, lns_iterations=50)
    assert result.solved and result.method == "lacam+lns" and not result.unplanned
    assert result.sum_of_costs <= result.initial_cost and result.lns_iterations == 50
    paths = [result.positions(agent) for agent in range(2)]
    assert validate_grid_paths(paths, blocked=blocked) == []
    assert [p[0].tolist() for p in paths] == [[0, 0], [4, 0]] and [p[-1].tolist() for p in paths] == [[4, 0], [0, 0]]


def test_goal_walled_in_by_a_parked_agent_is_repaired_without_restart() -> None:
    # A 3 x 3 room with a dead-end corridor leaving it at (3, 1) and ending at (7, 1).
    blocked = np.ones((3, 8), dtype=np.bool_)
    blocked[:, :3] = False
    blocked[1, 3:] = False
    graph = GridGraph(blocked)
    tasks = [
        ScenarioTask(start_x=0, start_y=0, goal_x=3, goal_y=1),  # short: planned first, parks at the mouth
        ScenarioTask(start_x=0, start_y=2, goal_x=7, goal_y=1),  # its goal is then walled in
        ScenarioTask(start_x=1, start_y=1, goal_x=0, goal_y=1),  # shortest: planned before both
    ]
    result = solve_grid_mapf(graph, tasks, time_limit_s=5.0)
    assert result.solved and result.repairs == 1 and result.restarts == 0 and result.failed_agents == [1]
    # Agent 2's plan is kept; agent 1 now goes before agent 0, which enters the mouth right after
    # agent 1 passed it at t = 4.
    assert result.costs == [5, 8, 1] and result.lower_bound == 13
