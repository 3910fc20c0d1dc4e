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
import sys
import time
from pathlib import Path
from typing import Any

from corridor.cli.common import add_exploration_arguments, emit_json, exploration_config, load_map


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_exploration_arguments(parser)
    parser.add_argument("--record", type=Path, default=None, help="write a Rerun recording (.rrd)")
    parser.add_argument("--quiet", action="store_true", help="no per-round progress on stderr")


def record(path: Path, workspace: Any, result: Any) -> str | None:
    """Call the integrator's recorder hook if it exists; the path written, or None."""
    try:
        recorder = importlib.import_module("corridor.host.recorder")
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
    from corridor.cli.main import UsageError
    from corridor.traffic.exploration import StepReport, run_exploration

    workspace = load_map(args)
    config = exploration_config(args)
    if args.record is not None:
        from corridor.cli.checks import check_output_file

        check_output_file(args.record, flag="--record", suffix=".rrd")

    def progress(report: StepReport) -> None:
        if not args.quiet:
            print(
                f"step {report.step:4d}/{config.steps}  scans {report.n_scans:5d}  "
                f"coverage {report.coverage:.3f}  free_space_iou {report.free_space_iou:.3f}  "
                f"pf_rms_error {report.pf_rms_error:.3f}  contacts {report.contacts}",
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
        "coverage": metrics.coverage,
        "pf_rms_error": metrics.pf_rms_error,
        "free_space_iou": metrics.free_space_iou,
        "recording": recording,
        "map": workspace.name,
        "strategy": str(config.strategy),
        "seed": config.seed,
        "association": config.pf.association,
        "association_radius_cells": config.pf.association_radius_cells,
        "finished_by": result.finished_by,
        "contacts": sum(r.contacts for r in result.reports),
        "coverage_by_step": [r.coverage for r in result.reports],
        "wall_s": wall_s,
    }
    print(
        f"explored {workspace.name} with {config.n_agents} agents ({config.strategy}, seed {config.seed}): "
        f"{result.move_rounds} steps, {result.n_scans} scans, coverage {metrics.coverage:.3f}, "
        f"free_space_iou {metrics.free_space_iou:.3f}, pf_rms_error {metrics.pf_rms_error:.3f}, "
        f"finished by {result.finished_by}, {wall_s:.2f} s" + (f", recording {recording}" if recording else "")
    )
    if args.json:
        emit_json(summary)
    return 0
