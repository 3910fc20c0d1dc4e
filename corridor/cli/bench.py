"""`corridor bench pf|plan|mapf|fleet|missions|faults`: benchmarks that print figures (`--json` for one object).

Each benchmark lives in `cli/bench_<name>.py` with `add_arguments(parser)` and `run(args) -> int`.
"""

from __future__ import annotations

import argparse
import importlib

BENCHMARKS: dict[str, str] = {
    "pf": "PF-map ingestion: scans folded per second at Table 1 parameters",
    "plan": "area of navigation + roadmaps build time and query latency on a 1000x1000 map",
    "mapf": "multi-agent planning scaling series on MovingAI and warehouse maps",
    "fleet": "the real host with N agents over Zenoh: state throughput, latency, loop lag, plan queries",
    "missions": "seeded whole missions with the real host and agents: conflicts, margin, re-plans per row",
    "faults": "a seeded fault campaign (hostile messages, host kill, freeze, router restart): counts per row",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    subparsers = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name, summary in BENCHMARKS.items():
        module = importlib.import_module(f"corridor.cli.bench_{name}")
        sub = subparsers.add_parser(name, help=summary, description=summary)
        module.add_arguments(sub)
        sub.set_defaults(_bench_module=module)


def run(args: argparse.Namespace) -> int:
    code: int = args._bench_module.run(args)
    return code
