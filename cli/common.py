"""Flags shared by `up`, `host` and `explore`, and the summary printing they share."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from cli.main import UsageError

STRATEGIES = ("directional-1", "directional-2", "random")


def add_exploration_arguments(parser: argparse.ArgumentParser) -> None:
    """The Table 1 configuration is the default: 6 agents, 40 steps, d_m = 8, η = 1/600, λ = 1."""
    parser.add_argument("--agents", type=int, default=6, help="agents in the fleet (6)")
    parser.add_argument("--steps", type=int, default=40, help="exploration step budget (40)")
    parser.add_argument("--strategy", choices=STRATEGIES, default="directional-1", help="motion strategy")
    parser.add_argument("--map", default="hall", help="built-in map name or a map file (default: hall)")
    parser.add_argument("--resolution", type=float, default=None, help="metres per cell for image maps")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random choice (0)")
    parser.add_argument("--json", action="store_true", help="print one JSON summary as the last stdout line")


def load_map(args: argparse.Namespace) -> Any:
    from traffic.world import WorkspaceError, load_workspace

    try:
        return load_workspace(args.map, resolution_m=args.resolution)
    except WorkspaceError as error:
        raise UsageError(str(error)) from None


def exploration_config(args: argparse.Namespace) -> Any:
    from traffic.exploration import ExplorationConfig, Strategy

    if args.agents < 1:
        raise UsageError("--agents must be at least 1")
    if args.steps < 0:
        raise UsageError("--steps must not be negative")
    return ExplorationConfig(n_agents=args.agents, steps=args.steps, strategy=Strategy(args.strategy), seed=args.seed)


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def print_summary(summary: dict[str, Any], *, as_json: bool, title: str) -> None:
    """A readable block on stdout; with --json, one JSON object as the last line."""
    print(title)
    for key, value in summary.items():
        if isinstance(value, float):
            text = f"{value:.4f}"
        elif isinstance(value, dict):
            text = ", ".join(f"{k}={v}" for k, v in value.items()) or "-"
        elif isinstance(value, list | tuple):
            text = ", ".join(map(str, value)) or "-"
        else:
            text = "-" if value is None else str(value)
        print(f"  {key:<22} {text}")
    if as_json:
        sys.stdout.flush()
        print(json.dumps(_clean(summary), sort_keys=False))
