"""The operator's side of the task interface (issue 11): one Zenoh session, one query, a reply.

Shared by `corridor task`, `corridor status` and `corridor fleet`. The client connects like an
agent (a loopback peer to `--port`, or `--zenoh CONFIG`, e.g. an operator's credentials through
the secured router: deploy/README.md) and signs its requests with `--as` (the operator's id).
No reply within `--timeout` is an error that says what to check (exit 1).
"""

from __future__ import annotations

import argparse
import asyncio
import time
from typing import TYPE_CHECKING, TypeVar

from corridor.cli.main import UsageError

if TYPE_CHECKING:
    import zenoh

    from corridor.protocol.keys import Keys
    from corridor.protocol.messages import Message

M = TypeVar("M", bound="Message")


class NoReply(RuntimeError):
    """The host did not answer (not running, still exploring, or not reachable with this config)."""


def add_client_arguments(parser: argparse.ArgumentParser) -> None:
    from corridor.cli.common import add_zenoh_client_arguments

    add_zenoh_client_arguments(parser)
    parser.add_argument("--as", dest="operator", default="operator", help="the operator id the requests carry")
    parser.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the host's reply")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")


def check_client_arguments(args: argparse.Namespace) -> tuple[zenoh.Config, Keys]:
    """The checked flags: the Zenoh config and the fleet's keys (UsageError: one line, exit 2)."""
    from corridor.cli.checks import check_positive
    from corridor.cli.common import zenoh_client_config
    from corridor.protocol.keys import KeyError_, check_id

    check_positive(args.timeout, flag="--timeout")
    try:
        check_id("operator id (--as)", args.operator)
    except KeyError_ as error:
        raise UsageError(str(error)) from None
    return zenoh_client_config(args)


def header(args: argparse.Namespace) -> dict[str, object]:
    now = time.time_ns()
    return {"agent_id": args.operator, "seq": 1, "stamp_ns": now, "incarnation": now}


def ask(args: argparse.Namespace, key_of: str, request: Message, expect: type[M]) -> M:
    """Send `request` as a query on the fleet's key `key_of` (a `Keys` property name) and decode
    the first reply as `expect`. Raises NoReply, UsageError (a config that does not load)."""
    from corridor.protocol.codec import decode, encode
    from corridor.protocol.errors import ProtocolError, TransportError
    from corridor.protocol.transport import open_bus

    config, keys = check_client_arguments(args)
    key = getattr(keys, key_of)

    async def query() -> list[bytes]:
        async with open_bus(config) as bus:
            deadline = time.monotonic() + args.timeout
            while True:  # the session may need a moment to reach the host's queryable
                replies = await bus.query(key, encode(request), timeout_s=min(1.0, args.timeout))
                if replies or time.monotonic() >= deadline:
                    return replies

    try:
        replies = asyncio.run(query())
    except TransportError as error:
        raise NoReply(f"cannot open a Zenoh session: {error}") from None
    if not replies:
        raise NoReply(
            f"no reply from the host on {key} within {args.timeout:.0f} s: is `corridor host` running as a service "
            "(without --missions) and past exploration, on this fleet and port/config, and may this identity query it?"
        )
    try:
        return decode(replies[0], expect=expect)
    except ProtocolError as error:
        raise NoReply(f"the host's reply on {key} does not decode: {error}") from None
