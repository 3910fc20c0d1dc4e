"""`corridor bench mapf`: multi-agent planning scaling series, side by side with a peer.

Series (one run, same instances for both solvers):
- the MovingAI maps under ../shared/maps (relative to the repository): random-32-32-10 with its
  `.scen` file (first N lines), and the game maps den520d, ost003d, brc202d with seeded random
  scenarios (distinct starts and goals in the largest connected region);
- generated warehouses in the style of warehouse-10-20-10-2-1 (161 × 63) and
  warehouse-20-40-10-2-2 (339 × 163) with random scenarios;
- for each: agents vs planning runtime, sum of costs / lower bound (sum of BFS shortest paths),
  success, and conflicts found by the independent validator.

Peer: the PyPI `pymapf` prioritised planner (`pymapf.solve(problem, "prioritized")`), run in a
subprocess of `--peer-python` (a Python that has pymapf installed; never vendored) with a time limit
per instance, on the smaller instances of random-32-32-10 and the warehouse (it is a pure-Python
space-time A*: about a minute for 100 agents on the warehouse); its paths are checked by the same
validator.

Lane graph: one plan request (SIPP) on a lane graph of about 1,000 segments with 200 agents already
reserved: latency percentiles.

Dense suite (`--suite dense`, the default; `all` adds den520d and brc202d at --agents): the
instances where prioritised SIPP alone gives up and the LaCAM + LNS fallback takes over —
random-32-32-10 with its .scen at 200 and 400 agents (1 s budget), a 161 × 63 warehouse with
one-cell aisles (`traffic.mapgen.aisle_warehouse`) at 500 and 1000 agents (5 s), seeded random
32 × 32 grids at 10 % and 20 % obstacles (1 s); per row success, method, time to the first
solution, its SoC/LB and the final one, runtime and validator conflicts.

`--json` prints one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

DEFAULT_MAPS = Path(__file__).resolve().parents[3] / "shared" / "maps"

PEER_SCRIPT = r"""
import json, sys, time
import pymapf
spec = json.load(open(sys.argv[1]))
grid = pymapf.GridMap(spec["blocked"])
agents = [pymapf.Agent(f"a{i}", (sy, sx), (gy, gx)) for i, (sx, sy, gx, gy) in enumerate(spec["tasks"])]
problem = pymapf.MAPFProblem(grid, agents)
started = time.perf_counter()
solution = pymapf.solve(problem, "prioritized")
runtime = time.perf_counter() - started
if solution is None:
    print(json.dumps({"solved": False, "runtime_s": runtime}))
else:
    paths = [[[c, r] for (r, c) in solution.paths[f"a{i}"]] for i in range(len(agents))]
    cost = solution.sum_of_costs
    print(json.dumps({"solved": True, "runtime_s": runtime, "sum_of_costs": cost, "paths": paths}))
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--maps",
        type=Path,
        default=DEFAULT_MAPS,
        help="folder of MovingAI maps (default: ../shared/maps beside the repository)",
    )
    parser.add_argument(
        "--agents",
        default="100,200,500,1000",
        help="agent counts for the big maps, comma-separated (default: %(default)s)",
    )
    parser.add_argument(
        "--time-limit",
        type=float,
        default=30.0,
        metavar="S",
        help="our time limit per instance, open suite (default: %(default)s)",
    )
    parser.add_argument(
        "--peer-python", type=Path, help="a Python with pymapf installed (default: $CORRIDOR_PEER_PYTHON or none)"
    )
    parser.add_argument(
        "--peer-time-limit",
        type=float,
        default=90.0,
        metavar="S",
        help="peer limit per instance (default: %(default)s)",
    )
    parser.add_argument("--peer-agents", default="50,100", help="agent counts the peer runs on (default: %(default)s)")
    parser.add_argument(
        "--peer-maps",
        default="random-32-32-10,warehouse-10-20",
        help="maps (name prefixes) the peer runs on (default: %(default)s)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=1,
        help="seed of the first random scenario and of the generated maps (default: %(default)s)",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        default=2,
        help="random scenarios per map and agent count, the peer runs the first (default: %(default)s)",
    )
    parser.add_argument(
        "--heuristic-weight",
        type=float,
        default=1.1,
        metavar="W",
        help="our SIPP weighted-A* factor (default: %(default)s)",
    )
    parser.add_argument(
        "--suite",
        choices=("dense", "open", "all"),
        default="dense",
        help="dense: one-cell-aisle warehouse, random grids at 10-20 %%, random-32-32-10 at 400 (the LaCAM fallback); "
        "open: the game maps at --agents; all: both (default: %(default)s)",
    )
    parser.add_argument(
        "--skip-lanes", action="store_true", help="leave out the lane-graph latency part (default: %(default)s)"
    )
    parser.add_argument(
        "--json", action="store_true", help="stdout is one JSON object, progress on stderr (default: %(default)s)"
    )


