"""`corridor bench plan`: build time of the AN and both roadmaps, and query latency, on a big map.

The map is a seeded random workspace (`traffic.random_map`) of --size × --size cells (default
1000 × 1000 cells of 0.1 m, 150 obstacles: rectangles, discs, diamonds, triangles). Figures:

    build_s          area of navigation + safe roadmap + fast roadmap (also each part)
    query_ms         median time of one route query in the slower mode (max of the two medians)
    safe_query_ms / fast_query_ms   median and p95 per mode (plan_safe / plan_fast)
    spline_ms        median time of one `fit_spline` (both modes pooled)

Queries are --queries seeded (start, goal) pairs drawn from the cells of the largest AN component.
Targets (issue 3): build_s < 2 s, query_ms < 20 ms. `--json`: one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", type=int, default=1000, help="map side in cells (1000)")
    parser.add_argument("--resolution", type=float, default=0.1, help="metres per cell (0.1)")
    parser.add_argument("--obstacles", type=int, default=150, help="number of random obstacles (150)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the map and of the query pairs (0)")
    parser.add_argument("--queries", type=int, default=40, help="number of (start, goal) pairs (40)")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last stdout line")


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
    for _ in range(args.queries):
        a, b = xy[rng.integers(len(xy), size=2)]
        start, goal = (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
        q0 = time.perf_counter()
        safe = plan_safe(an, safe_roadmap, start, goal)
        q1 = time.perf_counter()
        fast = plan_fast(an, fast_roadmap, start, goal)
        q2 = time.perf_counter()
        fit_spline(safe, an)
        q3 = time.perf_counter()
        fit_spline(fast, an)
        q4 = time.perf_counter()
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
    }
    print(f"corridor bench plan: {workspace.name}, {args.size}x{args.size} cells of {args.resolution:g} m")
    for key, value in summary.items():
        print(f"  {key:<24}{value}")
    print("  targets: build_s < 2 s, query_ms < 20 ms")
    if args.json:
        print(json.dumps(summary))
    return 0
