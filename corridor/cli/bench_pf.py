"""`corridor bench pf`: PF-map ingestion at Table 1 parameters (η = 1/600, λ = 1, association
radius d_m = 8 cells, 16 sensors) — scans folded per second, batched.

Scans are simulated once on the default hall (seeded, headings on the sensor lattice as in
exploration); then fresh maps fold them in batches of `--batch` for at least `--seconds`. The
figure is scans per CPU second of this process (`pf_scans_per_s`, i.e. per core: BLAS threads
would count in CPU time too), with wall-clock throughput beside it; a second figure folds rounds
of 6 scans (one Table 1 round per call).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batch", type=int, default=256, help="scans per fold call")
    parser.add_argument("--scans", type=int, default=4096, help="distinct simulated scans")
    parser.add_argument("--seconds", type=float, default=1.0, help="minimum measuring time per figure")
    parser.add_argument("--association", choices=("first-order", "exact"), default="first-order")
    parser.add_argument("--association-radius", type=float, default=8.0, help="cells")
    parser.add_argument("--map", default="hall")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last stdout line")


def _measure(
    fold_into: Any, make_map: Any, data: tuple[Any, Any, Any], batch: int, seconds: float
) -> tuple[float, float]:
    positions, headings, ranges = data
    total = positions.shape[0]
    folded, cpu, wall = 0, 0.0, 0.0
    while cpu < seconds or folded < total:
        pf = make_map()
        c0, w0 = time.process_time(), time.perf_counter()
        for start in range(0, total, batch):
            stop = min(start + batch, total)
            fold_into(pf, positions[start:stop], headings[start:stop], ranges[start:stop])
        cpu += time.process_time() - c0
        wall += time.perf_counter() - w0
        folded += total
    return folded / max(cpu, 1e-9), folded / max(wall, 1e-9)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from corridor.cli.common import load_workspace_or_exit
    from corridor.cli.main import UsageError
    from corridor.traffic.pfmap import PFMap, PFParams
    from corridor.traffic.robot import start_poses
    from corridor.traffic.sonar import SonarConfig, simulate_scans

    if args.batch < 1 or args.scans < 1 or not (args.seconds > 0):
        raise UsageError("--batch and --scans must be >= 1 and --seconds positive")
    if not (math.isfinite(args.association_radius) and args.association_radius > 0):
        raise UsageError("--association-radius must be positive")
    workspace = load_workspace_or_exit(args.map, None)
    sonar = SonarConfig()
    params = PFParams(association=args.association, association_radius_cells=args.association_radius)
    rng = np.random.default_rng(args.seed)
    starts = start_poses(workspace, n_agents=1, seed=args.seed, radius_m=0.25)
    del starts  # validates the map has room for a robot
    rows, cols = np.nonzero(workspace.free)
    pick = rng.integers(rows.size, size=args.scans)
    res = workspace.resolution_m
    positions = np.column_stack(
        [(cols[pick] + rng.random(args.scans)) * res, (rows[pick] + rng.random(args.scans)) * res]
    )
    headings = rng.integers(sonar.n_sensors, size=args.scans) * (2.0 * math.pi / sonar.n_sensors)
    ranges = simulate_scans(workspace, positions_m=positions, headings_rad=headings, config=sonar, rng=rng)
    data = (positions, headings, ranges)

    def make_map() -> PFMap:
        return PFMap(
            width_cells=workspace.width_cells,
            height_cells=workspace.height_cells,
            resolution_m=res,
            sonar=sonar,
            params=params,
        )

    def fold_into(pf: PFMap, p: Any, h: Any, r: Any) -> None:
        pf.fold(p, h, r)

    seconds = args.seconds
    if args.association == "exact":
        seconds = min(seconds, 0.5)
        data = (positions[:512], headings[:512], ranges[:512])
    fold_into(make_map(), *(a[:8] for a in data))  # warm-up
    batched_cpu, batched_wall = _measure(fold_into, make_map, data, args.batch, seconds)
    round_cpu, round_wall = _measure(fold_into, make_map, data, 6, seconds / 2)
    cells = make_map()._stencil.dc.size
    summary = {
        "pf_scans_per_s": round(batched_cpu),
        "pf_scans_per_wall_s": round(batched_wall),
        "batch": args.batch,
        "round_of_6_scans_per_s": round(round_cpu),
        "association": args.association,
        "association_radius_cells": args.association_radius,
        "stencil_cells_per_scan": int(cells),
        "n_sensors": sonar.n_sensors,
        "eta": params.eta,
        "lam": params.lam,
        "map": workspace.name,
    }
    print(
        f"PF ingestion ({args.association}, radius {args.association_radius:g} cells, {cells} stencil cells, "
        f"{sonar.n_sensors} sensors) on {workspace.name}: {batched_cpu:,.0f} scans per CPU-second in batches "
        f"of {args.batch} ({batched_wall:,.0f}/s wall); {round_cpu:,.0f}/s in rounds of 6"
    )
    if args.json:
        print(json.dumps(summary))
    return 0
