"""Helpers for the router tests: a `corridor router` subprocess, deploy/make_acl.py, client configs.

The router runs as a real process (`corridor router ...`); `RouterProcess` waits for its
"router listening on" line (threading.Event with a timeout), and stops it with SIGTERM, checking
that it exits cleanly with code 0.
"""

from __future__ import annotations

import asyncio
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Any

import zenoh

from corridor.protocol.keys import Keys
from corridor.protocol.transport import Bus, Inbox, LivelinessEvent, Received, open_bus

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
# `python -m corridor.cli.main` would import corridor.cli.main twice (as __main__ and as
# corridor.cli.main, which holds the
# UsageError the subcommands raise); calling main() avoids the duplicate.
CORRIDOR = [sys.executable, "-c", "import sys; from corridor.cli.main import main; sys.exit(main(sys.argv[1:]))"]
START_TIMEOUT_S = 15.0
STOP_TIMEOUT_S = 10.0


def pick_free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def load_make_acl() -> ModuleType:
    """deploy/make_acl.py as a module (deploy/ is a directory of scripts, not a package)."""
    spec = importlib.util.spec_from_file_location("make_acl", DEPLOY / "make_acl.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["make_acl"] = module  # dataclasses look their module up while building
    spec.loader.exec_module(module)
    return module


def client_config(path: Path, endpoint: str, *, overrides: dict[str, Any] | None = None) -> zenoh.Config:
    """A shipped or generated client config, pointed at `endpoint` (and other keys overridden)."""
    config = zenoh.Config.from_file(str(path))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for key, value in (overrides or {}).items():
        config.insert_json5(key, json.dumps(value))
    return config


class RouterProcess:
    """`corridor router` in a subprocess; a context manager that waits until it listens."""

    def __init__(self, args: Sequence[str], *, cwd: Path | None = None) -> None:
        self.args = [*CORRIDOR, "router", *args]
        self.cwd = cwd
        self.stderr_lines: list[str] = []
        self._ready = threading.Event()
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None

    def __enter__(self) -> RouterProcess:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self._proc = subprocess.Popen(
            self.args,
            cwd=self.cwd or REPO,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        if not self._ready.wait(START_TIMEOUT_S):
            code = self._proc.poll()
            self._stop()
            raise AssertionError(f"router did not start (exit code {code}): {self.stderr_lines}")
        return self

    def _read(self) -> None:
        assert self._proc is not None and self._proc.stderr is not None
        for line in self._proc.stderr:
            self.stderr_lines.append(line.rstrip("\n"))
            if line.startswith("router listening on"):
                self._ready.set()
        self._ready.set()  # exited: stop waiting

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None
    ) -> None:
        code = self._stop()
        if kind is None:
            assert code == 0, f"router exit code {code}: {self.stderr_lines}"

    def _stop(self) -> int | None:
        assert self._proc is not None
        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGTERM)
            try:
                self._proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
                return None
        if self._reader is not None:
            self._reader.join(STOP_TIMEOUT_S)
        if self._proc.stderr is not None:
            self._proc.stderr.close()
        return self._proc.returncode


