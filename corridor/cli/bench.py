"""`corridor bench pf|plan|mapf|fleet|missions|navigation|faults|lifelong`: benchmarks that print figures
(`--json` for one object).

Each benchmark lives in `cli/bench_<name>.py` with `add_arguments(parser)` and `run(args) -> int`.
"""

from __future__ import annotations

import argparse

from corridor.cli.main import add_subcommands

BENCHMARKS: dict[str, str] = {
    "pf": "PF-map ingestion: scans folded per second at Table 1 parameters",
    "plan": "area of navigation + roadmaps build time and query latency on a 1000x1000 map",
    "mapf": "multi-agent planning scaling series on MovingAI and warehouse maps",
    "fleet": "the real host with N agents over Zenoh: state throughput, latency, loop lag, plan queries",
    "missions": "seeded whole missions with the real host and agents: conflicts, margin, re-plans per row",
    "navigation": "error of navigation on explored maps: AN per type, missions, obstacle margin vs truth",
    "faults": "a seeded fault campaign (hostile messages, host kill, freeze, router restart): counts per row",
    "lifelong": "the task service under a task stream (real host, agents, Zenoh task interface): throughput",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_subcommands(parser, BENCHMARKS, "corridor.cli.bench_", dest="benchmark", attribute="_bench_module")


def run(args: argparse.Namespace) -> int:
    code: int = args._bench_module.run(args)
    return code