def run(args: argparse.Namespace) -> int:
    from corridor.cli.main import UsageError
    from corridor.maps import read_movingai_grid, read_scen
    from corridor.traffic.grid import warehouse_grid
    from corridor.traffic.world import WorkspaceError

    try:
        counts = [int(n) for n in args.agents.split(",") if n]
        peer_counts = [int(n) for n in args.peer_agents.split(",") if n]
    except ValueError:
        raise UsageError("--agents and --peer-agents take comma-separated integers") from None
    peer_python = args.peer_python or (
        Path(os.environ["CORRIDOR_PEER_PYTHON"]) if os.environ.get("CORRIDOR_PEER_PYTHON") else None
    )
    if peer_python is not None and not _peer_available(peer_python):
        raise UsageError(f"--peer-python {str(peer_python)!r} cannot import pymapf")
    if args.suite in ("dense", "all"):
        return _dense_suite(args, counts_open=counts if args.suite == "all" else [])
    big_warehouse = warehouse_grid(
        shelf_columns=20, shelf_rows=40, shelf_length=10, aisle_width=2, shelf_width=2, margin=50
    )
    maps: list[tuple[str, Any, list[Any] | None]] = [
        ("warehouse-10-20-10-2-1 (generated)", warehouse_grid(), None),
        ("warehouse-20-40-10-2-2 (generated)", big_warehouse, None),
    ]
    if args.maps.is_dir():
        for name in ("den520d", "ost003d", "brc202d"):
            path = args.maps / f"{name}.map"
            if path.exists():
                try:
                    maps.append((name, read_movingai_grid(path), None))
                except WorkspaceError as error:
                    raise UsageError(str(error)) from None
        random_map = args.maps / "random-32-32-10.map"
        random_scen = args.maps / "random-32-32-10-random-1.scen"
        if random_map.exists() and random_scen.exists():
            maps.insert(0, ("random-32-32-10", read_movingai_grid(random_map), read_scen(random_scen)))
    else:
        print(f"note: no maps folder {str(args.maps)!r}; generated warehouse only", file=sys.stderr)

    rows: list[dict[str, Any]] = []
    if args.seeds < 1:
        raise UsageError(f"--seeds must be at least 1, got {args.seeds}")
    summary: list[dict[str, Any]] = []
    for name, blocked, scen_tasks in maps:
        series = [50, 100] if scen_tasks is not None else counts
        for n in series:
            seeds = [args.seed] if scen_tasks is not None else list(range(args.seed, args.seed + args.seeds))
            group = []
            for seed in seeds:
                use_peer = peer_python if seed == seeds[0] else None
                rows.append(_instance(name, blocked, scen_tasks, n, args, use_peer, peer_counts, seed=seed))
                group.append(rows[-1]["ours"])
                if not args.json:
                    _print_row(rows[-1])
            summary.append(_summarise(name, n, group))
    if not args.json:
        print("\nsummary over seeds (corridor): map, agents, solved, median / max runtime, max SoC/LB, conflicts")
        for entry in summary:
            print(
                f"{entry['map']:<36} {entry['agents']:>5}  {entry['solved']}/{entry['runs']} solved  "
                f"{entry['median_runtime_s']:.3f} / {entry['max_runtime_s']:.3f} s  "
                f"SoC/LB <= {entry['max_soc_over_lb']:.3f}  conflicts {entry['conflicts']}"
            )
    lanes = None if args.skip_lanes else _lane_latency(seed=args.seed)
    if not args.json:
        if lanes is not None:
            print(
                f"\nlane graph: {lanes['segments']} segments, {lanes['reserved_agents']} agents reserved; "
                f"one plan request: p50 {lanes['p50_ms']:.2f} ms, p90 {lanes['p90_ms']:.2f} ms, "
                f"max {lanes['max_ms']:.2f} ms over {lanes['requests']} requests "
                f"({lanes['found']} found a plan)"
            )
    else:
        print(json.dumps({"instances": rows, "summary": summary, "lane_graph": lanes}))
    return 0


