"""Flags shared by `up`, `host` and `explore`, and the summary printing they share; the Zenoh
flags of the client commands (an operator's task and fleet commands) on top of the task interface."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import TYPE_CHECKING, Any

from corridor.cli.main import UsageError

if TYPE_CHECKING:  # the heavy modules are imported inside the functions, to keep --help fast
    import zenoh

    from corridor.protocol.keys import Keys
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
        "--association-radius",
        type=float,
        default=4.0,
        metavar="METRES",
        help="PF association radius in metres, converted to cells at the map's resolution "
        "(default: %(default)s = Table 1's 8 cells at 0.5 m)",
    )
    parser.add_argument(
        "--d-m",
        type=float,
        default=4.0,
        metavar="METRES",
        help="maximum movement step d_m in metres, converted to cells at the map's resolution "
        "(default: %(default)s = Table 1's 8 cells at 0.5 m)",
    )
    parser.add_argument("--json", action="store_true", help="stdout: one JSON summary only (text goes to stderr)")


def load_workspace_or_exit(spec: str, resolution_m: float | None) -> Workspace:
    """The map, or a UsageError (exit 2) naming what is wrong with it."""
    from corridor.maps import load_workspace
    from corridor.traffic.world import WorkspaceError

    if resolution_m is not None and not (math.isfinite(resolution_m) and resolution_m > 0):
        raise UsageError(f"--resolution must be positive, got {resolution_m}")
    try:
        workspace = load_workspace(spec, resolution_m=resolution_m)
    except WorkspaceError as error:
        raise UsageError(str(error)) from None
    note_default_resolution(spec, resolution_m)
    return workspace


_NOTED: set[str] = set()


def note_default_resolution(spec: str, resolution_m: float | None) -> None:
    """An image map carries no scale: say on stderr which one it is read at."""
    from corridor.maps import DEFAULT_IMAGE_RESOLUTION_M, needs_resolution

    if resolution_m is None and needs_resolution(spec) and spec not in _NOTED:
        _NOTED.add(spec)
        print(
            f"corridor: map {spec!r} has no resolution; reading it at {DEFAULT_IMAGE_RESOLUTION_M:g} m per pixel "
            "(give --resolution)",
            file=sys.stderr,
        )


def load_map(args: argparse.Namespace) -> Workspace:
    return load_workspace_or_exit(args.map, args.resolution)


def exploration_config(args: argparse.Namespace, resolution_m: float) -> ExplorationConfig:
    """The ExplorationConfig of these flags on a map of `resolution_m` metres per cell (the paper's
    parameters are given in metres and converted to cells here, once): the same for `up`, `host`
    and `explore`."""
    from corridor.traffic.exploration import PaperParameters, Strategy, paper_config

    if args.agents < 1:
        raise UsageError(f"--agents must be at least 1, got {args.agents}")
    if args.steps < 0:
        raise UsageError(f"--steps must be >= 0, got {args.steps}")
    for flag, value in (("--association-radius", args.association_radius), ("--d-m", args.d_m)):
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"{flag} must be positive (metres), got {value}")
    paper = PaperParameters(d_m_m=args.d_m, association_radius_m=args.association_radius)
    return paper_config(
        resolution_m, paper=paper, association=args.association, n_agents=args.agents, steps=args.steps,
        strategy=Strategy(args.strategy), seed=args.seed,
    )  # fmt: skip


def add_zenoh_client_arguments(parser: argparse.ArgumentParser) -> None:
    """`--zenoh CONFIG`, `--port`, `--fleet` of a client of the host, the way `corridor agent` takes
    them: through a secured router an operator passes its own config, e.g. the one
    `deploy/make_acl.py --operators NAME` writes as `operators/NAME.json5` (user/password or
    certificate CN=NAME); without `--zenoh` it connects to a loopback host (`corridor host`, `up`)."""
    parser.add_argument(
        "--zenoh",
        metavar="CONFIG",
        default=None,
        help="Zenoh JSON5 client config, e.g. deploy/operators/NAME.json5 (default: the host on loopback)",
    )
    parser.add_argument("--port", type=int, default=7447, help="host port on loopback when no --zenoh (7447)")
    parser.add_argument("--fleet", default="default", help="fleet name in the key space (default 'default')")


def zenoh_client_config(args: argparse.Namespace) -> tuple[zenoh.Config, Keys]:
    """The Zenoh config and the fleet's keys of `add_zenoh_client_arguments`' flags.

    Error handling: a missing or invalid config file, a bad port or fleet name is a UsageError
    (one line, exit code 2)."""
    from corridor.protocol.errors import TransportError
    from corridor.protocol.keys import KeyError_, Keys
    from corridor.protocol.transport import load_config, loopback_agent_config

    try:
        keys = Keys(args.fleet)
    except KeyError_ as error:
        raise UsageError(str(error)) from None
    if args.zenoh:
        try:
            return load_config(args.zenoh), keys
        except TransportError as error:
            raise UsageError(str(error)) from None
    if not 0 < args.port < 65536:
        raise UsageError(f"--port must be in 1..65535, got {args.port}")
    return loopback_agent_config(args.port), keys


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
