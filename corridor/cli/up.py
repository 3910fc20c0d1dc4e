"""`corridor up`: the whole mission in one command — the host plus N agent processes over Zenoh.

    corridor up [--agents 6] [--steps 40] [--strategy directional-1] [--map hall] [--seed 0]
                [--missions 1] [--time-scale 10] [--record runs/demo.rrd] [--json]

The host runs in this process (its own Zenoh session, listening on tcp/127.0.0.1:PORT, a free port
unless `--port` is given); each agent is a separate `corridor agent` process that talks to it only
over Zenoh. With no flags: Table 1 exploration on the default map, then one mission per agent on
the lanes built from the explored map (`--missions 0`: explore only), recorded under runs/.

Shutdown: at the end of the mission the host dismisses the fleet (StopCommand); Ctrl-C (SIGINT) or
SIGTERM ends the mission early the same way. Agents that have not exited 5 s later get SIGTERM,
then SIGKILL; agents also stop by themselves if this process dies (`--exit-with-parent`). No
orphan, no hang.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import socket
import sys
import time
from pathlib import Path

from corridor.cli.common import add_exploration_arguments, print_summary
from corridor.cli.host import add_host_arguments, serve_host, summary_dict
from corridor.cli.main import UsageError

log = logging.getLogger(__name__)

AGENT_EXIT_GRACE_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_exploration_arguments(parser)
    add_host_arguments(parser)
    parser.set_defaults(port=0, missions=1)
    parser.add_argument("--no-record", action="store_true", help="do not write a Rerun recording")
    parser.add_argument(
        "--agents-per-process",
        type=int,
        default=None,
        help="simulated agents per `corridor agent` process (default: %(default)s: 1 up to 8 agents, else 50; "
        "an agent with --agent-fault always gets its own)",
    )
    parser.add_argument(
        "--agent-fault",
        action="append",
        default=[],
        metavar="ID=delay:AT:DUR",
        help="inject a fault into one agent (repeatable)",
    )


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def agent_groups(args: argparse.Namespace) -> list[tuple[int, int]]:
    """(first number, count) of every agent process: agents r1..rN packed `--agents-per-process`
    to a process (an agent with an injected fault alone in its own)."""
    per = args.agents_per_process or (1 if args.agents <= 8 else 50)
    faulty = {int(f.partition("=")[0][1:]) for f in args.agent_fault if f.partition("=")[0][1:].isdigit()}
    groups: list[tuple[int, int]] = []
    number = 1
    while number <= args.agents:
        if number in faulty:
            groups.append((number, 1))
            number += 1
            continue
        count = 0
        while count < per and number + count <= args.agents and number + count not in faulty:
            count += 1
        groups.append((number, count))
        number += count
    return groups


def agent_command(args: argparse.Namespace, agent_id: str, port: int, *, first: int, count: int) -> list[str]:
    command = [
        sys.executable,
        "-m",
        "corridor.cli.main",
        "agent",
        "--id",
        agent_id,
        "--first",
        str(first),
        "--count",
        str(count),
        "--port",
        str(port),
        "--fleet",
        args.fleet,
        "--map",
        args.map,
        "--seed",
        str(args.seed),
        "--fleet-size",
        str(args.agents),
        "--exit-with-parent",
    ]
    if args.resolution is not None:
        command += ["--resolution", str(args.resolution)]
    for fault in args.agent_fault:
        target, _, spec = fault.partition("=")
        if count == 1 and target == f"{agent_id}{first}":
            command += ["--fault", spec]
    return command


async def stop_processes(processes: dict[str, asyncio.subprocess.Process], grace_s: float) -> dict[str, int]:
    """Wait for the agents to exit, then SIGTERM, then SIGKILL; returns their exit codes."""

    async def settle(agent_id: str, process: asyncio.subprocess.Process) -> tuple[str, int]:
        try:
            async with asyncio.timeout(grace_s):
                return agent_id, await process.wait()
        except TimeoutError:
            pass
        log.warning("agent %s did not exit: SIGTERM", agent_id)
        process.terminate()
        try:
            async with asyncio.timeout(grace_s):
                return agent_id, await process.wait()
        except TimeoutError:
            log.warning("agent %s ignored SIGTERM: SIGKILL", agent_id)
            process.kill()
            return agent_id, await process.wait()

    results = await asyncio.gather(*(settle(a, p) for a, p in processes.items()))
    return dict(results)


async def launch(args: argparse.Namespace) -> tuple[dict[str, object], bool]:
    from corridor.protocol.transport import loopback_host_config

    port = args.port or free_port()
    groups = agent_groups(args)
    processes: dict[str, asyncio.subprocess.Process] = {}
    started = time.monotonic()
    print(
        f"corridor up: host on tcp/127.0.0.1:{port}, starting {args.agents} agents in {len(groups)} process(es)",
        file=sys.stderr,
        flush=True,
    )
    try:
        for first, count in groups:
            name = f"r{first}" if count == 1 else f"r{first}-r{first + count - 1}"
            processes[name] = await asyncio.create_subprocess_exec(
                *agent_command(args, "r", port, first=first, count=count), stdin=asyncio.subprocess.DEVNULL
            )
        summary = await serve_host(args, loopback_host_config(port))
    finally:
        codes = await stop_processes(processes, AGENT_EXIT_GRACE_S)
    result = summary_dict(summary)
    result["agent_exit_codes"] = codes
    result["wall_s"] = time.monotonic() - started
    return result, summary.failure is None


def run(args: argparse.Namespace) -> int:
    if not args.record and not args.no_record:
        args.record = str(Path("runs") / f"up-{time.strftime('%Y%m%d-%H%M%S')}.rrd")
    if args.no_record:
        args.record = None
    from corridor.cli.common import load_map

    load_map(args)  # a missing map is a usage error before any process starts
    if args.agents_per_process is not None and args.agents_per_process < 1:
        raise UsageError("--agents-per-process must be at least 1")
    for fault in args.agent_fault:
        target, _, spec = fault.partition("=")
        if not (target.startswith("r") and target[1:].isdigit() and 1 <= int(target[1:]) <= args.agents) or not spec:
            raise UsageError(f"--agent-fault {fault!r}: expected rN=delay:AT:DUR with 1 <= N <= --agents")
    # The agents handle SIGINT themselves; the host's handler is installed in serve_host.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    result, ok = asyncio.run(launch(args))
    print_summary(result, as_json=args.json, title="corridor up: summary")
    return 0 if ok else 1
