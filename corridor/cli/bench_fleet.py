"""`corridor bench fleet`: the real host with K agents in a few processes, state ingest measured.

Map: by default a seeded generated warehouse (`gen-warehouse`, 52 × 45 m, 3 m aisles: two-lane
one-way corridors with docks), big enough that hundreds of agents can stand on their segments.

Setup: this process runs the host (`host.service.HostService`, the same service `corridor host`
runs) as a Zenoh peer on a free loopback port, with exploration skipped (`map_source="truth"`:
round 0 for the start poses, then the layout is built from the true map). The agents run as
`corridor agent --count C` processes (`--processes`, default 2), publishing `AgentState` at
`--rate-hz` from the start (`--state-when-idle`), on plans or waiting for one. The host runs its
mission phase: the traffic core on its worker thread dispatches missions (many per agent, so they
keep moving), re-plans, answers queries. A fleet larger than the map's docks is allowed here:
agents without a free dock wait (and keep reporting).

Measured after `--warmup` seconds, for `--duration` seconds:
- `states_per_s`: states the core processed per second (`offered_per_s`: what reached the host);
- `p50/p99/max_state_latency_ms`: agent publish (`stamp_ns`) → processed by the core (one clock);
- `loop_lag_p99/max_ms`: how late a 5 ms sleep on the host's event loop wakes up;
- `plan_request_p50/p99_ms`: `host/plan` queries (single-agent safe path between two random free
  points) sent by this process while the fleet runs, one after the other;
- `dropped`: states the host's bounded inbox dropped; `kept_up`: nothing dropped, at least 98 % of
  what reached the host processed, and the backlog at the end below one round of states.

`--json` prints one JSON object as the last line. Exit code 1 when it did not keep up.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import socket
import sys
import time
from collections.abc import Sequence
from typing import Any

from corridor.cli.main import UsageError

GENERATED = "gen-warehouse"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--agents", type=int, default=50, help="simulated agents (default: %(default)s)")
    parser.add_argument("--processes", type=int, default=2, help="agent processes (default: %(default)s)")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="state rate per agent (default: %(default)s)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds measured (default: %(default)s)")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring (default: %(default)s)")
    parser.add_argument(
        "--map",
        default=GENERATED,
        help=f"built-in map, map file, or {GENERATED!r}: a seeded 52 x 45 m warehouse with 3 m aisles "
        "(default: %(default)s)",
    )
    parser.add_argument("--resolution", type=float, default=None, help="metres per cell (default: %(default)s)")
    parser.add_argument("--time-scale", type=float, default=1.0, help="mission clock scale (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="start poses and missions (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def write_generated_warehouse(seed: int, agents: int) -> str:
    """A seeded warehouse (traffic.mapgen: 5 × R shelf blocks, R = max(8, ⌈agents / 25⌉), 3 m
    aisles, 1 m cells: 52 × 45 m for up to 200 agents) written as a MovingAI map into a temporary
    directory (the agent processes read it too)."""
    import tempfile
    from pathlib import Path

    from corridor.traffic.mapgen import aisle_warehouse

    blocked = aisle_warehouse(
        seed=seed,
        shelf_columns=5,
        shelf_rows=max(8, math.ceil(agents / 25)),
        shelf_length=6,
        shelf_depth=2,
        aisle_cells=3,
        margin_cells=4,
    )
    rows = ["".join("@" if cell else "." for cell in row) for row in blocked]
    text = f"type octile\nheight {blocked.shape[0]}\nwidth {blocked.shape[1]}\nmap\n" + "\n".join(rows) + "\n"
    path = Path(tempfile.mkdtemp(prefix="corridor-bench-")) / f"warehouse-{seed}.map"
    path.write_text(text)
    return str(path)


async def spawn_agents(
    args: argparse.Namespace, port: int, per: int, extra: list[str] | None = None
) -> dict[str, asyncio.subprocess.Process]:
    """`corridor agent --count` processes of `per` agents each (ids b1..bN, fleet `bench`) on the
    benchmark's map, stopping when this process dies."""
    processes: dict[str, asyncio.subprocess.Process] = {}
    for first in range(1, args.agents + 1, per):
        count = min(per, args.agents - first + 1)
        command = [
            sys.executable, "-m", "corridor.cli.main", "agent", "--id", "b", "--first", str(first),
            "--count", str(count), "--fleet", "bench", "--port", str(port), "--map", args.map,
            "--seed", str(args.seed), "--fleet-size", str(args.agents), "--exit-with-parent", *(extra or []),
        ]  # fmt: skip
        if args.resolution is not None:
            command += ["--resolution", str(args.resolution)]
        processes[f"b{first}"] = await asyncio.create_subprocess_exec(*command, stdin=asyncio.subprocess.DEVNULL)
    return processes


