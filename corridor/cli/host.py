"""`corridor host`: the traffic-control service alone (for multi-machine runs; `up` embeds it).

    corridor host --agents 6 [--zenoh deploy/host.json5] [--record runs/host.rrd] [--json]

Without `--zenoh` it is the embedded default: a peer listening on tcp/127.0.0.1:PORT (7447).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import signal
import sys
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

from corridor.cli.common import add_exploration_arguments, exploration_config, load_map, print_summary
from corridor.cli.main import UsageError

if TYPE_CHECKING:  # imported inside the functions at run time, to keep --help fast
    import zenoh

    from corridor.host.config import HostConfig
    from corridor.host.recorder import Recorder
    from corridor.host.service import HostSummary, RoundReport

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_exploration_arguments(parser)
    add_host_arguments(parser)


def add_host_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--zenoh", metavar="CONFIG", default=None, help="Zenoh JSON5 config (default: loopback)")
    parser.add_argument("--port", type=int, default=7447, help="loopback listen port when no --zenoh (0: a free port)")
    parser.add_argument("--fleet", default="default", help="fleet name in the key space")
    add_recording_arguments(parser)
    parser.add_argument(
        "--save-map", metavar="OUT.yaml", default=None,
        help="at the end, save the explored map as a ROS map_server YAML + PGM (map frame) (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument("--round-timeout", type=float, default=5.0, help="seconds a round waits for scans (5)")
    parser.add_argument("--startup-timeout", type=float, default=30.0, help="seconds to wait for the fleet (30)")
    parser.add_argument("--min-round", type=float, default=0.0, help="pace: seconds a round lasts at least (0)")
    parser.add_argument(
        "--missions", type=int, default=None,
        help="the demo's task generator: missions per agent after exploration, then exit (0: explore only); "
        "without it the host serves tasks until stopped (corridor task submit)"
    )
    parser.add_argument("--time-scale", type=float, default=10.0, help="simulated seconds per wall second (10)")
    parser.add_argument("--speed", type=float, default=1.0, help="agent speed on the lanes, m/s (1)")
    parser.add_argument(
        "--slack", type=float, default=0.5,
        help="lateness (sim s) that triggers a re-plan; the table keeps it between windows on top of the 0.5 s "
        "headway, so a robot late by less is still safe",
    )  # fmt: skip
    parser.add_argument("--mission-timeout", type=float, default=300.0, help="wall seconds for the missions (300)")
    parser.add_argument("--state", metavar="DIR", default=None, help="persist host state here; resume if present")
    parser.add_argument(
        "--assignment", choices=("arrival", "first-idle"), default="arrival",
        help="serving: which idle agent takes a task -- earliest planned arrival on the occupancy table, "
        "or the agent idle the longest",
    )  # fmt: skip
    parser.add_argument(
        "--layout", dest="layout_kind", choices=("auto", "lanes", "grid"), default="auto",
        help="multi-lane corridors with dock bays, or grid cells as segments (sites whose aisles are one robot "
        "wide); auto: chosen from the map",
    )  # fmt: skip
    parser.add_argument(
        "--trd-weight", type=float, default=None,
        help="weight of the traffic-density term of eq (19) in the lane search (default: 1 when serving "
        "tasks, 0 for --missions)",
    )  # fmt: skip
    parser.add_argument(
        "--capacity", type=int, default=0,
        help="serving: lay out docks for this many robots, so robots can join later (0: --agents)",
    )  # fmt: skip
    parser.add_argument(
        "--places", metavar="FILE.json", default=None,
        help='serving: named task stops, a JSON object {"name": [x_m, y_m], ...} (used as place:<name>)',
    )  # fmt: skip
    parser.add_argument(
        "--agent-types", metavar="FILE", default=None,
        help="agent-type file (.yaml/.json) beside the built-ins sim, small, large (agents announce their type)",
    )  # fmt: skip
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


def add_recording_arguments(parser: argparse.ArgumentParser) -> None:
    """The Rerun recording: the file (rotated on request) and live streaming (README "Live inspection")."""
    parser.add_argument("--record", metavar="FILE.rrd", default=None, help="write the Rerun recording here")
    parser.add_argument(
        "--record-rotate-mb", metavar="MB", type=float, default=None,
        help="rotate the recording: start its next file (host.0001.rrd, host.0002.rrd, ... for host.rrd; each opens "
        "on its own) when the current one reaches MB megabytes (default: no rotation, one file)",
    )  # fmt: skip
    parser.add_argument(
        "--record-rotate-min", metavar="MIN", type=float, default=None,
        help="rotate the recording when the current file is MIN minutes old (default: no rotation)",
    )  # fmt: skip
    parser.add_argument(
        "--record-keep", metavar="K", type=int, default=None,
        help="with rotation, keep the K newest files of the recording and delete older ones (default: keep all)",
    )  # fmt: skip
    parser.add_argument(
        "--rerun-serve", metavar="PORT", type=int, nargs="?", const=9876, default=None,
        help="serve the recording live: a gRPC server on 127.0.0.1:PORT (9876 when PORT is left out) for "
        "`rerun rerun+http://127.0.0.1:PORT/proxy`, and the web viewer on --rerun-web-port; the URLs are printed "
        "(default: not served)",
    )  # fmt: skip
    parser.add_argument(
        "--rerun-web-port", metavar="PORT", type=int, default=9090,
        help="with --rerun-serve, the web viewer's port on 127.0.0.1 (0: no web viewer) (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--rerun-serve-memory", metavar="LIMIT", default="1GiB",
        help="with --rerun-serve, the history kept for viewers that connect late, e.g. 512MiB or 10%% of the RAM; "
        "the oldest is dropped first, static data never (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--rerun-connect", metavar="URL", default=None,
        help="stream the recording live to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy "
        "(default: none)",
    )  # fmt: skip


def check_live_recording_flags(args: argparse.Namespace) -> None:
    """The recording flags: rotation needs a file; a port to serve on is free; a viewer to stream to listens."""
    from corridor.cli.checks import check_free_port, check_memory_limit, check_port, check_positive, check_viewer_url

    for flag in ("record_rotate_mb", "record_rotate_min"):
        if getattr(args, flag) is not None:
            check_positive(getattr(args, flag), flag="--" + flag.replace("_", "-"))
            if not args.record:
                raise UsageError(f"--{flag.replace('_', '-')} rotates the recording file: it needs --record FILE.rrd")
    if args.record_keep is not None:
        if args.record_rotate_mb is None and args.record_rotate_min is None:
            raise UsageError("--record-keep needs rotation (--record-rotate-mb or --record-rotate-min)")
        if args.record_keep < 1:
            raise UsageError(f"--record-keep must be at least 1, got {args.record_keep}")
    if args.rerun_serve is not None:
        check_memory_limit(args.rerun_serve_memory, flag="--rerun-serve-memory")
        check_port(args.rerun_serve, flag="--rerun-serve")
        if args.rerun_web_port:
            check_port(args.rerun_web_port, flag="--rerun-web-port")
            if args.rerun_web_port == args.rerun_serve:
                raise UsageError(f"--rerun-web-port {args.rerun_web_port} is the --rerun-serve port; pick another")
        check_free_port(args.rerun_serve, flag="--rerun-serve")
        if args.rerun_web_port:
            check_free_port(args.rerun_web_port, flag="--rerun-web-port")
    if args.rerun_connect is not None:
        check_viewer_url(args.rerun_connect, flag="--rerun-connect")


def open_recorder(args: argparse.Namespace, config: HostConfig) -> Recorder | None:
    """The host's Recorder for the recording flags (None without any), its live URLs printed."""
    from corridor.host.recorder import Recorder, RecorderError, Rotation

    if not (args.record or args.rerun_serve is not None or args.rerun_connect):
        return None
    rotation = Rotation(
        max_bytes=int(args.record_rotate_mb * 1e6) if args.record_rotate_mb is not None else None,
        max_age_s=args.record_rotate_min * 60.0 if args.record_rotate_min is not None else None,
        keep=args.record_keep,
    )  # fmt: skip
    try:
        recorder = Recorder(
            args.record or None, pf=config.exploration.pf, timeline="step" if args.missions == 0 else "sim_time",
            serve_port=args.rerun_serve, serve_memory=args.rerun_serve_memory,
            web_port=args.rerun_web_port or None if args.rerun_serve is not None else None,
            connect_url=args.rerun_connect, rotation=rotation,
        )  # fmt: skip
    except RecorderError as error:
        raise UsageError(str(error)) from None
    lines = []
    if recorder.serve_uri is not None:
        uri = recorder.serve_uri
        lines.append(f"serving the recording live at {uri} (native viewer: `rerun {uri}`)")
    if recorder.web_url is not None:
        lines.append(f"web viewer: open {recorder.web_url}")
    if rotation.enabled and recorder.files:
        lines.append(f"recording to {recorder.files[0]}, rotated (the next file: {recorder.rec.next_path()})")
    for line in lines:
        print(f"rerun: {line}", file=sys.stderr, flush=True)
    return recorder


