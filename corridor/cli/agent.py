"""`corridor agent`: one simulated robot process, or `--count K` robots in one process.

    corridor agent --id r3 [--zenoh deploy/agent.json5] [--map hall] [--seed 0] [--fleet-size 6]
    corridor agent --id r --count 50 --first 1          # r1 .. r50 in one process

Each robot is a SimRobot (kinematics eqs 1-2, 16 sonars) at `start_poses(map, fleet_size, seed)[index]`
with sonar seed `robot_seed(seed, index)`, so the host, `corridor up` and `corridor explore` agree
on the fleet. The index of `--id r3` is 2 (trailing digits minus one) unless `--index` is given.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import re
import signal
from typing import TYPE_CHECKING

from corridor.cli.main import UsageError

if TYPE_CHECKING:
    from corridor.agents.runtime import Fault
    from corridor.protocol.keys import Keys
    from corridor.traffic.world import Workspace

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", dest="agent_id", required=True, help="agent id (a prefix with --count)")
    parser.add_argument("--count", type=int, default=1, help="simulated robots in this process (default 1)")
    parser.add_argument(
        "--first",
        type=int,
        default=None,
        help="first number appended to the prefix (--id b --first 2 runs b2; with --count K: b2..b{K+1}) "
        "(default: %(default)s: 1 with --count > 1, the id as given otherwise)",
    )
    parser.add_argument("--index", type=int, default=None, help="0-based start-pose index (default: from the id)")
    parser.add_argument("--fleet-size", type=int, default=None, help="robots in the fleet (for start poses)")
    parser.add_argument("--zenoh", metavar="CONFIG", default=None, help="Zenoh JSON5 config (default: loopback peer)")
    parser.add_argument("--port", type=int, default=7447, help="host port on loopback when no --zenoh (7447)")
    parser.add_argument("--fleet", default="default", help="fleet name in the key space (default 'default')")
    parser.add_argument("--map", default="hall", help="built-in map name or map file (the simulated world)")
    parser.add_argument("--resolution", type=float, default=None, help="metres per cell for image maps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--state-rate-hz", type=float, default=10.0, help="state rate while executing (10)")
    parser.add_argument("--fault", default=None, help="inject a fault: delay:AT_S:DURATION_S (mission time)")
    parser.add_argument("--exit-with-parent", action="store_true", help="stop when the parent process dies")
    parser.add_argument(
        "--state-when-idle", action="store_true", help="publish state before the first plan too (benchmarks)"
    )


def index_from_id(agent_id: str) -> int | None:
    match = re.search(r"(\d+)$", agent_id)
    return int(match.group(1)) - 1 if match else None


def run(args: argparse.Namespace) -> int:
    from corridor.agents.runtime import Fault
    from corridor.maps import load_workspace
    from corridor.protocol.keys import KeyError_, Keys, check_id
    from corridor.traffic.world import WorkspaceError

    if args.count < 1:
        raise UsageError("--count must be at least 1")
    if args.first is not None and args.first < 0:
        raise UsageError("--first must not be negative")
    if args.count == 1 and args.first is None:
        ids = [args.agent_id]
    else:
        first = 1 if args.first is None else args.first
        ids = [f"{args.agent_id}{first + i}" for i in range(args.count)]
    try:
        keys = Keys(args.fleet)
        for agent_id in ids:
            check_id("agent id", agent_id)
    except KeyError_ as error:
        raise UsageError(str(error)) from None
    try:
        workspace = load_workspace(args.map, resolution_m=args.resolution)
    except WorkspaceError as error:
        raise UsageError(str(error)) from None
    fault = None
    if args.fault:
        parts = args.fault.split(":")
        try:
            if len(parts) != 3 or parts[0] != "delay":
                raise ValueError
            fault = Fault(kind=parts[0], at_s=float(parts[1]), duration_s=float(parts[2]))
        except ValueError:
            raise UsageError(f"--fault {args.fault!r}: expected delay:AT_S:DURATION_S") from None
    indices = []
    for offset, agent_id in enumerate(ids):
        index = args.index + offset if args.index is not None else index_from_id(agent_id)
        indices.append(offset if index is None else index)
    fleet_size = args.fleet_size if args.fleet_size is not None else max(indices) + 1
    if min(indices) < 0 or max(indices) >= fleet_size:
        raise UsageError(f"start-pose index {max(indices)} is outside a fleet of {fleet_size}")
    return asyncio.run(_serve(args, keys, workspace, ids, indices, fleet_size, fault))


async def _serve(
    args: argparse.Namespace,
    keys: Keys,
    workspace: Workspace,
    ids: list[str],
    indices: list[int],
    fleet_size: int,
    fault: Fault | None,
) -> int:
    from corridor.agents.runtime import AgentRuntime
    from corridor.protocol.errors import TransportError
    from corridor.protocol.transport import load_config, loopback_agent_config, open_bus
    from corridor.traffic.exploration import ExplorationConfig
    from corridor.traffic.robot import SimRobot, robot_seed, start_poses

    defaults = ExplorationConfig(n_agents=fleet_size, seed=args.seed)
    poses = start_poses(workspace, n_agents=fleet_size, seed=args.seed, radius_m=defaults.robot_radius_m)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    parent = os.getppid()

    async def watch_parent() -> None:
        while not stop.is_set():
            if os.getppid() != parent:
                log.warning("parent process is gone: stopping")
                stop.set()
            await asyncio.sleep(0.5)

    try:
        config = load_config(args.zenoh) if args.zenoh else loopback_agent_config(args.port)
    except TransportError as error:
        raise UsageError(str(error)) from None
    async with open_bus(config) as bus:
        runtimes = [
            AgentRuntime(
                bus=bus,
                keys=keys,
                agent_id=agent_id,
                robot=SimRobot(
                    workspace=workspace,
                    pose=poses[index],
                    sonar=defaults.sonar,
                    radius_m=defaults.robot_radius_m,
                    seed=robot_seed(args.seed, index),
                ),
                max_range_m=defaults.sonar.max_range_m,
                state_rate_hz=args.state_rate_hz,
                fault=fault,
                state_when_idle=args.state_when_idle,
            )
            for agent_id, index in zip(ids, indices, strict=True)
        ]
        async with asyncio.TaskGroup() as group:
            if args.exit_with_parent:
                group.create_task(watch_parent())
            tasks = [group.create_task(runtime.run(stop)) for runtime in runtimes]
            await asyncio.wait(tasks)
            stop.set()
    bad = sum(runtime.counters.bad_commands for runtime in runtimes)
    log.info("agents %s stopped (%d bad commands dropped)", ",".join(ids), bad)
    return 0
