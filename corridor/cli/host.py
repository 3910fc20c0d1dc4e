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
from typing import Any

from corridor.cli.common import add_exploration_arguments, exploration_config, load_map, print_summary
from corridor.cli.main import UsageError

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_exploration_arguments(parser)
    add_host_arguments(parser)


def add_host_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--zenoh", metavar="CONFIG", default=None, help="Zenoh JSON5 config (default: loopback)")
    parser.add_argument("--port", type=int, default=7447, help="loopback listen port when no --zenoh (7447)")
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
        "--grace", type=float, default=15.0,
        help="wall seconds a disconnected agent's windows are held before it is a wreck (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--map-source",
        choices=("explored", "truth"),
        default="explored",
        help="lay out the missions on the explored PF map, or on the true map with exploration skipped "
        "(round 0 only, for the start poses; benchmarks) (default: %(default)s)",
    )


def host_config(args: argparse.Namespace) -> Any:
    from corridor.host.config import HostConfig
    from corridor.host.fleet import FleetConfig
    from corridor.protocol.keys import KeyError_, check_id

    if not 0 <= args.grace <= 3600:
        raise UsageError("--grace must be within [0, 3600] seconds")
    if args.missions < 0:
        raise UsageError("--missions must not be negative")
    if not (args.time_scale > 0 and args.speed > 0 and args.slack > 0):
        raise UsageError("--time-scale, --speed and --slack must be positive")
    exploration = exploration_config(args)
    missions = FleetConfig(
        missions_per_agent=args.missions, time_scale=args.time_scale, speed_mps=args.speed, slack_s=args.slack,
        robot_radius_m=exploration.robot_radius_m, timeout_s=args.mission_timeout, seed=args.seed,
        grace_s=args.grace,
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


def progress_line(report: Any, steps: int) -> None:
    m = report.metrics
    missing = f"  missing {','.join(report.missing)}" if report.missing else ""
    print(
        f"step {report.step:>3}/{steps}  scans {report.scans}  coverage {m.coverage:.3f}  "
        f"eq18 {m.pf_rms_error:.4f}  iou {m.free_space_iou:.3f}  {report.waited_s * 1000:.0f} ms{missing}",
        file=sys.stderr,
        flush=True,
    )


async def serve_host(args: argparse.Namespace, zenoh_config: Any, *, install_signals: bool = True) -> Any:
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


def prepare_state_dir(directory: str) -> None:
    """Check `--state` before anything starts (one line and exit 2 on any problem, nothing is
    overwritten); a finished run in it is kept under finished/<UTC time>/ and a new run starts."""
    from corridor.host.store import StoreError, archive_finished, check_state_dir

    try:
        checked = check_state_dir(directory)
        if checked.finished:
            record = archive_finished(directory)
            print(f"corridor host: the run in {directory} had finished: kept in {record}; starting a new run",
                  file=sys.stderr, flush=True)  # fmt: skip
        elif checked.resumable:
            print(f"corridor host: resuming the mission in {directory}", file=sys.stderr, flush=True)
    except StoreError as error:
        raise UsageError(str(error)) from None


def summary_dict(summary: Any) -> dict[str, Any]:
    return asdict(summary)


def run(args: argparse.Namespace) -> int:
    from corridor.protocol.errors import TransportError
    from corridor.protocol.transport import load_config, loopback_host_config

    try:
        zenoh_config = load_config(args.zenoh) if args.zenoh else loopback_host_config(args.port)
    except TransportError as error:
        raise UsageError(str(error)) from None
    if args.state is not None:
        prepare_state_dir(args.state)
    summary = asyncio.run(serve_host(args, zenoh_config))
    print_summary(summary_dict(summary), as_json=args.json, title="corridor host: summary")
    if summary.failure is not None and summary.failure.startswith("interrupted"):
        return 130  # the summary still says what was done
    return 0 if summary.failure is None else 1