def close_recorder(recorder: Recorder) -> None:
    recorder.close()
    if len(recorder.files) > 1:
        deleted = {str(p) for p in recorder.rec.deleted}
        kept = [f for f in recorder.files if f not in deleted]
        note = f" ({len(recorder.files) - len(kept)} older ones deleted)" if deleted else ""
        print(f"rerun: the recording is in {len(recorder.files)} files, {kept[0]} .. {kept[-1]}{note}",
              file=sys.stderr, flush=True)  # fmt: skip


def load_places(path: str) -> dict[str, tuple[float, float]]:
    """--places: {"name": [x_m, y_m]} (UsageError naming the file and the problem)."""
    import json
    import math

    try:
        with open(path, encoding="utf-8") as handle:
            document = json.load(handle)
    except OSError as error:
        raise UsageError(f"--places: cannot read {path}: {error.strerror or error}") from None
    except json.JSONDecodeError as error:
        raise UsageError(f"--places: {path} is not JSON: {error}") from None
    if not isinstance(document, dict):
        raise UsageError(f'--places: {path} must hold an object {{"name": [x_m, y_m], ...}}')
    places: dict[str, tuple[float, float]] = {}
    for name, value in document.items():
        ok = isinstance(value, list) and len(value) == 2 and all(isinstance(v, int | float) for v in value)
        if not ok or not all(math.isfinite(v) for v in value):
            raise UsageError(f"--places: place {name!r} in {path} must be [x_m, y_m], got {value!r}")
        places[str(name)] = (float(value[0]), float(value[1]))
    return places


