"""The `corridor` command: one entry point, one module per subcommand.

Each subcommand lives in `cli/<name>.py` and exposes two functions:

    add_arguments(parser: argparse.ArgumentParser) -> None
    run(args: argparse.Namespace) -> int          # the process exit code

Subcommand modules import heavy dependencies (zenoh, rerun, scipy, ...) inside `run`, so that
`corridor --help` stays fast. `bench` has its own sub-dispatch in `cli/bench.py`.

Exit codes (the same for every subcommand):

    0    done: the run did what was asked
    1    the run failed: conflicts, missions left undone, agents stuck or lost, an unsolved
         instance; the summary's `failure` names what went wrong
    2    bad input (a flag out of range, a map that does not exist, an unwritable output, a start
         outside the area of navigation, ...): one line on stderr, no traceback, nothing started
    130  interrupted (Ctrl-C / SIGINT); the summary reports what was done

`--json`: stdout carries one JSON object and nothing else; progress and human-readable text go to
stderr (`JsonStdout` routes any other line a subcommand prints there).
"""

from __future__ import annotations

import argparse
import importlib
import io
import json
import logging
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from typing import NoReturn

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
    "task": "submit, list, show, cancel and watch the tasks of a running service",
    "status": "what a running host is doing: phase, agents, reservations, tasks, drops",
    "fleet": "change a running service's fleet: dismiss an agent",
}


EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every help line shows its default (flags without one, and flags whose help already says
    `(default: ...)`, are left alone)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "(default" in text or action.default in (None, False, argparse.SUPPRESS) or action.default == []:
            return text
        return super()._get_help_string(action) or text


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors: `corridor <cmd>: error: ... (see corridor <cmd> --help)`, exit 2."""

    def error(self, message: str) -> NoReturn:
        name = self.prog.removeprefix("corridor ").strip() or "corridor"
        where = f"corridor {name}" if name != "corridor" else "corridor"
        self.exit(EXIT_USAGE, f"{where}: error: {message} (see `{self.prog} --help`)\n")


def package_version() -> str:
    try:
        return version("corridor")
    except PackageNotFoundError:  # a source tree that was never installed
        return "0+unknown"


def _verbosity(parser: argparse.ArgumentParser, *, top: bool) -> None:
    # -v works before and after the subcommand; the subcommand's copy must not reset the count.
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0 if top else argparse.SUPPRESS,
        help="more logging on stderr (-vv: debug)",
    )


def add_subcommands(
    parser: argparse.ArgumentParser, table: dict[str, str], module_prefix: str, *, dest: str, attribute: str
) -> dict[str, argparse.ArgumentParser]:
    """One sub-parser per entry of `table` (name -> summary), each from module `<prefix><name>`."""
    subparsers = parser.add_subparsers(dest=dest, required=True, metavar=dest.upper(), parser_class=ArgumentParser)
    parsers: dict[str, argparse.ArgumentParser] = {}
    for name, summary in table.items():
        module = importlib.import_module(f"{module_prefix}{name}")
        sub = subparsers.add_parser(name, help=summary, description=summary, formatter_class=HelpFormatter)
        _verbosity(sub, top=False)
        module.add_arguments(sub)
        sub.set_defaults(**{attribute: module, "_parser": sub})
        parsers[name] = sub
    return parsers


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="corridor", description=(__doc__ or "").splitlines()[0], formatter_class=HelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"corridor {package_version()}")
    _verbosity(parser, top=True)
    add_subcommands(parser, SUBCOMMANDS, "corridor.cli.", dest="command", attribute="_module")
    return parser


class JsonStdout(io.TextIOBase):
    """stdout under `--json`: lines that are JSON objects go to the real stdout, every other line
    (progress, tables, a library's print) to stderr, so `corridor ... --json | jq` always works."""

    def __init__(self, json_out: io.TextIOBase | object, text_out: object) -> None:
        super().__init__()
        self._json_out = json_out
        self._text_out = text_out
        self._pending = ""

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        self._pending += text
        while "\n" in self._pending:
            line, self._pending = self._pending.split("\n", 1)
            self._route(line + "\n")
        return len(text)

    def _route(self, line: str) -> None:
        target = self._text_out
        stripped = line.strip()
        if stripped.startswith("{"):
            try:
                json.loads(stripped)
                target = self._json_out
            except ValueError:
                pass
        target.write(line)  # type: ignore[attr-defined]
        target.flush()  # type: ignore[attr-defined]

    def flush(self) -> None:
        if self._pending:
            line, self._pending = self._pending, ""
            self._route(line + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # the subcommand's usage, not the top-level one
        sub: argparse.ArgumentParser = getattr(args, "_parser", parser)
        sub.error(f"unrecognized arguments: {' '.join(extra)}")
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    real_stdout = sys.stdout
    if getattr(args, "json", False):
        sys.stdout = JsonStdout(real_stdout, sys.stderr)
    try:
        code: int = args._module.run(args)
    except UsageError as error:
        print(f"corridor {args.command}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"corridor {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if sys.stdout is not real_stdout:
            sys.stdout.flush()
            sys.stdout = real_stdout
    return code


if __name__ == "__main__":
    # Run the module's registered copy: under `python -m corridor.cli.main` this file is also `__main__`,
    # and subcommands raise `corridor.cli.main.UsageError`, not `__main__.UsageError`.
    from corridor.cli.main import main as registered_main

    sys.exit(registered_main())
