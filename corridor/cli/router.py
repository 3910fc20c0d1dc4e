"""`corridor router`: a Zenoh router for machines without zenohd (DESIGN §2, deploy/README.md).

Runs the Python binding in router mode: `zenoh.open(Config)` with `mode: "router"`, then serves
until SIGINT or SIGTERM and closes the session (a session left open keeps the process alive).
The config is a Zenoh JSON5 file such as deploy/router.json5 (TLS, user/password, access control
made by deploy/make_acl.py); without one the router listens on tcp/127.0.0.1:7447 with scouting
off and no authentication (a loopback development router).

    corridor router                                    # loopback, open
    corridor router --config deploy/router.json5       # secured fleet router
    corridor router --config deploy/router.json5 --listen tcp/0.0.0.0:7447 --watch default

When ready it prints one line `router listening on <endpoints>` on stderr. `--watch FLEET`
logs the fleet's liveliness tokens (host and agents coming and going), a quick check that the
clients can reach the router.

Error handling: a missing or invalid config file, a config whose mode is not router, a file it
names (certificate, key, password dictionary) that does not exist: exit 2 with one line. A router
that cannot start (port in use, unreadable certificate): exit 1 with one line.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

from corridor.cli.main import UsageError

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="Zenoh JSON5 config (e.g. deploy/router.json5)")
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"listen endpoint, repeatable; replaces the config's (default, no --config: {DEFAULT_LISTEN})",
    )
    parser.add_argument("--watch", metavar="FLEET", help="log the liveliness tokens of this fleet (default: none)")


def run(args: argparse.Namespace) -> int:
    from corridor.cli.checks import check_endpoint
    from corridor.protocol.errors import RouterStartError, TransportError
    from corridor.protocol.keys import KeyError_, Keys
    from corridor.protocol.transport import router_config, serve_router

    for endpoint in args.listen or []:
        check_endpoint(endpoint, flag="--listen")
    try:
        watch_prefix = Keys(args.watch).prefix if args.watch else None
    except KeyError_ as error:
        raise UsageError(f"--watch: {error}") from None
    try:
        config, endpoints = router_config(args.config, args.listen, default_listen=DEFAULT_LISTEN)
    except TransportError as error:
        raise UsageError(str(error)) from None
    if not endpoints:
        raise UsageError("the router listens on nothing: give --listen ENDPOINT")
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    def on_ready(zid: str) -> None:
        print(f"router listening on {', '.join(endpoints)} (zid {zid})", file=sys.stderr, flush=True)

    def on_token(key: str, alive: bool) -> None:
        print(f"{key}: {'alive' if alive else 'gone'}", file=sys.stderr, flush=True)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        serve_router(config, stop=stop, on_ready=on_ready, watch_prefix=watch_prefix, on_token=on_token)
    except RouterStartError as error:
        print(f"corridor router: error: cannot start: {error}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("router stopped", file=sys.stderr, flush=True)
    return 0