async def until_executing(
    service: Any, host: asyncio.Task[Any], *, timeout_s: float,
    processes: dict[str, asyncio.subprocess.Process] | None = None,
) -> None:  # fmt: skip
    """Wait until the host's mission phase runs. RuntimeError if the host ended first, or if an
    agent process of `processes` exited first (its stderr, passed through, says why)."""
    async with asyncio.timeout(timeout_s):
        while service.state.phase != "executing" or service.fleet is None or service.fleet.core is None:
            if host.done():
                raise RuntimeError(f"the host ended before its mission phase: {service.failure}")
            dead = {name: p.returncode for name, p in (processes or {}).items() if p.returncode is not None}
            if dead:
                codes = ", ".join(f"{name} (exit {code})" for name, code in sorted(dead.items()))
                raise RuntimeError(f"agent process(es) ended before the mission began: {codes}; see their errors above")
            await asyncio.sleep(0.1)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile of `values` (nan when there are none)."""
    import numpy as np

    return float(np.percentile(np.asarray(values), q)) if len(values) else math.nan


def _tail(values: Any, since_count: int, total_count: int) -> Sequence[float]:
    """The samples appended after the counter read `since_count` (the ring keeps the newest)."""
    return values.newest(total_count - since_count)


async def _plan_requests(bus: Any, keys: Any, workspace: Any, stop: asyncio.Event, seed: int) -> list[float]:
    import numpy as np

    from corridor.protocol.codec import decode, encode
    from corridor.protocol.messages import PlanReply, PlanRequest

    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(workspace.free)
    latencies: list[float] = []
    seq = 0
    while not stop.is_set():
        a, b = rng.integers(len(rows), size=2)
        (x0, y0), (x1, y1) = (
            workspace.centre_of(int(cols[a]), int(rows[a])),
            workspace.centre_of(int(cols[b]), int(rows[b])),
        )
        seq += 1
        request = PlanRequest(
            agent_id="bench", seq=seq, stamp_ns=time.time_ns(), start_x_m=x0, start_y_m=y0, goal_x_m=x1, goal_y_m=y1,
            mode="safe",
        )  # fmt: skip
        started = time.perf_counter()
        replies = await bus.query(keys.host_plan, encode(request), timeout_s=10.0)
        if replies:
            decode(replies[0], expect=PlanReply)
            latencies.append((time.perf_counter() - started) * 1e3)
        await asyncio.sleep(0.05)
    return latencies


async def _bench(args: argparse.Namespace) -> dict[str, Any]:
    from corridor.cli.common import load_workspace_or_exit
    from corridor.cli.up import stop_processes
    from corridor.host.config import HostConfig
    from corridor.host.fleet import FleetConfig
    from corridor.host.service import HostService
    from corridor.protocol.transport import loopback_host_config, open_bus
    from corridor.traffic.exploration import ExplorationConfig

    map_spec, resolution = args.map, args.resolution
    if args.map == GENERATED:
        map_spec, resolution = write_generated_warehouse(args.seed, args.agents), 1.0
    args.map, args.resolution = map_spec, resolution
    workspace = load_workspace_or_exit(map_spec, resolution)
    from corridor.traffic.robot import start_poses

    try:
        start_poses(workspace, n_agents=args.agents, seed=args.seed, radius_m=0.25)
    except ValueError as error:
        raise UsageError(str(error)) from None
    port = free_port()
    span_s = args.warmup + args.duration
    config = HostConfig(
        fleet="bench", expected_agents=args.agents,
        exploration=ExplorationConfig(n_agents=args.agents, steps=0, seed=args.seed),
        round_timeout_s=60.0, startup_timeout_s=120.0,
        missions=FleetConfig(
            missions_per_agent=1000, time_scale=args.time_scale, timeout_s=span_s + 120.0, seed=args.seed,
            docks_required=False, until_stopped=True,
        ),
        map_source="truth",
    )  # fmt: skip
    per = math.ceil(args.agents / args.processes)
    processes: dict[str, asyncio.subprocess.Process] = {}
    stop = asyncio.Event()
    async with open_bus(loopback_host_config(port)) as bus:
        service = HostService(bus=bus, workspace=workspace, config=config)
        host = asyncio.create_task(service.run(stop))
        try:
            extra = ["--state-rate-hz", str(args.rate_hz), "--state-when-idle"]
            processes.update(await spawn_agents(args, port, per, extra))
            await until_executing(service, host, timeout_s=300.0)
            fleet = service.fleet
            await asyncio.sleep(args.warmup)
            m = fleet.metrics
            inbox = fleet.states
            done0, lag0 = m.states_processed, m.lag_samples
            received0, dropped0 = inbox.received, inbox.dropped
            plan_stop = asyncio.Event()
            plans = asyncio.create_task(_plan_requests(bus, service.keys, workspace, plan_stop, args.seed))
            started = time.monotonic()
            await asyncio.sleep(args.duration)
            elapsed = time.monotonic() - started
            plan_stop.set()
            plan_ms = await plans
            done1, received1, dropped1 = m.states_processed, inbox.received, inbox.dropped
            backlog = inbox.qsize()
            latency_ms = _tail(m.state_latency_ms, done0, done1)
            lag_ms = _tail(m.loop_lag_ms, lag0, m.lag_samples)
        finally:
            stop.set()
            summary = await host
            await stop_processes(processes, 5.0)
    processed = done1 - done0
    offered = received1 - received0
    dropped = dropped1 - dropped0
    return {
        "agents": args.agents,
        "processes": len(processes),
        "map": args.map,
        "rate_hz": args.rate_hz,
        "duration_s": elapsed,
        "states_per_s": processed / elapsed,
        "offered_per_s": offered / elapsed,
        "expected_per_s": args.agents * args.rate_hz,
        "p50_state_latency_ms": percentile(latency_ms, 50),
        "p99_state_latency_ms": percentile(latency_ms, 99),
        "max_state_latency_ms": max(latency_ms, default=math.nan),
        "loop_lag_p99_ms": percentile(lag_ms, 99),
        "loop_lag_max_ms": max(lag_ms, default=math.nan),
        "plan_requests": len(plan_ms),
        "plan_request_p50_ms": percentile(plan_ms, 50),
        "plan_request_p99_ms": percentile(plan_ms, 99),
        "dropped": dropped,
        "final_backlog": backlog,
        "missions_completed": summary.missions_completed,
        "replans": summary.replans,
        "kept_up": dropped == 0 and processed >= 0.98 * offered and backlog <= args.agents,
    }


def run(args: argparse.Namespace) -> int:
    if args.agents < 1 or args.processes < 1 or args.rate_hz <= 0 or args.duration <= 0 or args.warmup < 0:
        raise UsageError("--agents, --processes, --rate-hz and --duration must be positive, --warmup >= 0")
    if not args.time_scale > 0:
        raise UsageError("--time-scale must be positive")
    print(
        f"bench fleet: real host, {args.agents} agents in {min(args.processes, args.agents)} process(es) at "
        f"{args.rate_hz:g} Hz on {args.map}, {args.warmup:g} s warm-up + {args.duration:g} s",
        file=sys.stderr,
        flush=True,
    )
    result = asyncio.run(_bench(args))
    for key, value in result.items():
        text = f"{value:.3f}" if isinstance(value, float) else str(value)
        print(f"  {key:<22} {text}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        from corridor.cli.common import _clean

        print(json.dumps(_clean(result)))
    return 0 if result["kept_up"] else 1