def host_config(args: argparse.Namespace, resolution_m: float) -> HostConfig:
    from corridor.cli.checks import check_non_negative, check_port, check_positive
    from corridor.host.config import HostConfig
    from corridor.host.fleet import FleetConfig
    from corridor.protocol.keys import KeyError_, check_id

    if not 0 <= args.grace <= 3600:
        raise UsageError("--grace must be within [0, 3600] seconds")
    if args.missions is not None and args.missions < 0:
        raise UsageError(f"--missions must not be negative, got {args.missions}")
    places = load_places(args.places) if getattr(args, "places", None) else {}
    trd = getattr(args, "trd_weight", None)
    if trd is not None and not (math.isfinite(trd) and 0 <= trd <= 100):
        raise UsageError(f"--trd-weight must be within [0, 100], got {trd}")
    if getattr(args, "capacity", 0) < 0:
        raise UsageError(f"--capacity must not be negative, got {args.capacity}")
    for flag in ("time_scale", "speed", "slack", "round_timeout", "startup_timeout", "mission_timeout"):
        check_positive(getattr(args, flag), flag="--" + flag.replace("_", "-"))
    check_non_negative(args.min_round, flag="--min-round")
    check_port(args.port, allow_zero=True)
    check_live_recording_flags(args)
    exploration = exploration_config(args, resolution_m)
    from corridor.agent_types_io import load_agent_types
    from corridor.traffic.agent_types import AgentTypeError

    try:
        agent_types = load_agent_types(args.agent_types)
    except AgentTypeError as error:
        raise UsageError(str(error)) from None
    missions = FleetConfig(
        missions_per_agent=args.missions or 0, time_scale=args.time_scale, speed_mps=args.speed, slack_s=args.slack,
        agent_types=agent_types, timeout_s=args.mission_timeout, seed=args.seed,
        grace_s=args.grace, serve=args.missions is None, assignment=getattr(args, "assignment", "arrival"),
        places=places, capacity=getattr(args, "capacity", 0), trd_weight=getattr(args, "trd_weight", None),
        layout_kind=getattr(args, "layout_kind", "auto"),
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
    from corridor.host.service import HostService
    from corridor.protocol.errors import TransportError
    from corridor.protocol.transport import open_bus

    workspace = load_map(args)
    config = host_config(args, workspace.resolution_m)
    stop = asyncio.Event()
    if install_signals:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
    recorder = open_recorder(args, config)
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
            summary = await service.run(stop)
            if args.save_map:
                save_explored_map(args.save_map, service)
            return summary
    except TransportError as error:
        raise UsageError(str(error)) from None
    finally:
        if recorder is not None:
            close_recorder(recorder)


def save_explored_map(path: str, service: Any) -> None:
    """--save-map: the 2D projection of the host's PF map (what it plans on) as YAML + PGM."""
    from corridor.export import ExportError, write_ros_map
    from corridor.traffic.pfmap import project_free

    pf = service.config.exploration.pf
    grid = project_free(
        service.session.snapshot(), threshold=pf.free_threshold, obstacle_share_max=pf.obstacle_share_max
    )
    workspace = service.workspace
    try:
        yaml_path, _ = write_ros_map(path, grid, resolution_m=workspace.resolution_m, origin_m=workspace.origin_m)
    except ExportError as error:
        log.error("--save-map: %s", error)
        return
    print(f"explored map saved: {yaml_path}", file=sys.stderr, flush=True)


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


def summary_dict(summary: HostSummary) -> dict[str, Any]:
    return asdict(summary)


def check_host_arguments(args: argparse.Namespace) -> None:
    """Every flag and path of `host` (and `up`), checked before anything starts (UsageError)."""
    from corridor.cli.checks import check_output_file

    workspace = load_map(args)
    host_config(args, workspace.resolution_m)
    if args.record:
        check_output_file(args.record, flag="--record", suffix=".rrd")
    if args.save_map:
        if not str(args.save_map).lower().endswith((".yaml", ".yml")):
            raise UsageError(f"--save-map expects a .yaml path (the .pgm goes beside it), got {args.save_map!r}")
        check_output_file(args.save_map, flag="--save-map")


def run(args: argparse.Namespace) -> int:
    from corridor.protocol.errors import TransportError
    from corridor.protocol.transport import load_config, loopback_host_config

    check_host_arguments(args)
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