def _dense_suite(args: argparse.Namespace, *, counts_open: list[int]) -> int:
    """Rows of the dense kind (and, with --suite all, the open game maps): per row success, time
    to the first solution, final SoC/LB, the budget, runtime and wall time, the method used."""
    from corridor.cli.mapf import solve_and_check
    from corridor.maps import read_movingai_grid, read_scen
    from corridor.traffic.grid import random_tasks
    from corridor.traffic.mapgen import aisle_warehouse, random_grid

    cases: list[tuple[str, Any, list[Any] | None, int, float]] = []
    random_map = args.maps / "random-32-32-10.map"
    random_scen = args.maps / "random-32-32-10-random-1.scen"
    if random_map.exists() and random_scen.exists():
        blocked = read_movingai_grid(random_map)
        scen_tasks = read_scen(random_scen)
        cases += [("random-32-32-10 (.scen)", blocked, scen_tasks, n, 1.0) for n in (200, 400)]
    else:
        print(f"note: no random-32-32-10 in {str(args.maps)!r}; generated maps only", file=sys.stderr)
    warehouse = aisle_warehouse(seed=args.seed, margin_cells=25)  # 161 x 63, one-cell aisles
    cases += [("warehouse 161x63, 1-cell aisles (generated)", warehouse, None, n, 5.0) for n in (500, 1000)]
    for density, n in ((0.1, 300), (0.2, 200)):
        grid = random_grid(seed=args.seed, width_cells=32, height_cells=32, density=density)
        cases.append((f"random 32x32 {int(density * 100)} % (generated)", grid, None, n, 1.0))
    for name in ("den520d", "brc202d"):
        path = args.maps / f"{name}.map"
        if path.exists() and counts_open:
            cases += [(name, read_movingai_grid(path), None, n, 30.0) for n in counts_open]
    rows: list[dict[str, Any]] = []
    for name, grid_blocked, given, n, budget in cases:
        tasks = given[:n] if given is not None else random_tasks(grid_blocked, n, seed=args.seed)
        ours, _ = solve_and_check(
            grid_blocked, tasks, time_limit_s=budget, seed=args.seed, weight=args.heuristic_weight
        )
        row = {
            "map": name,
            "agents": n,
            "budget_s": budget,
            "solved": ours["solved"],
            "method": ours["method"],
            "first_solution_s": ours["initial_s"],
            "first_soc_over_lb": round(ours["initial_sum_of_costs"] / ours["lower_bound"], 4)
            if ours["solved"] and ours["lower_bound"]
            else None,
            "soc_over_lb": ours["soc_over_lb"],
            "runtime_s": ours["runtime_s"],
            "lns_iterations": ours["lns_iterations"],
            "conflicts": ours["conflicts"],
            "failure": ours["failure"],
        }
        rows.append(row)
        first = f"{row['first_solution_s']:.3f} s" if row["solved"] else "-"
        print(
            f"{name:<44} {n:>5} agents  budget {budget:4.1f} s  {'ok  ' if row['solved'] else 'FAIL'} "
            f"{row['method'] or '-':<10} first {first:>8}  SoC/LB first "
            f"{row['first_soc_over_lb'] if row['first_soc_over_lb'] is not None else '-'} final "
            f"{row['soc_over_lb'] if row['soc_over_lb'] is not None else '-'}  runtime {row['runtime_s']:.3f} s  "
            f"conflicts {row['conflicts']}",
            file=sys.stderr if args.json else sys.stdout,
            flush=True,
        )
    if args.json:
        print(json.dumps({"rows": rows}))
    return 0 if all(r["solved"] and r["conflicts"] == 0 for r in rows) else 1


