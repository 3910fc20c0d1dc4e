"""The host keeps serving through dead agents and bad messages (real processes, real Zenoh)."""

from __future__ import annotations

import asyncio
import time

import msgpack

from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import HostStatus, Scan
from protocol.transport import Inbox, Received, loopback_agent_config, open_bus
from tests.integration.procs import corridor, json_summary, reaped

KEYS = Keys("default")


async def wait_for_step(status: Inbox[Received], step: int, timeout_s: float = 60) -> HostStatus:
    async with asyncio.timeout(timeout_s):
        while True:
            message = decode((await status.get()).payload, expect=HostStatus)
            if message.step >= step:
                return message


async def test_killed_agent_is_reported_and_the_others_finish(free_port: int) -> None:
    port = str(free_port)
    host = corridor("host", "--agents", "3", "--steps", "10", "--port", port, "--json", "--round-timeout", "3")
    agents = [corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", "3") for i in (1, 2, 3)]
    with reaped(host, *agents):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            seen = await wait_for_step(status, 3)
            assert seen.agents_alive == ("r1", "r2", "r3")
            agents[1].kill()
            killed_at = time.monotonic()
            after = await wait_for_step(status, seen.step + 2)
            assert "r2" not in after.agents_alive
        out, err = host.communicate(timeout=120)
        assert host.returncode == 0, err[-3000:]
        summary = json_summary(out)
        assert summary["agents_lost"] == ["r2"]
        assert summary["failure"] is None
        assert summary["steps"] == 11
        assert 2 * 11 < summary["scans"] < 3 * 11
        for survivor in (agents[0], agents[2]):
            assert survivor.wait(timeout=20) == 0
        # rounds after the kill did not wait out the 3 s timeout each
        assert time.monotonic() - killed_at < 60


async def test_host_survives_malformed_oversized_and_wrong_version(free_port: int) -> None:
    port = str(free_port)
    host = corridor("host", "--agents", "1", "--steps", "6", "--port", port, "--json")
    agent = corridor("agent", "--id", "r1", "--port", port, "--fleet-size", "1")
    with reaped(host, agent):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            await wait_for_step(status, 1)
            valid = Scan(
                agent_id="r1", seq=0, stamp_ns=1, step=0, x_m=1.0, y_m=1.0, heading_rad=0.0, n_sensors=16,
                max_range_m=10.0, ranges_m=(1.0,) * 16, contact=False, travelled_m=0.0,
            )
            body = msgpack.unpackb(encode(valid))
            wrong_version = dict(body, schema=7)
            short = dict(body, seq=10**9, ranges_m=[1.0] * 15)
            nan_range = dict(body, seq=10**9, ranges_m=[1.0] * 15 + [float("nan")])
            bad = [
                b"garbage",
                b"\x00" * 300_000,  # oversized
                msgpack.packb(wrong_version),
                msgpack.packb(short),
                msgpack.packb(nan_range),
                msgpack.packb({"type": "scan"}),
            ]
            for payload in bad:
                bus.put(KEYS.agent_scan("r1"), payload)
            bus.put(KEYS.agent_scan("r1"), encode(valid))  # valid but stale seq
            bus.put(KEYS.agent_scan("r9"), encode(valid))  # spoofed: r9's key, r1's id
            seen = await wait_for_step(status, 4)
            assert seen.agents_alive == ("r1",)
        out, err = host.communicate(timeout=120)
        assert host.returncode == 0, err[-3000:]
        summary = json_summary(out)
        assert summary["steps"] == 7 and summary["scans"] == 7
        assert summary["bad_messages"]["malformed"] == 6
        assert summary["bad_messages"]["spoofed"] == 1
        assert summary["bad_messages"]["stale_seq"] == 1
        assert "malformed" in err or "bad scan" in err
        assert agent.wait(timeout=20) == 0
