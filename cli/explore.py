"""`corridor explore`: the exploration of `corridor up`, in one process and without Zenoh.

Same flags and the same JSON fields as `up`; with the same seed both build the same map (the host
drives the same `traffic.exploration.ExplorationSession` that `run_exploration` drives here).
Progress goes to stderr (one line per round), the summary to stdout; `--json` makes the last line
of stdout one JSON object. `--record F.rrd` calls `host.recorder.record_exploration(path,
workspace, result)` when that hook exists; otherwise nothing is written and `recording` is null.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

STRATEGIES = ("directional-1", "directional-2", "random")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--agents", type=int, default=6, help="number of agents (Table 1: 6)")
    parser.add_argument("--steps", type=int, default=40, help="move rounds after the first scan (Table 1: 40)")
    parser.add_argument("--strategy", choices=STRATEGIES, default="directional-1", help="motion strategy")
    parser.add_argument("--map", default="hall", help="built-in map name or a .png/.bmp/.yaml/.map path")
    parser.add_argument("--resolution", type=float, default=None, help="metres per cell (images, overrides)")
    parser.add_argument("--seed", type=int, default=0, help="seed of start poses, sonar noise, random strategy")
    parser.add_argument(
        "--association",
        choices=("first-order", "exact"),
        default="first-order",
        help="PF association: eq (3) or re-cast hit points",
    )
    parser.add_argument(
        "--association-radius",
        type=float,
        default=None,
        help="association radius in cells (default: d_m = 8)",
    )
    parser.add_argument("--record", type=Path, default=None, help="write a Rerun recording (.rrd)")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last stdout line")
    parser.add_argument("--quiet", action="store_true", help="no per-round progress on stderr")


def build_config(args: argparse.Namespace) -> Any:
    """The ExplorationConfig for these flags (shared with `corridor up`)."""
    from cli.main import UsageError
    from traffic.exploration import ExplorationConfig, Strategy
    from traffic.pfmap import PFParams

    if args.agents < 1:
        raise UsageError(f"--agents must be at least 1, got {args.agents}")
    if args.steps < 0:
        raise UsageError(f"--steps must be >= 0, got {args.steps}")
    radius = 8.0 if args.association_radius is None else args.association_radius
    if not (math.isfinite(radius) and radius > 0):
        raise UsageError(f"--association-radius must be positive, got {radius}")
    return ExplorationConfig(
        n_agents=args.agents,
        steps=args.steps,
        strategy=Strategy(args.strategy),
        seed=args.seed,
        pf=PFParams(association=args.association, association_radius_cells=radius),
    )


def load_map(spec: str, resolution_m: float | None) -> Any:
    from cli.main import UsageError
    from traffic.world import WorkspaceError, load_workspace

    if resolution_m is not None and not (math.isfinite(resolution_m) and resolution_m > 0):
        raise UsageError(f"--resolution must be positive, got {resolution_m}")
    try:
        return load_workspace(spec, resolution_m=resolution_m)
    except WorkspaceError as error:
        raise UsageError(str(error)) from None


def record(path: Path, workspace: Any, result: Any) -> str | None:
    """Call the integrator's recorder hook if it exists; the path written, or None."""
    try:
        recorder = importlib.import_module("host.recorder")
    except ImportError:
        recorder = None
    hook = getattr(recorder, "record_exploration", None)
    if hook is None:
        print(
            "corridor explore: no recorder available (host.recorder.record_exploration); nothing written",
            file=sys.stderr,
        )
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    hook(path, workspace, result)
    return str(path)


def run(args: argparse.Namespace) -> int:
    from cli.main import UsageError
    from traffic.exploration import StepReport, run_exploration

    workspace = load_map(args.map, args.resolution)
    config = build_config(args)
    if args.record is not None and args.record.suffix != ".rrd":
        raise UsageError(f"--record expects a .rrd path, got {str(args.record)!r}")

    def progress(report: StepReport) -> None:
        if not args.quiet:
            print(
                f"step {report.step:4d}/{config.steps}  scans {report.n_scans:5d}  "
                f"coverage {report.coverage:.3f}  IoU {report.free_space_iou:.3f}  "
                f"eq18 {report.pf_rms_error:.3f}  contacts {report.contacts}",
                file=sys.stderr,
            )

    started = time.perf_counter()
    try:
        result = run_exploration(workspace, config, on_step=progress)
    except ValueError as error:  # e.g. no room for N robots on this map
        raise UsageError(str(error)) from None
    wall_s = time.perf_counter() - started
    recording = record(args.record, workspace, result) if args.record is not None else None
    metrics = result.metrics
    summary = {
        "agents": config.n_agents,
        "steps": result.move_rounds,
        "scans": result.n_scans,
        "coverage": round(metrics.coverage, 4),
        "pf_rms_error": round(metrics.pf_rms_error, 4),
        "free_space_iou": round(metrics.free_space_iou, 4),
        "recording": recording,
        "map": workspace.name,
        "strategy": str(config.strategy),
        "seed": config.seed,
        "association": config.pf.association,
        "association_radius_cells": config.pf.association_radius_cells,
        "finished_by": result.finished_by,
        "contacts": sum(r.contacts for r in result.reports),
        "coverage_by_step": [round(r.coverage, 4) for r in result.reports],
        "wall_s": round(wall_s, 3),
    }
    print(
        f"explored {workspace.name} with {config.n_agents} agents ({config.strategy}, seed {config.seed}): "
        f"{result.move_rounds} steps, {result.n_scans} scans, coverage {metrics.coverage:.3f}, "
        f"free-space IoU {metrics.free_space_iou:.3f}, eq-18 error {metrics.pf_rms_error:.3f}, "
        f"finished by {result.finished_by}, {wall_s:.2f} s" + (f", recording {recording}" if recording else "")
    )
    if args.json:
        print(json.dumps(summary))
    return 0