def _instance(
    name: str,
    blocked: Any,
    scen_tasks: list[Any] | None,
    n: int,
    args: argparse.Namespace,
    peer_python: Path | None,
    peer_counts: list[int],
    *,
    seed: int,
) -> dict[str, Any]:
    from corridor.cli.mapf import solve_and_check
    from corridor.traffic.grid import random_tasks

    tasks = scen_tasks[:n] if scen_tasks is not None else random_tasks(blocked, n, seed=seed)
    ours, _ = solve_and_check(blocked, tasks, time_limit_s=args.time_limit, seed=seed, weight=args.heuristic_weight)
    row: dict[str, Any] = {"map": name, "agents": n, "seed": seed, "ours": ours}
    peer_maps = [prefix for prefix in args.peer_maps.split(",") if prefix]
    if peer_python is not None and n in peer_counts and any(name.startswith(p) for p in peer_maps):
        row["peer"] = _run_peer(peer_python, blocked, tasks, ours["lower_bound"], args.peer_time_limit)
    return row


def _summarise(name: str, n: int, group: list[dict[str, Any]]) -> dict[str, Any]:
    import statistics

    runtimes = [g["runtime_s"] for g in group]
    ratios = [g["sum_of_costs"] / g["lower_bound"] for g in group if g["lower_bound"] and g["solved"]]
    return {
        "map": name,
        "agents": n,
        "runs": len(group),
        "solved": sum(bool(g["solved"]) for g in group),
        "median_runtime_s": round(statistics.median(runtimes), 4),
        "max_runtime_s": round(max(runtimes), 4),
        "max_soc_over_lb": round(max(ratios), 4) if ratios else math.nan,
        "conflicts": sum(g["conflicts"] or 0 for g in group),
    }


