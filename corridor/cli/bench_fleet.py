"""`corridor bench fleet`: N simulated agents executing plans over Zenoh, state at 10 Hz each, and
the host-side monitor keeping up with them.

Setup: this process is the host (a Zenoh peer listening on a free loopback port). The agents run
as `corridor agent --count K` processes (one per core by default), each robot with its own id, key
space and liveliness token. Every agent gets a `PlanCommand` (reliable) with a trajectory that
outlasts the measurement; it follows it and publishes `AgentState` at `--rate-hz`.

The monitor does per state what the host's mission monitor does: decode and validate the payload,
check the sender and `seq`, append to the agent's track and match the position on its plan
(lateness). Latency is measured from the agent's `stamp_ns` to the end of that processing (same
machine, one clock). "Kept up" means: no state dropped by the bounded inbox, and the inbox backlog
at the end no larger than one round of states.

Output: agents, state_msgs_per_s (processed), expected_msgs_per_s, p50/p99/max latency in ms,
max and final backlog, dropped, kept_up. `--json` prints one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from typing import Any

from corridor.cli.main import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--agents", type=int, default=50, help="simulated agents (50)")
    parser.add_argument("--processes", type=int, default=2, help="agent processes to spread them over (2)")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="state rate per agent (10)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds measured after warm-up (10)")
    parser.add_argument("--warmup", type=float, default=2.0, help="seconds before measuring (2)")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


async def _bench(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from corridor.protocol.codec import decode, encode
    from corridor.protocol.errors import ProtocolError
    from corridor.protocol.keys import KeyError_, Keys
    from corridor.protocol.messages import AgentState, PlanCommand
    from corridor.protocol.transport import loopback_host_config, open_bus
    from corridor.traffic.execution import match_on_plan

    keys = Keys("bench")
    port = _free_port()
    ids = [f"b{i + 1}" for i in range(args.agents)]
    per = math.ceil(args.agents / args.processes)
    groups = [ids[i : i + per] for i in range(0, len(ids), per)]
    processes: list[asyncio.subprocess.Process] = []
    async with open_bus(loopback_host_config(port)) as bus:
        inbox = bus.subscribe(keys.all_states, maxsize=100_000)
        alive = bus.watch_liveliness(keys.alive_agents)
        first = 1
        for group in groups:
            command = [
                sys.executable, "-m", "corridor.cli.main", "agent", "--id", "b", "--count", str(len(group)),
                "--first", str(first), "--fleet", "bench", "--port", str(port), "--fleet-size", str(args.agents),
                "--index", str(first - 1), "--state-rate-hz", str(args.rate_hz), "--exit-with-parent",
            ]  # fmt: skip
            processes.append(await asyncio.create_subprocess_exec(*command, stdin=asyncio.subprocess.DEVNULL))
            first += len(group)
        try:
            seen: set[str] = set()
            async with asyncio.timeout(60):
                while len(seen) < args.agents:
                    event = await alive.get()
                    if event.alive:
                        seen.add(keys.agent_id_of(event.key))
            # a back-and-forth trajectory per agent that outlasts the run (mission time = wall time)
            epoch_ns = time.time_ns()
            span_s = args.warmup + args.duration + 30.0
            times = np.arange(0.0, span_s, 0.5)
            plans: dict[str, tuple[Any, Any]] = {}
            for k, agent_id in enumerate(ids):
                x0, y0 = 2.0 + (k % 20) * 2.0, 2.0 + (k // 20) * 2.0
                xs = x0 + 0.5 * np.abs(np.sin(times / 4.0))
                ys = np.full_like(times, y0)
                plans[agent_id] = (times, np.column_stack([xs, ys]))
                plan = PlanCommand(
                    agent_id=agent_id, seq=k + 1, stamp_ns=time.time_ns(), plan_id=f"{agent_id}.bench", mission_index=0,
                    epoch_ns=epoch_ns, time_scale=1.0, times_s=tuple(times.tolist()), xs_m=tuple(xs.tolist()),
                    ys_m=tuple(ys.tolist()), segment_ids=("bench",), t_in_s=(0.0,), t_out_s=(span_s,),
                )  # fmt: skip
                bus.put(keys.agent_cmd(agent_id), encode(plan))
            last_seq: dict[str, int] = {}
            matched: dict[str, int] = {}
            latencies_ms: list[float] = []
            processed = bad = 0
            max_backlog = 0
            start = time.monotonic() + args.warmup
            stop = start + args.duration
            dropped_at_start = 0
            measuring = False
            while time.monotonic() < stop:
                try:
                    async with asyncio.timeout(0.5):
                        received = await inbox.get()
                except TimeoutError:
                    continue
                now = time.monotonic()
                if not measuring and now >= start:
                    measuring, dropped_at_start = True, inbox.dropped
                try:
                    sender = keys.agent_id_of(received.key)
                    state = decode(received.payload, expect=AgentState)
                except (ProtocolError, KeyError_):
                    bad += 1
                    continue
                if state.agent_id != sender or state.seq <= last_seq.get(sender, -1):
                    bad += 1
                    continue
                last_seq[sender] = state.seq
                plan_times, plan_points = plans[sender]
                match = match_on_plan(
                    plan_times, plan_points, (state.x_m, state.y_m), state.sim_time_s, from_index=matched.get(sender, 0)
                )
                matched[sender] = match.index
                if measuring:
                    processed += 1
                    latencies_ms.append((time.time_ns() - state.stamp_ns) / 1e6)
                    max_backlog = max(max_backlog, inbox.qsize())
            backlog = inbox.qsize()
            dropped = inbox.dropped - dropped_at_start
        finally:
            for process in processes:
                if process.returncode is None:
                    process.terminate()
            for process in processes:
                try:
                    async with asyncio.timeout(10):
                        await process.wait()
                except TimeoutError:
                    process.kill()
                    await process.wait()
    lat = np.array(latencies_ms) if latencies_ms else np.array([math.nan])
    round_size = args.agents
    return {
        "agents": args.agents,
        "processes": len(groups),
        "rate_hz": args.rate_hz,
        "duration_s": args.duration,
        "state_msgs_per_s": processed / args.duration,
        "expected_msgs_per_s": args.agents * args.rate_hz,
        "p50_state_latency_ms": float(np.percentile(lat, 50)),
        "p99_state_latency_ms": float(np.percentile(lat, 99)),
        "max_state_latency_ms": float(np.max(lat)),
        "max_backlog": max_backlog,
        "final_backlog": backlog,
        "dropped": dropped,
        "bad": bad,
        "kept_up": dropped == 0 and backlog <= round_size,
    }


def run(args: argparse.Namespace) -> int:
    if args.agents < 1 or args.processes < 1 or args.rate_hz <= 0 or args.duration <= 0:
        raise UsageError("--agents, --processes, --rate-hz and --duration must be positive")
    print(
        f"bench fleet: {args.agents} agents in {args.processes} process(es) at {args.rate_hz:g} Hz, "
        f"{args.warmup:g} s warm-up + {args.duration:g} s",
        file=sys.stderr,
        flush=True,
    )
    result = asyncio.run(_bench(args))
    for key, value in result.items():
        print(f"  {key:<22} {value:.3f}" if isinstance(value, float) else f"  {key:<22} {value}")
    if args.json:
        print(json.dumps(result))
    return 0 if result["kept_up"] else 1
