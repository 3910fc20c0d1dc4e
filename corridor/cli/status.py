"""`corridor status`: what a running host is doing, read over Zenoh (issue 11).

    corridor status [--port 7447 | --zenoh CONFIG] [--json]

The host's last `host/status` (phase, live agents, drops), the occupancy table
(`host/reservations`: reservations per agent) and the task book's counts (`host/task/query`).
A part the host does not answer (a batch host has no task interface; exploring, no table yet) is
reported as missing, not as an error; no status at all exits 1.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from collections import Counter
from typing import Any

from corridor.cli.client import add_client_arguments, check_client_arguments, header
from corridor.cli.common import emit_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_client_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from corridor.protocol.codec import decode, encode
    from corridor.protocol.errors import ProtocolError
    from corridor.protocol.messages import HostStatus, ReservationsReply, ReservationsRequest, TaskList, TaskQuery
    from corridor.protocol.transport import open_bus

    config, keys = check_client_arguments(args)

    async def main() -> dict[str, Any]:
        result: dict[str, Any] = {"status": None, "reservations": None, "tasks": None}
        async with open_bus(config) as bus:
            inbox = bus.subscribe(keys.host_status, maxsize=16)
            deadline = time.monotonic() + args.timeout
            while result["status"] is None and time.monotonic() < deadline:
                try:
                    async with asyncio.timeout(max(deadline - time.monotonic(), 0.01)):
                        received = await inbox.get()
                except TimeoutError:
                    break
                try:
                    status = decode(received.payload, expect=HostStatus)
                except ProtocolError:
                    continue
                result["status"] = {
                    "phase": status.phase, "step": status.step, "agents_alive": list(status.agents_alive),
                    "scans": status.scans, "coverage": status.coverage, "message": status.message,
                    "dropped": {f"{r}/{a}": n for r, a, n in zip(status.dropped_reasons, status.dropped_agents,
                                                                  status.dropped_counts, strict=True)},
                }  # fmt: skip
            request = ReservationsRequest(**header(args), filter_agent_id="", t_from_s=0.0)
            replies = await bus.query(keys.host_reservations, encode(request), timeout_s=min(args.timeout, 3.0))
            if replies:
                table = decode(replies[0], expect=ReservationsReply)
                result["reservations"] = {"version": table.version, "rows": len(table.segment_ids),
                                          "per_agent": dict(sorted(Counter(table.agent_ids).items()))}  # fmt: skip
            query = TaskQuery(**header(args), task_id="", state="", assigned="", limit=1)
            replies = await bus.query(keys.task_query, encode(query), timeout_s=min(args.timeout, 3.0))
            if replies:
                listed = decode(replies[0], expect=TaskList)
                result["tasks"] = dict(zip(listed.count_states, listed.count_values, strict=True))
        return result

    result = asyncio.run(main())
    if args.json:
        emit_json(result)
    else:
        status = result["status"]
        if status is not None:
            print(f"host: {status['phase']}  {status['message']}")
            print(f"agents alive ({len(status['agents_alive'])}): {', '.join(status['agents_alive']) or '-'}")
            drops = status["dropped"]
            print("dropped: " + (", ".join(f"{k} {v}" for k, v in drops.items()) if drops else "none"))
        table = result["reservations"]
        print("reservations: " + ("not answered (no mission phase yet)" if table is None else
                                  f"{table['rows']} rows, table version {table['version']}"))  # fmt: skip
        tasks = result["tasks"]
        print("tasks: " + ("not answered (a batch host, or not serving yet)" if tasks is None else
                           ", ".join(f"{k} {v}" for k, v in tasks.items())))  # fmt: skip
    if result["status"] is None:
        print(f"corridor status: no host status on {keys.host_status} within {args.timeout:.0f} s: is the host "
              "running on this fleet and port/config?", file=sys.stderr)  # fmt: skip
        return 1
    return 0
