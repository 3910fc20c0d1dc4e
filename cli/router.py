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
import json
import logging
import re
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from cli.main import UsageError

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
# Config entries that name files: checked before opening, so a typo is a usage error.
FILE_ENTRIES = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="Zenoh JSON5 config (e.g. deploy/router.json5)")
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"listen endpoint, repeatable; replaces the config's (default, no --config: {DEFAULT_LISTEN})",
    )
    parser.add_argument("--watch", metavar="FLEET", help="log the liveliness tokens of this fleet")


def load_router_config(config_path: Path | None, listen: list[str] | None) -> Any:
    """The zenoh.Config to open: the file (or the loopback default) in router mode.

    Error handling: raises UsageError for a missing/invalid file, a non-router mode, a bad
    endpoint, or a file named in the config that does not exist.
    """
    import zenoh

    if config_path is None:
        body = {
            "mode": "router",
            "listen": {"endpoints": [DEFAULT_LISTEN]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        }
        config = zenoh.Config.from_json5(json.dumps(body))
    else:
        if not config_path.is_file():
            raise UsageError(f"config file {str(config_path)!r} does not exist")
        try:
            config = zenoh.Config.from_file(str(config_path))
        except Exception as error:  # ZError / ValueError with the parser's message
            raise UsageError(f"config file {str(config_path)!r} is not valid: {_one_line(error)}") from None
        mode = json.loads(config.get_json("mode"))
        if mode not in (None, "router"):
            raise UsageError(f"config file {str(config_path)!r} has mode {mode!r}; corridor router needs 'router'")
        config.insert_json5("mode", '"router"')
        for entry in FILE_ENTRIES:
            named = json.loads(config.get_json(entry))
            if isinstance(named, str) and not Path(named).is_file():
                raise UsageError(f"config file {str(config_path)!r}: {entry} {named!r} does not exist")
    if listen:
        try:
            config.insert_json5("listen/endpoints", json.dumps(listen))
        except Exception as error:
            raise UsageError(f"bad --listen {listen}: {_one_line(error)}") from None
    return config


def listen_endpoints(config: Any) -> list[str]:
    """The router's listen endpoints as configured (a list, or a per-mode map)."""
    endpoints = json.loads(config.get_json("listen/endpoints"))
    if isinstance(endpoints, dict):
        endpoints = endpoints.get("router", [])
    return [str(e) for e in endpoints]


def run(args: argparse.Namespace) -> int:
    import zenoh

    init_log: Any = zenoh.try_init_log_from_env  # Any: untyped in the stub
    init_log()  # RUST_LOG=... prints Zenoh's own log on stdout
    watched = _fleet_keys(args.watch) if args.watch else None
    config = load_router_config(args.config, args.listen)
    endpoints = listen_endpoints(config)
    if not endpoints:
        raise UsageError("the router listens on nothing: give --listen ENDPOINT")
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session: Any = zenoh.open(config)  # Any: the stub's close() is untyped
        except Exception as error:
            print(f"corridor router: error: cannot start: {_one_line(error)}", file=sys.stderr)
            return 1
        try:
            watcher = _watch(session, watched) if watched is not None else None
            print(
                f"router listening on {', '.join(endpoints)} (zid {session.zid()})",
                file=sys.stderr,
                flush=True,
            )
            while not stop.wait(timeout=0.5):
                pass
            if watcher is not None:
                watcher.undeclare()
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("router stopped", file=sys.stderr, flush=True)
    return 0


def _fleet_keys(fleet: str) -> Any:
    from protocol.keys import KeyError_, Keys

    try:
        return Keys(fleet)
    except KeyError_ as error:
        raise UsageError(f"--watch: {error}") from None


def _watch(session: Any, keys: Any) -> Any:
    """Print every liveliness token of the fleet as it appears and goes (history included)."""
    import zenoh

    def on_token(sample: zenoh.Sample) -> None:
        state = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"
        print(f"{sample.key_expr}: {state}", file=sys.stderr, flush=True)

    return session.liveliness().declare_subscriber(f"{keys.prefix}/alive/**", on_token, history=True)


def _one_line(error: BaseException) -> str:
    """Zenoh's error text on one line, without the Rust source location."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(error).strip())
    serde = re.search(r'msg: "(.*)", location: Some\(Location \{ line: (\d+), column: (\d+)', text)
    if serde:
        return f"line {serde.group(2)}:{serde.group(3)}: {serde.group(1)}"
    lines = [line.strip() for line in text.splitlines()]
    kept = [line for line in lines if line and not line.startswith("|") and not re.match(r"^\d+\s*\|", line)]
    return " ".join(kept).replace("--> ", "line ").replace(" = ", ": ") or type(error).__name__