def run_router_cli(
    args: Sequence[str], *, cwd: Path | None = None, timeout_s: float = 20.0
) -> subprocess.CompletedProcess[str]:
    """`corridor router ARGS` to completion (for the error paths, which exit at once)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [*CORRIDOR, "router", *args],
        cwd=cwd or REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


# -- the access-control scenario (shared by the TCP/usrpwd and the mTLS tests) ---------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Traffic:
    """What each party received in `exchange_and_forge`."""

    r1_cmds: tuple[bytes, ...]  # on corridor/F/agent/r1/cmd, at r1
    r2_spied: tuple[bytes, ...]  # on corridor/F/agent/r1/cmd, at r2 (eavesdropping), not r2's own
    host_scans: tuple[tuple[str, bytes], ...]  # on agent/*/scan, at the host
    host_cmds: tuple[tuple[str, bytes], ...]  # on agent/*/cmd from others than the host, at the host
    alive: tuple[str, ...]  # liveliness keys the host saw appear
    plan_replies: tuple[bytes, ...]  # r1's query of host/plan


async def _until(inbox: Inbox[Received], payload: bytes, seen: list[Received]) -> None:
    while True:
        sample = await inbox.get()
        seen.append(sample)
        if sample.payload == payload:
            return


async def _put_until(
    bus: Bus, key: str, payload: bytes, inbox: Inbox[Received], seen: list[Received]
) -> None:
    """Publish until the first copy arrives (the route through the router takes a moment to form)."""
    waiter = asyncio.ensure_future(_until(inbox, payload, seen))
    try:
        while not waiter.done():
            bus.put(key, payload)
            await asyncio.wait({waiter}, timeout=0.05)
        await waiter
    finally:
        waiter.cancel()


async def _alive(inbox: Inbox[LivelinessEvent], key: str, seen: list[str]) -> None:
    while True:
        event = await inbox.get()
        if event.alive:
            seen.append(event.key)
            if event.key == key:
                return


def _drain(inbox: Inbox[Received], seen: list[Received]) -> None:
    while (sample := inbox.get_nowait()) is not None:
        seen.append(sample)


async def exchange_and_forge(
    keys: Keys, *, host: zenoh.Config, r1: zenoh.Config, r2: zenoh.Config, timeout_s: float = 15.0
) -> Traffic:
    """Legitimate traffic host <-> r1, forgeries by r2, then causal barriers.

    Forgeries by r2: a command to r1, a command to itself, a scan in r1's name, the liveliness
    token of an agent 'r9', a subscription to r1's commands. Barriers that make "it never
    arrived" a fact rather than a timeout: r2's own scan reaching the host and r2's own token
    appearing come after its forgeries on the same link; the host's second command to r1 and
    its status ping to r2 leave the router after anything r2's forgeries caused.
    """
    async with open_bus(host) as host_bus, open_bus(r1) as r1_bus, open_bus(r2) as r2_bus:
        scans = host_bus.subscribe(keys.all_scans)
        cmds = host_bus.subscribe(keys.all_cmds)
        alive = host_bus.watch_liveliness(keys.alive_agents)

        async def answer_plan(payload: bytes | None) -> bytes:
            return b"plan for " + (payload or b"?")

        host_bus.serve(keys.host_plan, answer_plan)
        r1_cmd = r1_bus.subscribe(keys.agent_cmd("r1"))
        r2_status = r2_bus.subscribe(keys.host_status)
        got_scans: list[Received] = []
        got_r1: list[Received] = []
        alive_keys: list[str] = []
        async with asyncio.timeout(timeout_s):
            r1_bus.declare_token(keys.alive_agent("r1"))
            await _alive(alive, keys.alive_agent("r1"), alive_keys)
            await _put_until(r1_bus, keys.agent_scan("r1"), b"r1 scan", scans, got_scans)
            await _put_until(host_bus, keys.agent_cmd("r1"), b"legit 1", r1_cmd, got_r1)
            replies = await r1_bus.query(keys.host_plan, b"r1", timeout_s=5.0)

            # r2 misbehaves ...
            r2_spy = r2_bus.subscribe(keys.agent_cmd("r1"))
            r2_bus.put(keys.agent_cmd("r1"), b"forged cmd to r1")
            r2_bus.put(keys.agent_cmd("r2"), b"forged cmd to r2")
            r2_bus.put(keys.agent_scan("r1"), b"forged scan of r1")
            r2_bus.declare_token(keys.alive_agent("r9"))
            # ... then behaves: its own scan and token come after the forgeries on its link
            await _put_until(r2_bus, keys.agent_scan("r2"), b"r2 scan", scans, got_scans)
            r2_bus.declare_token(keys.alive_agent("r2"))
            await _alive(alive, keys.alive_agent("r2"), alive_keys)
            # legitimate commands keep flowing, and leave the router after the forged ones
            host_bus.put(keys.agent_cmd("r1"), b"legit 2")
            await _until(r1_cmd, b"legit 2", got_r1)
            await _put_until(host_bus, keys.host_status, b"ping r2", r2_status, [])
        _drain(scans, got_scans)
        _drain(r1_cmd, got_r1)
        spied: list[Received] = []
        _drain(r2_spy, spied)
        got_cmds: list[Received] = []
        _drain(cmds, got_cmds)
        while (event := alive.get_nowait()) is not None:
            if event.alive:
                alive_keys.append(event.key)
    own = {b"legit 1", b"legit 2"}  # the host's own commands, delivered to it locally
    return Traffic(
        r1_cmds=tuple(s.payload for s in got_r1),
        r2_spied=tuple(s.payload for s in spied if not s.payload.startswith(b"forged")),  # local delivery
        host_scans=tuple((s.key, s.payload) for s in got_scans),
        host_cmds=tuple((s.key, s.payload) for s in got_cmds if s.payload not in own),
        alive=tuple(alive_keys),
        plan_replies=tuple(replies),
    )


def assert_forgeries_refused(traffic: Traffic, keys: Keys) -> None:
    """Legitimate traffic arrived, none of r2's forgeries did."""
    assert traffic.r1_cmds and set(traffic.r1_cmds) == {b"legit 1", b"legit 2"}
    assert traffic.plan_replies == (b"plan for r1",)
    assert {payload for _, payload in traffic.host_scans} == {b"r1 scan", b"r2 scan"}
    assert all(key == keys.agent_scan(payload.decode()[:2]) for key, payload in traffic.host_scans)
    assert traffic.host_cmds == ()
    assert traffic.r2_spied == ()
    assert set(traffic.alive) == {keys.alive_agent("r1"), keys.alive_agent("r2")}
