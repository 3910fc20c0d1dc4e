"""Flags shared by `up`, `host` and `explore`, and the summary printing they share."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import TYPE_CHECKING, Any

from corridor.cli.main import UsageError

if TYPE_CHECKING:  # the heavy modules are imported inside the functions, to keep --help fast
    from corridor.traffic.exploration import ExplorationConfig
    from corridor.traffic.world import Workspace

STRATEGIES = ("directional-1", "directional-2", "random")


def add_exploration_arguments(parser: argparse.ArgumentParser) -> None:
    """The Table 1 configuration is the default: 6 agents, 40 steps, d_m = 8, η = 1/600, λ = 1."""
    parser.add_argument("--agents", type=int, default=6, help="agents in the fleet (Table 1: 6)")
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
        "--association-radius", type=float, default=None, help="association radius in cells (default: d_m = 8)"
    )
    parser.add_argument("--json", action="store_true", help="stdout: one JSON summary only (text goes to stderr)")


def load_workspace_or_exit(spec: str, resolution_m: float | None) -> Workspace:
    """The map, or a UsageError (exit 2) naming what is wrong with it."""
    from corridor.maps import load_workspace
    from corridor.traffic.world import WorkspaceError

    if resolution_m is not None and not (math.isfinite(resolution_m) and resolution_m > 0):
        raise UsageError(f"--resolution must be positive, got {resolution_m}")
    try:
        return load_workspace(spec, resolution_m=resolution_m)
    except WorkspaceError as error:
        raise UsageError(str(error)) from None


def load_map(args: argparse.Namespace) -> Workspace:
    return load_workspace_or_exit(args.map, args.resolution)


def exploration_config(args: argparse.Namespace) -> ExplorationConfig:
    """The ExplorationConfig of these flags: the same for `up`, `host` and `explore`."""
    from corridor.traffic.exploration import ExplorationConfig, Strategy
    from corridor.traffic.pfmap import PFParams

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


JSON_DECIMALS = 6  # every command's JSON rounds floats the same way


def _clean(value: Any) -> Any:
    if isinstance(value, float):
        return round(value, JSON_DECIMALS) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def emit_json(result: dict[str, Any]) -> None:
    """The one JSON object of a `--json` run, on stdout (floats rounded alike, NaN/inf as null)."""
    print(json.dumps(_clean(result), sort_keys=False), flush=True)


def print_summary(summary: dict[str, Any], *, as_json: bool, title: str) -> None:
    """A readable block (on stderr with --json, stdout otherwise), then with --json one JSON object
    on stdout."""
    out = sys.stderr if as_json else sys.stdout
    print(title, file=out)
    for key, value in summary.items():
        if isinstance(value, float):
            text = f"{value:.4f}"
        elif isinstance(value, dict):
            text = ", ".join(f"{k}={v}" for k, v in value.items()) or "-"
        elif isinstance(value, list | tuple):
            text = ", ".join(map(str, value)) or "-"
        else:
            text = "-" if value is None else str(value)
        print(f"  {key:<22} {text}", file=out)
    if as_json:
        emit_json(summary)
