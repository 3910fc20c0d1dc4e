"""The `corridor` command: one entry point, one module per subcommand.

Each subcommand lives in `cli/<name>.py` and exposes two functions:

    add_arguments(parser: argparse.ArgumentParser) -> None
    run(args: argparse.Namespace) -> int          # the process exit code

Subcommand modules import heavy dependencies (zenoh, rerun, scipy, ...) inside `run`, so that
`corridor --help` stays fast. `bench` has its own sub-dispatch in `cli/bench.py`.

Exit codes: 0 success, 1 failure of the run itself, 2 bad input (a map that does not exist, a start
outside the area of navigation, ...): a one-line message on stderr and no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

SUBCOMMANDS: dict[str, str] = {
    "up": "host + N agent processes over Zenoh: the whole mission in one command",
    "host": "the traffic-control service alone",
    "agent": "one (or --count K) simulated robot process(es)",
    "router": "a Zenoh router (the Python binding in router mode) for machines without zenohd",
    "explore": "in-process exploration (no Zenoh), same flags and JSON as `up`",
    "plan": "single-agent safe/fast paths on a map (area of navigation, roadmaps, splines)",
    "mapf": "multi-agent path finding on a MovingAI map + scenario with the occupancy table",
    "map": "maps and lanes out: ROS map_server YAML + PGM, Open-RMF nav graph, GeoJSON",
    "bench": "benchmarks: pf, plan, mapf, fleet",
}


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="corridor", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, summary in SUBCOMMANDS.items():
        module = importlib.import_module(f"corridor.cli.{name}")
        sub = subparsers.add_parser(name, help=summary, description=summary)
        module.add_arguments(sub)
        sub.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        code: int = args._module.run(args)
    except UsageError as error:
        print(f"corridor {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"corridor {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    # Run the module's registered copy: under `python -m corridor.cli.main` this file is also `__main__`,
    # and subcommands raise `corridor.cli.main.UsageError`, not `__main__.UsageError`.
    from corridor.cli.main import main as registered_main

    sys.exit(registered_main())
