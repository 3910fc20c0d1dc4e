"""`corridor bench plan`: build time of the AN and both roadmaps, and query latency, on a big map.

The map is a seeded random workspace (`traffic.random_map`) of --size × --size cells (default
1000 × 1000 cells of 0.1 m, 150 obstacles: rectangles, discs, diamonds, triangles). Figures:

    build_s          area of navigation + safe roadmap + fast roadmap (also each part)
    query_ms         median time of one route query in the slower mode (max of the two medians)
    safe_query_ms / fast_query_ms   median and p95 per mode (plan_safe / plan_fast)
    spline_ms        median time of one `fit_spline` (both modes pooled)

Queries are --queries seeded (start, goal) pairs drawn from the cells of the largest AN component.
Targets (issue 3): build_s < 2 s, query_ms < 20 ms.

Map families (issue 12): a row per seeded map of each `traffic.mapgen` family (office floor plans,
one-cell-aisle warehouses, caves, random grids; 1 m cells, the default agent type): planner build
time, success rate per mode over --family-pairs pairs from `Planner.sample_endpoints` (route and
spline; target 100 %), query p50/p99 per mode, and how often the spline fell back (dense knots,
the C⁰ polyline). Exit 1 when any query failed. `--json`: stdout is one JSON object (the flat
figures above plus "families": [rows]), the table on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", type=int, default=1000, help="map side in cells (default: %(default)s)")
    parser.add_argument("--resolution", type=float, default=0.1, help="metres per cell (default: %(default)s)")
    parser.add_argument("--obstacles", type=int, default=150, help="number of random obstacles (default: %(default)s)")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the maps and of the query pairs (default: %(default)s)"
    )
    parser.add_argument("--queries", type=int, default=40, help="number of (start, goal) pairs (default: %(default)s)")
    parser.add_argument(
        "--families",
        default="floor_plan,aisle_warehouse,cave,random_grid",
        help="seeded map families (traffic.mapgen) with a row each; empty: none (default: %(default)s)",
    )
    parser.add_argument("--family-seeds", type=int, default=2, help="maps per family (default: %(default)s)")
    parser.add_argument(
        "--family-pairs", type=int, default=30, help="(start, goal) pairs per family map (default: %(default)s)"
    )
    parser.add_argument(
        "--json", action="store_true", help="stdout is one JSON object, progress on stderr (default: %(default)s)"
    )


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from corridor.cli.main import UsageError
    from corridor.traffic.navarea import AgentType, area_from_workspace
    from corridor.traffic.random_map import random_workspace
    from corridor.traffic.roadmap import build_fast_roadmap, build_safe_roadmap, plan_fast, plan_safe
    from corridor.traffic.spline import fit_spline

    if args.size < 50:
        raise UsageError(f"--size must be at least 50 cells, got {args.size}")
    if not args.resolution > 0:
        raise UsageError(f"--resolution must be positive, got {args.resolution}")
    if args.queries < 1 or args.obstacles < 0:
        raise UsageError("--queries must be >= 1 and --obstacles >= 0")
    from corridor.traffic.mapgen import FAMILIES

    families = [name for name in args.families.split(",") if name]
    unknown = [name for name in families if name not in FAMILIES]
    if unknown:
        raise UsageError(f"--families: unknown {', '.join(unknown)} (one of {', '.join(sorted(FAMILIES))})")
    if args.family_seeds < 1 or args.family_pairs < 1:
        raise UsageError("--family-seeds and --family-pairs must be >= 1")
    from corridor.traffic.roadmap import PlanningError
    from corridor.traffic.spline import SplineError
    scale = args.size / 1000.0
    workspace = random_workspace(
        width_cells=args.size,
        height_cells=args.size,
        resolution_m=args.resolution,
        obstacle_count=args.obstacles,
        min_size_cells=10 * scale,
        max_size_cells=45 * scale,
        seed=args.seed,
    )
    t0 = time.perf_counter()
    an = area_from_workspace(workspace, AgentType())
    t1 = time.perf_counter()
    safe_roadmap = build_safe_roadmap(an)
    t2 = time.perf_counter()
    fast_roadmap = build_fast_roadmap(an, safe_roadmap=safe_roadmap)
    t3 = time.perf_counter()

    rng = np.random.default_rng(args.seed)
    largest = an.components[0]
    rows, cols = np.nonzero(an.mask & (an.inner_distance_grid_m >= 2 * an.resolution_m))
    xy = np.stack([(cols + 0.5) * an.resolution_m, (rows + 0.5) * an.resolution_m], axis=1)
    import shapely

    xy = xy[shapely.contains_xy(largest, xy[:, 0], xy[:, 1])]
    safe_ms: list[float] = []
    fast_ms: list[float] = []
    spline_ms: list[float] = []
    lengths: list[tuple[float, float]] = []
    failures = 0
    for _ in range(args.queries):
        a, b = xy[rng.integers(len(xy), size=2)]
        start, goal = (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
        try:
            q0 = time.perf_counter()
            safe = plan_safe(an, safe_roadmap, start, goal)
            q1 = time.perf_counter()
            fast = plan_fast(an, fast_roadmap, start, goal)
            q2 = time.perf_counter()
            fit_spline(safe, an)
            q3 = time.perf_counter()
            fit_spline(fast, an)
            q4 = time.perf_counter()
        except (PlanningError, SplineError) as error:
            failures += 1
            print(
                f"  query ({start[0]:.2f}, {start[1]:.2f}) -> ({goal[0]:.2f}, {goal[1]:.2f}): {error}",
                file=sys.stderr,
            )
            continue
        safe_ms.append((q1 - q0) * 1e3)
        fast_ms.append((q2 - q1) * 1e3)
        spline_ms.extend([(q3 - q2) * 1e3, (q4 - q3) * 1e3])
        lengths.append((safe.length_m, fast.length_m))
    summary: dict[str, Any] = {
        "map": workspace.name,
        "cells": args.size * args.size,
        "resolution_m": args.resolution,
        "an_components": len(an.components),
        "safe_roadmap_nodes": safe_roadmap.number_of_nodes(),
        "safe_roadmap_edges": safe_roadmap.number_of_edges(),
        "fast_roadmap_vertices": fast_roadmap.graph.number_of_nodes(),
        "fast_roadmap_edges": fast_roadmap.graph.number_of_edges(),
        "an_s": round(t1 - t0, 3),
        "safe_roadmap_s": round(t2 - t1, 3),
        "fast_roadmap_s": round(t3 - t2, 3),
        "build_s": round(t3 - t0, 3),
        "queries": args.queries,
        "safe_query_ms": round(float(np.median(safe_ms)), 2),
        "safe_query_p95_ms": round(float(np.percentile(safe_ms, 95)), 2),
        "fast_query_ms": round(float(np.median(fast_ms)), 2),
        "fast_query_p95_ms": round(float(np.percentile(fast_ms, 95)), 2),
        "query_ms": round(max(float(np.median(safe_ms)), float(np.median(fast_ms))), 2),
        "spline_ms": round(float(np.median(spline_ms)), 2),
        "fast_not_longer": sum(1 for s, f in lengths if f <= s + 1e-9),
        "failed_queries": failures,
    }
    out = sys.stderr if args.json else sys.stdout
    print(f"corridor bench plan: {workspace.name}, {args.size}x{args.size} cells of {args.resolution:g} m", file=out)
    for key, value in summary.items():
        print(f"  {key:<24}{value}", file=out)
    print("  targets: build_s < 2 s, query_ms < 20 ms", file=out)
    family_rows = [
        _family_row(name, seed, args.family_pairs)
        for name in families
        for seed in range(args.seed, args.seed + args.family_seeds)
    ]
    if family_rows:
        print(
            "\nmap families (1 m cells, default agent type; pairs: Planner.sample_endpoints(N, seed=11)):\n"
            f"  {'map':<22}{'build_s':>8}{'safe ok':>9}{'fast ok':>9}"
            f"{'safe p50/p99 ms':>18}{'fast p50/p99 ms':>18}  fallbacks",
            file=out,
        )
        for row in family_rows:
            print(
                f"  {row['map']:<22}{row['build_s']:>8.3f}{row['safe_success']:>9.0%}{row['fast_success']:>9.0%}"
                f"{row['safe_p50_ms']:>9.1f}/{row['safe_p99_ms']:<8.1f}{row['fast_p50_ms']:>9.1f}/"
                f"{row['fast_p99_ms']:<8.1f}  {row['fallbacks']}",
                file=out,
            )
        print("  target: 100 % success in both modes", file=out)
    summary["families"] = family_rows
    if args.json:
        print(json.dumps(summary))
    failed = failures > 0 or any(r["safe_success"] < 1 or r["fast_success"] < 1 for r in family_rows)
    return 1 if failed else 0


def _family_row(family: str, seed: int, pairs: int) -> dict[str, Any]:
    """One seeded map of a family: build time of the planner, success per mode over `pairs`
    queries (route + spline), query p50/p99, how often the spline fell back."""
    import numpy as np

    from corridor.traffic.mapgen import as_workspace, generate
    from corridor.traffic.navarea import AgentType, area_from_workspace
    from corridor.traffic.roadmap import PlanningError
    from corridor.traffic.single_agent import build_planner
    from corridor.traffic.spline import SplineError

    workspace = as_workspace(generate(family, seed=seed), name=f"{family}-{seed}", resolution_m=1.0)
    started = time.perf_counter()
    planner = build_planner(area_from_workspace(workspace, AgentType()))
    build_s = time.perf_counter() - started
    queries = planner.sample_endpoints(pairs, seed=11)
    times: dict[str, list[float]] = {"safe": [], "fast": []}
    ok = {"safe": 0, "fast": 0}
    fallbacks: dict[str, int] = {}
    for start, goal in queries:
        for mode in ("safe", "fast"):
            begun = time.perf_counter()
            try:
                result = planner.plan(start, goal, mode=mode)
            except (PlanningError, SplineError) as error:
                print(f"  {family}-{seed} {mode}: {error}", file=sys.stderr)
                continue
            times[mode].append((time.perf_counter() - begun) * 1e3)
            ok[mode] += 1
            if result.path.fallback:
                fallbacks[result.path.fallback] = fallbacks.get(result.path.fallback, 0) + 1

    def pct(mode: str, q: float) -> float:
        return round(float(np.percentile(times[mode], q)), 2) if times[mode] else math.nan

    count = max(len(queries), 1)
    return {
        "map": f"{family}-{seed}",
        "family": family,
        "seed": seed,
        "cells": int(workspace.free.size),
        "pairs": len(queries),
        "build_s": round(build_s, 3),
        "safe_success": ok["safe"] / count,
        "fast_success": ok["fast"] / count,
        "safe_p50_ms": pct("safe", 50),
        "safe_p99_ms": pct("safe", 99),
        "fast_p50_ms": pct("fast", 50),
        "fast_p99_ms": pct("fast", 99),
        "fallbacks": fallbacks,
    }
