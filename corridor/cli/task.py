"""`corridor task`: submit, list, show and cancel tasks of a running service (issue 11).

    corridor task submit --stops dock:3,dock:7 [--agent r2] [--priority 5] [--after 120]
    corridor task list [--state queued] [--agent r2] [--limit 20]
    corridor task show t12
    corridor task cancel t12
    corridor task watch            # the stream of task events, until Ctrl-C

A stop is `dock:<n>`, `place:<name>` (the host's --places file) or `xy:<x>,<y>` in metres (the
nearest dock). A refusal (unknown place, unreachable, no agent of that type) is printed with its
reason and exits 1; no reply exits 1 with what to check. A submission carries a request id of
its own: asked again while the host is busy (the client asks every second until `--timeout`), it
makes one task, and every answer names that one.
"""

from __future__ import annotations

import argparse
import math
import sys
import uuid
from typing import Any

from corridor.cli.client import NoReply, add_client_arguments, ask, check_client_arguments, header
from corridor.cli.common import emit_json
from corridor.cli.main import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    submit = sub.add_parser("submit", help="submit a task (prints its id)")
    submit.add_argument("--stops", required=True, help="comma-separated stops: dock:3,place:packing,xy:4.5,2.0")
    submit.add_argument("--agent", default="", help="only this agent may take it")
    submit.add_argument("--type", dest="agent_type", default="", help="only agents of this type may take it")
    submit.add_argument("--priority", type=int, default=0, help="higher first, within [-1000, 1000]")
    submit.add_argument("--after", type=float, default=0.0, help="earliest start, mission seconds")
    listing = sub.add_parser("list", help="tasks, newest first")
    listing.add_argument("--state", default="", help="queued, assigned, active, done, failed or cancelled")
    listing.add_argument("--agent", default="", help="only this agent's tasks")
    listing.add_argument("--limit", type=int, default=50, help="at most this many rows")
    show = sub.add_parser("show", help="one task")
    show.add_argument("task_id")
    cancel = sub.add_parser("cancel", help="cancel a task")
    cancel.add_argument("task_id")
    watch = sub.add_parser("watch", help="print task events as they happen (Ctrl-C to stop)")
    watch.add_argument("--count", type=int, default=0, help="stop after this many events (0: never)")
    for p in (submit, listing, show, cancel, watch):
        add_client_arguments(p)


