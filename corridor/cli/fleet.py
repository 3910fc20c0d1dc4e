"""`corridor fleet`: change a running service's fleet (issue 11).

    corridor fleet dismiss r3      # out of service after its current task: it parks and stops

A refusal (no such agent, out of service already) is printed with its reason and exits 1.
"""

from __future__ import annotations

import argparse
import sys

from corridor.cli.client import NoReply, add_client_arguments, ask, header
from corridor.cli.common import emit_json
from corridor.cli.main import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    dismiss = sub.add_parser("dismiss", help="send an agent out of service after its current task")
    dismiss.add_argument("agent_id")
    add_client_arguments(dismiss)


def run(args: argparse.Namespace) -> int:
    from corridor.protocol.messages import FleetCommand, TaskReply

    try:
        command = FleetCommand(**header(args), action=args.action, target=args.agent_id)
    except ValueError as error:
        raise UsageError(str(error)) from None
    try:
        reply = ask(args, "fleet_command", command, TaskReply)
    except NoReply as error:
        print(f"corridor fleet: {error}", file=sys.stderr)
        return 1
    if args.json:
        emit_json({"agent": args.agent_id, "action": args.action, "error": reply.error or None})
    if reply.error:
        print(f"corridor fleet: refused: {reply.error}", file=sys.stderr)
        return 1
    if not args.json:
        print(f"{args.agent_id}: dismissed (out of service after its current task)")
    return 0
