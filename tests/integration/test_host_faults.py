"""The host keeps serving through dead agents and bad messages (real processes, real Zenoh)."""

from __future__ import annotations

import asyncio
import time

import msgpack

from corridor.protocol.codec import decode, encode
from corridor.protocol.keys import Keys
from corridor.protocol.messages import HostStatus, Scan
from corridor.protocol.transport import Inbox, Received, loopback_agent_config, open_bus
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
    host = corridor(
        "host", "--missions", "0",
        "--agents", "3", "--steps", "10", "--port", port, "--json", "--round-timeout", "3", "--min-round", "0.3"
    )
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
        assert summary["steps"] == 10
        assert 2 * 11 < summary["scans"] < 3 * 11
        for survivor in (agents[0], agents[2]):
            assert survivor.wait(timeout=20) == 0
        # rounds after the kill did not wait out the 3 s timeout each
        assert time.monotonic() - killed_at < 60


async def test_host_survives_malformed_oversized_and_wrong_version(free_port: int) -> None:
    """Bad payloads arrive while the host is serving (waiting for its second agent, with the first
    alive); the run then completes normally and the host has counted every one."""
    port = str(free_port)
    host = corridor("host", "--missions", "0",
                    "--agents", "2", "--steps", "6", "--port", port, "--json", "--startup-timeout", "60")
    first = corridor("agent", "--id", "r1", "--port", port, "--fleet-size", "2")
    second = None
    with reaped(host, first):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            async with asyncio.timeout(60):
                while decode((await status.get()).payload, expect=HostStatus).agents_alive != ("r1",):
                    pass
            valid = Scan(
                agent_id="r1",
                seq=0,
                stamp_ns=1,
                step=0,
                x_m=1.0,
                y_m=1.0,
                heading_rad=0.0,
                n_sensors=16,
                max_range_m=10.0,
                ranges_m=(1.0,) * 16,
                contact=False,
                travelled_m=0.0,
            )
            body = msgpack.unpackb(encode(valid))
            bad = [
                b"garbage",
                b"\x00" * 300_000,  # oversized for a scan
                msgpack.packb(dict(body, schema=7)),  # wrong version
                msgpack.packb(dict(body, ranges_m=[1.0] * 15)),  # 15 sensors
                msgpack.packb(dict(body, ranges_m=[1.0] * 15 + [float("nan")])),
                msgpack.packb({"type": "scan"}),
            ]
            for payload in bad:
                bus.put(KEYS.agent_scan("r1"), payload)
            bus.put(KEYS.agent_scan("r9"), encode(valid))  # spoofed: r9's key, r1's id
            bus.put(KEYS.agent_scan("r1"), b"sentinel")  # the last one: once counted, all were seen
            async with asyncio.timeout(30):
                while True:
                    message = decode((await status.get()).payload, expect=HostStatus)
                    assert message.phase == "starting"
                    if "7 malformed" in message.message:
                        break
            second = corridor("agent", "--id", "r2", "--port", port, "--fleet-size", "2")
            with reaped(second):
                out, err = host.communicate(timeout=120)
                assert second.wait(timeout=20) == 0
        assert host.returncode == 0, err[-3000:]
        summary = json_summary(out)
        assert summary["steps"] == 6 and summary["scans"] == 14
        assert summary["agents_lost"] == []
        assert summary["bad_messages"] == {"malformed": 7, "spoofed": 1}
        assert "dropped a bad scan" in err
        assert first.wait(timeout=20) == 0


async def test_frozen_agent_is_dropped_after_the_lease(free_port: int) -> None:
    """SIGSTOP: the process is alive but silent; its token goes with the 2 s lease and the rounds
    go on without it (each waiting at most the round timeout meanwhile)."""
    import signal

    port = str(free_port)
    host = corridor(
        "host", "--missions", "0",
        "--agents", "2", "--steps", "12", "--port", port, "--json", "--round-timeout", "1", "--min-round", "0.3"
    )
    agents = [corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", "2") for i in (1, 2)]
    with reaped(host, *agents):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            await wait_for_step(status, 2)
            agents[1].send_signal(signal.SIGSTOP)
            try:
                out, err = host.communicate(timeout=120)
            finally:
                agents[1].send_signal(signal.SIGCONT)
    assert host.returncode == 0, err[-3000:]
    summary = json_summary(out)
    assert summary["agents_lost"] == ["r2"]
    assert summary["steps"] == 12
    assert summary["failure"] is None
    assert "no scan from r2" in err  # the rounds before the lease ran out waited for it, then went on
