"""`corridor mapf --map X.map --scen Y.scen --agents N [--time-limit S] [--json] [--out FILE]`.

Multi-agent path finding on a MovingAI benchmark instance with the grid mode of the occupancy
table and the prioritised SIPP planner (DESIGN §3.7): the first N lines of the scenario, a cell per
segment, one time step per move, vertex and swap conflicts forbidden. The solution is committed to
an `OccupancyTable` (atomic per agent) and checked by the independent validator.

When prioritised SIPP does not finish within `--sipp-share` of the time limit or `--max-restarts`
restarts, LaCAM (PIBT inside a configuration search) solves all agents and large-neighbourhood
search improves the result for `--lns-iterations` iterations or the rest of the time
(`traffic.grid`, `traffic.lacam`, `traffic.lns`). The iteration budgets make a run repeatable;
the time limit is the safety net.

`--json`: stdout is one JSON object: agents, solved, method ("sipp" | "lacam+lns"),
sum_of_costs, lower_bound (sum of shortest-path lengths), soc_over_lb, makespan,
initial_sum_of_costs / initial_s (the first complete solution), runtime_s (planning),
time_limit_s, conflicts (found by the validator; null when no check ran), unplanned (agent
indices without a path), restarts, repairs, lns_iterations, lns_accepted, expansions, graph_s,
table_s (committing the windows to the occupancy table), validate_s, jit_load_s (loading the
compiled kernels; the very first run on a machine compiles them), wall_s (the whole command,
map reading included), failure (null or what went wrong). An unsolved run has sum_of_costs,
makespan and conflicts null and exits 1.
`--out FILE` writes {"map", "scenario", "agents", "frame", "solved", "sum_of_costs", "makespan",
"unplanned", "paths": [[[x, y], ...] | null, ...]}: one path per agent in scenario order (null
when unplanned), x = column and y = row as in the .scen file, one position per step from t = 0
to arrival.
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
    parser.add_argument(
        "--time-limit", type=float, default=60.0, metavar="S", help="planning time limit, s (default: %(default)s)"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the restart shuffles, LaCAM and LNS (default: %(default)s)"
    )
    parser.add_argument(
        "--heuristic-weight",
        type=float,
        default=1.1,
        metavar="W",
        help="weighted-A* factor of each agent's SIPP search, 1 = exact (default: %(default)s)",
    )
    parser.add_argument(
        "--max-restarts",
        type=int,
        default=32,
        help="prioritised-SIPP restarts before the LaCAM fallback (default: %(default)s)",
    )
    parser.add_argument(
        "--sipp-share",
        type=float,
        default=0.2,
        help="share of the time limit prioritised SIPP may use before the fallback (default: %(default)s)",
    )
    parser.add_argument(
        "--lns-iterations",
        type=int,
        default=4000,
        help="LNS iterations after the fallback's first solution (default: %(default)s)",
    )
    parser.add_argument(
        "--no-fallback", action="store_true", help="prioritised SIPP only, no LaCAM + LNS (default: %(default)s)"
    )
    parser.add_argument(
        "--json", action="store_true", help="stdout is one JSON object, nothing else (default: %(default)s)"
    )
    parser.add_argument("--out", type=Path, help="write the paths as JSON to this file (default: %(default)s)")


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    from corridor.cli.main import UsageError
    from corridor.maps import read_movingai_grid, read_scen
    from corridor.traffic.grid import ScenarioError, check_tasks
    from corridor.traffic.world import WorkspaceError

    wall_started = time.perf_counter()
    if args.agents < 1:
        raise UsageError(f"--agents must be at least 1, got {args.agents}")
    if not (args.time_limit > 0):
        raise UsageError(f"--time-limit must be positive, got {args.time_limit}")
    if not (1.0 <= args.heuristic_weight <= 4.0):
        raise UsageError(f"--heuristic-weight must be in [1, 4], got {args.heuristic_weight}")
    if args.max_restarts < 0 or args.lns_iterations < 0:
        raise UsageError("--max-restarts and --lns-iterations must be >= 0")
    if not (0.0 <= args.sipp_share <= 1.0):
        raise UsageError(f"--sipp-share must be in [0, 1], got {args.sipp_share}")
    if args.out is not None:
        from corridor.cli.checks import check_output_file

        check_output_file(args.out, flag="--out")
    try:
        blocked = read_movingai_grid(args.map)
        tasks = read_scen(args.scen)
        if args.agents > len(tasks):
            raise UsageError(f"--agents {args.agents} is more than the {len(tasks)} tasks in {str(args.scen)!r}")
        tasks = tasks[: args.agents]
        check_tasks(blocked, tasks)
    except (WorkspaceError, ScenarioError) as error:
        raise UsageError(str(error)) from None
    summary, paths = solve_and_check(
        blocked,
        tasks,
        time_limit_s=args.time_limit,
        seed=args.seed,
        weight=args.heuristic_weight,
        max_restarts=args.max_restarts,
        sipp_share=args.sipp_share,
        lns_iterations=args.lns_iterations,
        fallback=not args.no_fallback,
    )
    if args.out is not None:
        document = {
            "map": str(args.map),
            "scenario": str(args.scen),
            "agents": len(tasks),
            "frame": "x = column, y = row (row 0 on top), as in the .scen file; one position per step from t = 0",
            "solved": summary["solved"],
            "sum_of_costs": summary["sum_of_costs"],
            "makespan": summary["makespan"],
            "unplanned": summary["unplanned"],
            # null for an unplanned agent: never an empty path that reads as planned
            "paths": [None if path is None else path.tolist() for path in paths],
        }
        try:
            args.out.write_text(json.dumps(document))
        except OSError as error:
            print(f"corridor mapf: error: --out: {error}", file=sys.stderr)
            summary["failure"] = summary["failure"] or f"--out not written: {error}"
            summary["out"] = None
        else:
            summary["out"] = str(args.out)
    summary["wall_s"] = round(time.perf_counter() - wall_started, 6)
    ok = summary["solved"] and summary["conflicts"] == 0 and summary.get("out", "") is not None
    if args.json:
        print(json.dumps(summary))
    else:
        if summary["solved"]:
            print(
                f"{summary['agents']} agents solved ({summary['method']}): sum of costs {summary['sum_of_costs']} "
                f"({summary['soc_over_lb']:.3f} x lower bound {summary['lower_bound']}; first solution "
                f"{summary['initial_sum_of_costs']} after {summary['initial_s']:.3f} s), makespan "
                f"{summary['makespan']}, planned in {summary['runtime_s']:.3f} s (wall {summary['wall_s']:.3f} s), "
                f"{summary['conflicts']} conflicts"
            )
        else:
            unplanned = summary["unplanned"]
            print(
                f"{summary['agents']} agents NOT solved: {summary['failure']}; {len(unplanned)} unplanned "
                f"(first: {', '.join(str(a) for a in unplanned[:10])}); wall {summary['wall_s']:.3f} s"
            )
    return 0 if ok else 1


def solve_and_check(
    blocked: Any,
    tasks: Any,
    *,
    time_limit_s: float,
    seed: int,
    weight: float = 1.1,
    max_restarts: int = 32,
    sipp_share: float = 0.2,
    lns_iterations: int = 4000,
    fallback: bool = True,
) -> tuple[dict[str, Any], list[Any]]:
    """Plans, commits to an occupancy table, validates: the summary of `--json` (shared with the
    bench) and the per-agent (T + 1, 2) positions (None for an unplanned agent).

    An unsolved run has `solved` false, `sum_of_costs` / `makespan` / `conflicts` null (no cost
    that reads as final, no check that did not run) and the unplanned agents listed."""
    import time

    from corridor.traffic.grid import GridGraph, solve_grid_mapf, warm_up
    from corridor.traffic.occupancy import OccupancyTable
    from corridor.traffic.validate import validate_grid_paths

    jit_load_s = warm_up()
    started = time.perf_counter()
    graph = GridGraph(blocked)
    graph_s = time.perf_counter() - started
    result = solve_grid_mapf(
        graph,
        tasks,
        time_limit_s=time_limit_s,
        seed=seed,
        heuristic_weight=weight,
        max_restarts=max_restarts,
        sipp_share=sipp_share,
        lns_iterations=lns_iterations,
        fallback=fallback,
    )
    started = time.perf_counter()
    table = OccupancyTable()
    if result.solved:
        for agent in range(len(tasks)):
            table.reserve_plan(f"a{agent}", f"a{agent}", result.windows(agent))
    table_s = time.perf_counter() - started
    unplanned = set(result.unplanned)
    paths = [None if agent in unplanned else result.positions(agent) for agent in range(len(tasks))]
    started = time.perf_counter()
    conflicts: int | None = None
    if result.solved:
        planned_paths = [path for path in paths if path is not None]
        found = validate_grid_paths(planned_paths, blocked=blocked)
        ends_wrong = 0
        for path, task in zip(planned_paths, tasks, strict=True):
            start, end = (int(path[0, 0]), int(path[0, 1])), (int(path[-1, 0]), int(path[-1, 1]))
            ends_wrong += start != (task.start_x, task.start_y) or end != (task.goal_x, task.goal_y)
        conflicts = len(found) + ends_wrong
    validate_s = time.perf_counter() - started
    solved = result.solved
    summary: dict[str, Any] = {
        "agents": len(tasks),
        "solved": solved,
        "method": result.method or None,
        "sum_of_costs": result.sum_of_costs if solved else None,
        "lower_bound": result.lower_bound,
        "soc_over_lb": round(result.sum_of_costs / result.lower_bound, 4) if solved and result.lower_bound else None,
        "makespan": result.makespan if solved else None,
        "initial_sum_of_costs": result.initial_cost if solved else None,
        "initial_s": round(result.initial_s, 6) if solved else None,
        "runtime_s": round(result.runtime_s, 6),
        "time_limit_s": time_limit_s,
        "conflicts": conflicts,
        "unplanned": sorted(unplanned),
        "restarts": result.restarts,
        "repairs": result.repairs,
        "lns_iterations": result.lns_iterations,
        "lns_accepted": result.lns_accepted,
        "expansions": result.expansions,
        "graph_s": round(graph_s, 6),
        "table_s": round(table_s, 6),
        "validate_s": round(validate_s, 6),
        "jit_load_s": round(jit_load_s, 6),
        "failure": None if solved and conflicts == 0 else (result.failure or f"{conflicts} conflicts"),
    }
    return summary, paths
