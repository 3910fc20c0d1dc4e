"""`corridor host`: the traffic-control service alone (for multi-machine runs; `up` embeds it).

    corridor host --agents 6 [--zenoh deploy/host.json5] [--record runs/host.rrd] [--json]

Without `--zenoh` it is the embedded default: a peer listening on tcp/127.0.0.1:PORT (7447).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

from corridor.cli.common import add_exploration_arguments, exploration_config, load_map, print_summary
from corridor.cli.main import UsageError

if TYPE_CHECKING:  # imported inside the functions at run time, to keep --help fast
    import zenoh

    from corridor.host.config import HostConfig
    from corridor.host.service import HostSummary, RoundReport

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_exploration_arguments(parser)
    add_host_arguments(parser)


def add_host_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--zenoh", metavar="CONFIG", default=None, help="Zenoh JSON5 config (default: loopback)")
    parser.add_argument("--port", type=int, default=7447, help="loopback listen port when no --zenoh (0: a free port)")
    parser.add_argument("--fleet", default="default", help="fleet name in the key space")
    parser.add_argument("--record", metavar="FILE.rrd", default=None, help="write the Rerun recording here")
    parser.add_argument("--round-timeout", type=float, default=5.0, help="seconds a round waits for scans (5)")
    parser.add_argument("--startup-timeout", type=float, default=30.0, help="seconds to wait for the fleet (30)")
    parser.add_argument("--min-round", type=float, default=0.0, help="pace: seconds a round lasts at least (0)")
    parser.add_argument(
        "--missions", type=int, default=0, help="missions per agent after exploration (0: explore only)"
    )
    parser.add_argument("--time-scale", type=float, default=10.0, help="simulated seconds per wall second (10)")
    parser.add_argument("--speed", type=float, default=1.0, help="agent speed on the lanes, m/s (1)")
    parser.add_argument("--slack", type=float, default=3.0, help="lateness (sim s) that triggers a re-plan (3)")
    parser.add_argument("--mission-timeout", type=float, default=300.0, help="wall seconds for the missions (300)")
    parser.add_argument("--state", metavar="DIR", default=None, help="persist host state here; resume if present")
    parser.add_argument(
        "--agent-types", metavar="FILE", default=None,
        help="agent-type file (.yaml/.json) beside the built-ins sim, small, large (agents announce their type)",
    )  # fmt: skip
    parser.add_argument(
        "--map-source",
        choices=("explored", "truth"),
        default="explored",
        help="lay out the missions on the explored PF map, or on the true map with exploration skipped "
        "(round 0 only, for the start poses; benchmarks) (default: %(default)s)",
    )


def host_config(args: argparse.Namespace) -> HostConfig:
    from corridor.cli.checks import check_non_negative, check_port, check_positive
    from corridor.host.config import HostConfig
    from corridor.host.fleet import FleetConfig
    from corridor.protocol.keys import KeyError_, check_id

    if args.missions < 0:
        raise UsageError(f"--missions must not be negative, got {args.missions}")
    for flag in ("time_scale", "speed", "slack", "round_timeout", "startup_timeout", "mission_timeout"):
        check_positive(getattr(args, flag), flag="--" + flag.replace("_", "-"))
    check_non_negative(args.min_round, flag="--min-round")
    check_port(args.port, allow_zero=True)
    exploration = exploration_config(args)
    from corridor.agent_types_io import load_agent_types
    from corridor.traffic.agent_types import AgentTypeError

    try:
        agent_types = load_agent_types(args.agent_types)
    except AgentTypeError as error:
        raise UsageError(str(error)) from None
    missions = FleetConfig(
        missions_per_agent=args.missions, time_scale=args.time_scale, speed_mps=args.speed, slack_s=args.slack,
        agent_types=agent_types, timeout_s=args.mission_timeout, seed=args.seed,
    )  # fmt: skip
    try:
        check_id("fleet", args.fleet)
    except KeyError_ as error:
        raise UsageError(str(error)) from None
    return HostConfig(
        fleet=args.fleet,
        expected_agents=args.agents,
        exploration=exploration,
        round_timeout_s=args.round_timeout,
        startup_timeout_s=args.startup_timeout,
        min_round_s=args.min_round,
        missions=missions,
        state_dir=args.state,
        map_source=args.map_source,
    )


def progress_line(report: RoundReport, steps: int) -> None:
    m = report.metrics
    missing = f"  missing {','.join(report.missing)}" if report.missing else ""
    print(
        f"step {report.step:>3}/{steps}  scans {report.scans}  coverage {m.coverage:.3f}  "
        f"pf_rms_error {m.pf_rms_error:.3f}  free_space_iou {m.free_space_iou:.3f}  "
        f"{report.waited_s * 1000:.0f} ms{missing}",
        file=sys.stderr,
        flush=True,
    )


async def serve_host(
    args: argparse.Namespace, zenoh_config: zenoh.Config, *, install_signals: bool = True
) -> HostSummary:
    """Run the host service to completion; returns its HostSummary."""
    from corridor.host.recorder import Recorder
    from corridor.host.service import HostService
    from corridor.protocol.errors import TransportError
    from corridor.protocol.transport import open_bus

    workspace = load_map(args)
    config = host_config(args)
    stop = asyncio.Event()
    if install_signals:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
    recorder = Recorder(args.record, pf=config.exploration.pf) if args.record else None
    try:
        async with open_bus(zenoh_config) as bus:
            service = HostService(
                bus=bus,
                workspace=workspace,
                config=config,
                recorder=recorder,
                on_round=lambda report: progress_line(report, config.exploration.steps),
                on_progress=lambda text: print(text, file=sys.stderr, flush=True),
            )
            return await service.run(stop)
    except TransportError as error:
        raise UsageError(str(error)) from None
    finally:
        if recorder is not None:
            recorder.close()


def summary_dict(summary: HostSummary) -> dict[str, Any]:
    return asdict(summary)


def check_host_arguments(args: argparse.Namespace) -> None:
    """Every flag and path of `host` (and `up`), checked before anything starts (UsageError)."""
    from corridor.cli.checks import check_output_file

    load_map(args)
    host_config(args)
    if args.record:
        check_output_file(args.record, flag="--record", suffix=".rrd")


def run(args: argparse.Namespace) -> int:
    from corridor.protocol.errors import TransportError
    from corridor.protocol.transport import load_config, loopback_host_config

    check_host_arguments(args)
    try:
        zenoh_config = load_config(args.zenoh) if args.zenoh else loopback_host_config(args.port)
    except TransportError as error:
        raise UsageError(str(error)) from None
    summary = asyncio.run(serve_host(args, zenoh_config))
    print_summary(summary_dict(summary), as_json=args.json, title="corridor host: summary")
    return 0 if summary.failure is None else 1