def split_stops(text: str) -> tuple[str, ...]:
    """`dock:3,xy:4.5,2.0,place:a` → ('dock:3', 'xy:4.5,2.0', 'place:a'): a comma after xy:<x> is its y."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    stops: list[str] = []
    for part in parts:
        if stops and stops[-1].startswith("xy:") and stops[-1].count(",") == 0 and ":" not in part:
            stops[-1] += "," + part
        else:
            stops.append(part)
    if not stops:
        raise UsageError("--stops: give at least one stop, e.g. --stops dock:3,dock:7")
    return tuple(stops)


def rows_of(reply: Any) -> list[dict[str, Any]]:
    return [
        {
            "task_id": reply.task_ids[i], "state": reply.states[i], "agent": reply.agents[i], "stops": reply.stops[i],
            "stop_index": reply.stop_index[i], "priority": reply.priorities[i], "submitted_s": reply.submitted_s[i],
            "finished_s": None if reply.finished_s[i] < 0 else reply.finished_s[i], "why": reply.whys[i],
        }  # fmt: skip
        for i in range(len(reply.task_ids))
    ]


def print_rows(rows: list[dict[str, Any]]) -> None:
    print(f"{'task':<8} {'state':<10} {'agent':<8} {'stop':>5}  {'prio':>4}  {'submitted':>9}  stops / why")
    for r in rows:
        total = r["stops"].count(",") + 1 if r["stops"] else 0
        why = f"  ({r['why']})" if r["why"] else ""
        print(f"{r['task_id']:<8} {r['state']:<10} {r['agent'] or '-':<8} {r['stop_index']:>2}/{total:<2}  "
              f"{r['priority']:>4}  {r['submitted_s']:>8.1f}s  {r['stops']}{why}")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from corridor.protocol.messages import TaskCancel, TaskList, TaskQuery, TaskReply, TaskSubmit

    try:
        if args.action == "submit":
            if not -1000 <= args.priority <= 1000:
                raise UsageError(f"--priority must be within [-1000, 1000], got {args.priority}")
            if not (math.isfinite(args.after) and 0 <= args.after <= 1e7):
                raise UsageError(f"--after must be within [0, 1e7] mission seconds, got {args.after}")
            request = TaskSubmit(
                **header(args), stops=split_stops(args.stops), assign_to=args.agent, priority=args.priority,
                earliest_start_s=args.after, request_id=uuid.uuid4().hex, agent_type=args.agent_type,
            )  # fmt: skip
            reply = ask(args, "task_submit", request, TaskReply)
            return _answer(args, reply, done=f"submitted {reply.task_id}")
        if args.action == "cancel":
            reply = ask(args, "task_cancel", TaskCancel(**header(args), task_id=args.task_id), TaskReply)
            return _answer(args, reply, done=f"cancelled {args.task_id}")
        if args.action == "watch":
            return watch(args)
        if args.action == "show":
            query = TaskQuery(**header(args), task_id=args.task_id, state="", assigned="", limit=1)
        else:
            if args.limit < 1 or args.limit > 4096:
                raise UsageError(f"--limit must be within [1, 4096], got {args.limit}")
            query = TaskQuery(**header(args), task_id="", state=args.state, assigned=args.agent, limit=args.limit)
        listed = ask(args, "task_query", query, TaskList)
    except NoReply as error:
        print(f"corridor task: {error}", file=sys.stderr)
        return 1
    except ValueError as error:  # a request field out of range (FieldError)
        raise UsageError(str(error)) from None
    rows = rows_of(listed)
    counts = dict(zip(listed.count_states, listed.count_values, strict=True))
    if listed.error:
        print(f"corridor task: {listed.error}", file=sys.stderr)
        if args.json:
            emit_json({"error": listed.error, "tasks": []})
        return 1
    if args.json:
        emit_json({"tasks": rows, "counts": counts})
    else:
        print_rows(rows)
        print("tasks: " + ", ".join(f"{k} {v}" for k, v in counts.items()), file=sys.stderr)
    return 0


def _answer(args: argparse.Namespace, reply: Any, *, done: str) -> int:
    if args.json:
        emit_json({"task_id": reply.task_id, "error": reply.error or None})
    if reply.error:
        print(f"corridor task: refused: {reply.error}", file=sys.stderr)
        return 1
    if not args.json:
        print(done)
    return 0


def watch(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from corridor.protocol.codec import decode
    from corridor.protocol.errors import ProtocolError
    from corridor.protocol.messages import TaskEvent
    from corridor.protocol.transport import open_bus

    config, keys = check_client_arguments(args)

    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        seen = 0
        async with open_bus(config) as bus:
            inbox = bus.subscribe(keys.task_events, maxsize=4096)
            while not stop.is_set() and (args.count == 0 or seen < args.count):
                try:
                    async with asyncio.timeout(0.5):
                        received = await inbox.get()
                except TimeoutError:
                    continue
                try:
                    event = decode(received.payload, expect=TaskEvent)
                except ProtocolError as error:
                    print(f"corridor task watch: dropped a bad event: {error}", file=sys.stderr)
                    continue
                seen += 1
                row = {"task_id": event.task_id, "state": event.state, "agent": event.assigned,
                       "stop": f"{event.stop_index}/{event.stops_total}", "sim_time_s": event.sim_time_s,
                       "why": event.why}  # fmt: skip
                if args.json:
                    emit_json(row)
                else:
                    why = f" ({event.why})" if event.why else ""
                    print(f"[sim {event.sim_time_s:7.1f} s] {event.task_id} {event.state} "
                          f"{event.assigned or '-'} {row['stop']}{why}", flush=True)  # fmt: skip
        return 0

    return asyncio.run(main())