def _peer_available(python: Path) -> bool:
    try:
        done = subprocess.run([str(python), "-c", "import pymapf"], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def _run_peer(python: Path, blocked: Any, tasks: list[Any], lower_bound: int, limit_s: float) -> dict[str, Any]:
    import numpy as np

    from corridor.traffic.validate import validate_grid_paths

    spec = {
        "blocked": blocked.astype(int).tolist(),
        "tasks": [[t.start_x, t.start_y, t.goal_x, t.goal_y] for t in tasks],
    }
    with tempfile.TemporaryDirectory() as folder:
        spec_path = Path(folder) / "instance.json"
        spec_path.write_text(json.dumps(spec))
        started = time.perf_counter()
        try:
            done = subprocess.run(
                [str(python), "-c", PEER_SCRIPT, str(spec_path)],
                capture_output=True,
                text=True,
                timeout=limit_s,
            )
        except subprocess.TimeoutExpired:
            return {"solved": False, "runtime_s": None, "note": f"timeout after {limit_s:g} s"}
        wall_s = time.perf_counter() - started
    if done.returncode != 0:
        return {"solved": False, "runtime_s": None, "note": done.stderr.strip().splitlines()[-1:]}
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if not result["solved"]:
        return {"solved": False, "runtime_s": result["runtime_s"], "note": "no solution"}
    paths = [np.array(p, dtype=np.int64) for p in result["paths"]]
    conflicts = validate_grid_paths(paths, blocked=blocked)
    return {
        "solved": True,
        "runtime_s": round(result["runtime_s"], 4),
        "wall_s": round(wall_s, 4),
        "sum_of_costs": result["sum_of_costs"],
        "soc_over_lb": round(result["sum_of_costs"] / lower_bound, 4) if lower_bound else math.nan,
        "conflicts": len(conflicts),
    }


def _print_row(row: dict[str, Any]) -> None:
    ours = row["ours"]
    ratio = ours["soc_over_lb"] if ours["soc_over_lb"] is not None else math.nan
    text = (
        f"{row['map']:<36} {row['agents']:>4} agents seed {row['seed']} | corridor: "
        f"{'ok  ' if ours['solved'] else 'FAIL'} {ours['runtime_s']:7.3f} s  SoC/LB {ratio:5.3f}  "
        f"conflicts {ours['conflicts']}  restarts {ours['restarts']}  repairs {ours['repairs']}"
    )
    peer = row.get("peer")
    if peer is not None:
        if peer["solved"]:
            text += (
                f" | pymapf: ok   {peer['runtime_s']:7.3f} s  SoC/LB {peer['soc_over_lb']:5.3f}  "
                f"conflicts {peer['conflicts']}"
            )
        else:
            text += f" | pymapf: FAIL ({peer.get('note')})"
    print(text, flush=True)


def _lane_latency(*, seed: int) -> dict[str, Any]:
    """p50/p90 of one SIPP request on a ~1,000-segment lane graph holding 200 agents' plans."""
    import networkx as nx
    import numpy as np

    from corridor.traffic.lanes import build_lanes
    from corridor.traffic.occupancy import OccupancyTable
    from corridor.traffic.planner import HeuristicCache, Request, plan_prioritized, plan_sipp

    roadmap = nx.Graph()
    side, spacing = 9, 12.0
    for i in range(side):
        for j in range(side):
            roadmap.add_node((i, j), xy=(i * spacing, j * spacing), kind="junction")
    for i in range(side):
        for j in range(side):
            for di, dj in ((1, 0), (0, 1)):
                if i + di < side and j + dj < side:
                    a, b = (i, j), (i + di, j + dj)
                    pa = np.array(roadmap.nodes[a]["xy"])
                    pb = np.array(roadmap.nodes[b]["xy"])
                    two_lane = (i + j) % 3 != 0
                    roadmap.add_edge(
                        a, b, u=a, polyline=np.linspace(pa, pb, 4), length_m=spacing,
                        min_clearance_m=1.0 if two_lane else 0.6, traffic_density=0.0,
                    )  # fmt: skip
    lanes = build_lanes(roadmap, agent_diameter_m=0.5, navigation_error_m=0.25, segment_length_m=2.5, strategy=2)
    rng = np.random.default_rng(seed)
    lane_segments = [s for s, seg in lanes.segments.items() if seg.kind == "lane"]
    table = OccupancyTable(headway_s=0.5)
    cache = HeuristicCache(lanes)
    picks = rng.choice(len(lane_segments), size=400, replace=False)
    requests = [
        Request(
            agent_id=f"bg{k}",
            start=lane_segments[picks[2 * k]],
            goal=lane_segments[picks[2 * k + 1]],
            t_start_s=float(rng.uniform(0.0, 60.0)),
            speed=float(rng.uniform(0.8, 1.5)),
            park_at_goal=False,
        )  # fmt: skip
        for k in range(200)
    ]
    background = plan_prioritized(lanes, table, requests, time_limit_s=60.0, seed=seed, heuristics=cache)
    samples_ms: list[float] = []
    found = 0
    for k in range(200):
        start, goal = rng.choice(len(lane_segments), size=2, replace=False)
        started = time.perf_counter()
        plan = plan_sipp(
            lanes, table, agent_id=f"q{k}", start=lane_segments[start], goal=lane_segments[goal],
            t_start_s=float(rng.uniform(0.0, 60.0)), speed=1.0, park_at_goal=False, heuristics=cache,
        )  # fmt: skip
        samples_ms.append((time.perf_counter() - started) * 1e3)
        found += plan is not None
    cold_ms: list[float] = []
    for k in range(20):  # heuristic not cached: a new goal per request
        start, goal = rng.choice(len(lane_segments), size=2, replace=False)
        started = time.perf_counter()
        plan_sipp(
            lanes, table, agent_id=f"c{k}", start=lane_segments[start], goal=lane_segments[goal],
            t_start_s=float(rng.uniform(0.0, 60.0)), speed=1.0, park_at_goal=False,
        )  # fmt: skip
        cold_ms.append((time.perf_counter() - started) * 1e3)
    values = np.array(samples_ms)
    return {
        "segments": len(lanes.segments),
        "reserved_agents": len(background.plans),
        "reservations": len(table.reservations()),
        "requests": len(samples_ms),
        "found": found,
        "p50_ms": round(float(np.percentile(values, 50)), 3),
        "p90_ms": round(float(np.percentile(values, 90)), 3),
        "max_ms": round(float(values.max()), 3),
        "p50_cold_heuristic_ms": round(float(np.percentile(cold_ms, 50)), 3),
    }
