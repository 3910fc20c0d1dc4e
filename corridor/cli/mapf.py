"""`corridor mapf --map X.map --scen Y.scen --agents N [--time-limit S] [--json] [--out FILE]`.

Multi-agent path finding on a MovingAI benchmark instance with the grid mode of the occupancy
table and the prioritised SIPP planner (DESIGN §3.7): the first N lines of the scenario, a cell per
segment, one time step per move, vertex and swap conflicts forbidden. The solution is committed to
an `OccupancyTable` (atomic per agent) and checked by the independent validator.

`--json` prints one JSON object as the last line: agents, solved, sum_of_costs, lower_bound (sum of
shortest-path lengths), makespan, runtime_s (planning), conflicts (found by the validator), plus
restarts, repairs, expansions (SIPP states expanded), table_s (committing the windows to the
occupancy table), validate_s, and jit_load_s (loading the compiled kernel before the timed run;
the very first run on a machine compiles it).
`--out FILE` writes {"paths": [[[x, y], ...], ...]}: one path per agent in scenario order, x =
column and y = row as in the .scen file, one position per step from t = 0 to arrival.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", required=True, type=Path, help="MovingAI .map file")
    parser.add_argument("--scen", required=True, type=Path, help="MovingAI .scen file (its first N tasks are used)")
    parser.add_argument("--agents", required=True, type=int, help="number of agents N")
    parser.add_argument("--time-limit", type=float, default=60.0, metavar="S", help="planning time limit, s (60)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the restart shuffles (0)")
    parser.add_argument(
        "--heuristic-weight",
        type=float,
        default=1.1,
        metavar="W",
        help="weighted-A* factor of each agent's SIPP search, 1 = exact (1.1)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    parser.add_argument("--out", type=Path, help="write the paths as JSON to this file")


def run(args: argparse.Namespace) -> int:
    from corridor.cli.main import UsageError
    from corridor.maps import read_movingai_grid, read_scen
    from corridor.traffic.grid import ScenarioError, check_tasks
    from corridor.traffic.world import WorkspaceError

    if args.agents < 1:
        raise UsageError(f"--agents must be at least 1, got {args.agents}")
    if not (args.time_limit > 0):
        raise UsageError(f"--time-limit must be positive, got {args.time_limit}")
    if not (1.0 <= args.heuristic_weight <= 4.0):
        raise UsageError(f"--heuristic-weight must be in [1, 4], got {args.heuristic_weight}")
    try:
        blocked = read_movingai_grid(args.map)
        tasks = read_scen(args.scen)
        if args.agents > len(tasks):
            raise UsageError(f"--agents {args.agents} is more than the {len(tasks)} tasks in {str(args.scen)!r}")
        tasks = tasks[: args.agents]
        check_tasks(blocked, tasks)
    except (WorkspaceError, ScenarioError) as error:
        raise UsageError(str(error)) from None
    if args.out is not None:
        from corridor.cli.checks import check_output_file

        check_output_file(args.out, flag="--out")
    summary = solve_and_check(
        blocked, tasks, time_limit_s=args.time_limit, seed=args.seed, out=args.out, weight=args.heuristic_weight
    )
    if args.json:
        print(json.dumps(summary))
    else:
        status = "solved" if summary["solved"] else f"NOT solved ({summary['failure']})"
        ratio = summary["sum_of_costs"] / summary["lower_bound"] if summary["lower_bound"] else float("nan")
        print(
            f"{summary['agents']} agents {status}: sum of costs {summary['sum_of_costs']} "
            f"({ratio:.3f} x lower bound {summary['lower_bound']}), makespan {summary['makespan']}, "
            f"planned in {summary['runtime_s']:.3f} s, {summary['conflicts']} conflicts, "
            f"{summary['restarts']} restarts"
        )
    return 0 if summary["solved"] and summary["conflicts"] == 0 else 1


def solve_and_check(
    blocked: Any, tasks: Any, *, time_limit_s: float, seed: int, out: Path | None = None, weight: float = 1.1
) -> dict[str, Any]:
    """Plans, commits to an occupancy table, validates; the summary of `--json` (shared with the bench)."""
    import time

    from corridor.traffic.grid import GridGraph, solve_grid_mapf, warm_up
    from corridor.traffic.occupancy import OccupancyTable
    from corridor.traffic.validate import validate_grid_paths

    jit_load_s = warm_up()
    graph = GridGraph(blocked)
    result = solve_grid_mapf(graph, tasks, time_limit_s=time_limit_s, seed=seed, heuristic_weight=weight)
    started = time.perf_counter()
    table = OccupancyTable()
    if result.solved:
        for agent in range(len(tasks)):
            table.reserve_plan(f"a{agent}", f"a{agent}", result.windows(agent))
    table_s = time.perf_counter() - started
    paths = [result.positions(agent) for agent in range(len(tasks))]
    started = time.perf_counter()
    conflicts = validate_grid_paths(paths, blocked=blocked) if result.solved else []
    ends_wrong = 0
    if result.solved:
        for path, task in zip(paths, tasks, strict=True):
            start, end = (int(path[0, 0]), int(path[0, 1])), (int(path[-1, 0]), int(path[-1, 1]))
            ends_wrong += start != (task.start_x, task.start_y) or end != (task.goal_x, task.goal_y)
    validate_s = time.perf_counter() - started
    if out is not None:
        out.write_text(json.dumps({"paths": [path.tolist() for path in paths]}))
    return {
        "agents": len(tasks),
        "solved": result.solved,
        "sum_of_costs": result.sum_of_costs,
        "lower_bound": result.lower_bound,
        "makespan": result.makespan,
        "runtime_s": round(result.runtime_s, 6),
        "conflicts": len(conflicts) + ends_wrong,
        "restarts": result.restarts,
        "repairs": result.repairs,
        "expansions": result.expansions,
        "table_s": round(table_s, 6),
        "validate_s": round(validate_s, 6),
        "jit_load_s": round(jit_load_s, 6),
        "failure": result.failure,
    }
