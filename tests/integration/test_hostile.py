"""Hostile input and one host per fleet, with real processes and real Zenoh (issue 10).

Each test asserts the host stayed up, the run completed (or failed honestly), and that what was
dropped is counted per reason and per agent in the summary (nothing vanishes uncounted)."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import msgpack

from corridor.protocol.codec import decode, encode
from corridor.protocol.keys import Keys
from corridor.protocol.messages import AgentState, HostStatus, MoveCommand, Scan
from corridor.protocol.transport import Bus, Inbox, Received, load_config, loopback_agent_config, open_bus
from tests.integration.procs import corridor, json_summary, reaped
from tests.integration.router_util import RouterProcess

KEYS = Keys("default")
FAST = ("--time-scale", "20", "--speed", "1.0")
FLOOD = 20_000


async def status_where(status: Inbox[Received], predicate: object, timeout_s: float = 120) -> HostStatus:
    async with asyncio.timeout(timeout_s):
        while True:
            message = decode((await status.get()).payload, expect=HostStatus)
            if predicate(message):  # type: ignore[operator]
                return message


def scan_of(agent_id: str, **overrides: object) -> Scan:
    values: dict[str, object] = dict(
        agent_id=agent_id, seq=1, stamp_ns=time.time_ns(), step=0, x_m=5.0, y_m=5.0, heading_rad=0.0, n_sensors=16,
        max_range_m=10.0, ranges_m=(1.0,) * 16, contact=False, travelled_m=0.0,
    )  # fmt: skip
    values.update(overrides)
    return Scan(**values)  # type: ignore[arg-type]


async def send_hostile_scans_and_commands(bus: Bus, host_incarnation: int) -> None:
    now = time.time_ns()
    huge = msgpack.unpackb(encode(scan_of("r1")))
    huge["x_m"] = 1e300  # crashed the host with OverflowError in exploration
    bus.put(KEYS.agent_scan("r1"), msgpack.packb(huge))
    bus.put(KEYS.agent_scan("r1"), encode(scan_of("r1", x_m=1e4)))  # a pose far outside the map
    bus.put(KEYS.agent_scan("r1"), encode(scan_of("r1", x_m=-0.5)))  # just outside
    bus.put(KEYS.agent_scan("r1"), encode(scan_of("r1", seq=10**6, incarnation=now - 10**9)))  # a jump
    bus.put(KEYS.agent_scan("r1"), encode(scan_of("r1", incarnation=now + 3600 * 10**9)))  # a life in the future
    bus.put(KEYS.agent_scan("r1"), encode(scan_of("r1", incarnation=now)))  # a newer life, never announced
    # a move far ahead in the real host's life: r2 must not ignore the real rounds after it
    forged = MoveCommand(
        agent_id="r2", seq=10**9, stamp_ns=now, incarnation=host_incarnation, step=999_999, direction_rad=0.0,
        distance_m=1.0,
    )  # fmt: skip
    bus.put(KEYS.agent_cmd("r2"), encode(forged))
    for i in range(FLOOD):  # one agent's key flooded: the others' scans must all get through
        bus.put(KEYS.agent_scan("r3"), b"flood %d" % i)


async def test_hostile_scans_commands_and_a_flood_during_exploration(free_port: int) -> None:
    port = str(free_port)
    host = corridor(
        "host", "--missions", "0",
        "--agents", "3", "--steps", "8", "--port", port, "--json", "--round-timeout", "3", "--min-round", "0.3"
    )
    fleet = [corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", "3") for i in (1, 2, 3)]
    with reaped(host, *fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            seen = await status_where(status, lambda m: m.step >= 2)
            assert seen.incarnation > 0
            sentinels = 0  # junk on r1's scan key until the host counted one: the route is up
            async with asyncio.timeout(60):
                while True:
                    bus.put(KEYS.agent_scan("r1"), b"sentinel")
                    sentinels += 1
                    try:
                        async with asyncio.timeout(1.5):
                            await status_where(status, lambda m: "malformed" in m.dropped_reasons)
                        break
                    except TimeoutError:
                        continue
            await send_hostile_scans_and_commands(bus, seen.incarnation)
            counted = await status_where(status, lambda m: "outside_map" in m.dropped_reasons)
            rows = dict(((r, a), n) for r, a, n in zip(counted.dropped_reasons, counted.dropped_agents,
                                                       counted.dropped_counts, strict=True))  # fmt: skip
            assert rows[("outside_map", "r1")] >= 1
            out, err = host.communicate(timeout=180)
        for agent in fleet:
            assert agent.wait(timeout=30) == 0  # dismissed at the end, like every run
    assert host.returncode == 0, err[-3000:]
    summary = json_summary(out)
    assert summary["failure"] is None
    assert summary["steps"] == 8 and summary["agents_lost"] == []
    dropped = summary["dropped"]
    assert 1 + 1 <= dropped["r1"].pop("malformed") <= 1 + sentinels  # the huge one + the sentinels that got there
    assert dropped["r1"] == {"outside_map": 2, "seq_jump": 1, "future_incarnation": 1, "unannounced_incarnation": 1}
    # every flood message is counted: dropped at the inbox (overflow, backlog) or as malformed;
    # at most r3's own few real scans among them were evicted by its own flood
    flood_counted = sum(dropped["r3"].values())
    assert FLOOD <= flood_counted <= FLOOD + 9
    assert set(dropped) == {"r1", "r3"}
    # r1 and r2 were in every round: the flood evicted none of their scans; r2 ignored the forged move
    assert "no scan from r1" not in err and "no scan from r2" not in err and "no scan from r1, r2" not in err


async def test_forged_and_skewed_states_during_missions(free_port: int) -> None:
    port = str(free_port)
    host = corridor("host", "--agents", "2", "--missions", "1", "--port", port, "--json", *FAST)
    fleet = [corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", "2") for i in (1, 2)]
    with reaped(host, *fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            await status_where(status, lambda m: m.phase == "executing")
            now = time.time_ns()

            def state(**overrides: object) -> bytes:
                values: dict[str, object] = dict(
                    agent_id="r1", seq=5, stamp_ns=now, incarnation=0, mode="parked", x_m=5.0, y_m=5.0,
                    heading_rad=0.0, speed_mps=0.0, sim_time_s=1.0, plan_id="r1.m0.p1", progress=1.0, note="",
                )  # fmt: skip
                values.update(overrides)
                return encode(AgentState(**values))  # type: ignore[arg-type]

            day = msgpack.unpackb(state())
            day["sim_time_s"] = 1e9  # made the host allocate 149 GiB at the end of the run
            hostile = [
                msgpack.packb(day),
                state(sim_time_s=5e6, incarnation=now - 10**9),  # a clock skewed by two months
                state(seq=10**12, incarnation=now - 10**9),  # a jump far ahead
                state(incarnation=now + 3600 * 10**9),  # a life in the future
                state(x_m=1e4),  # far outside the map
            ]
            # a barrier: junk on r1's key until the host has counted one (the route is up), then the rest
            sentinels = 0
            async with asyncio.timeout(60):
                while True:
                    bus.put(KEYS.agent_state("r1"), b"sentinel")
                    sentinels += 1
                    try:
                        async with asyncio.timeout(1.5):
                            await status_where(status, lambda m: "malformed_state" in m.dropped_reasons)
                        break
                    except TimeoutError:
                        continue
            for payload in hostile:
                bus.put(KEYS.agent_state("r1"), payload)
            out, err = host.communicate(timeout=240)
    assert host.returncode == 0, err[-3000:]
    summary = json_summary(out)
    assert summary["failure"] is None
    assert summary["missions_completed"] == summary["missions"] == 2
    assert summary["conflicts"] == 0
    assert summary["min_separation_margin_m"] >= 0.0
    # sentinels sent before the route to the host existed never left the probe (Zenoh drops a put
    # nobody is known to subscribe to); every one that reached the host is counted, and every hostile one
    counted_sentinels = summary["dropped"]["r1"]["malformed_state"] - 1
    assert 1 <= counted_sentinels <= sentinels
    assert sum(summary["dropped"]["r1"].values()) == len(hostile) + counted_sentinels


def client_config_file(directory: Path, name: str, port: int) -> Path:
    path = directory / f"{name}.json5"
    body = {
        "mode": "client",
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": 2000}}},
    }
    path.write_text(json.dumps(body))
    return path


async def test_a_second_host_on_the_fleet_refuses_to_start(free_port: int, tmp_path: Path) -> None:
    config = client_config_file(tmp_path, "client", free_port)
    with RouterProcess(["--listen", f"tcp/127.0.0.1:{free_port}"]):
        first = corridor("host", "--missions", "0",
                         "--agents", "1", "--zenoh", str(config), "--startup-timeout", "60", "--json")
        with reaped(first):
            async with open_bus(load_config(config)) as bus:
                status = bus.subscribe(KEYS.host_status)
                await status_where(status, lambda m: m.phase == "starting", timeout_s=30)
                second = corridor("host", "--missions", "0", "--agents", "1", "--zenoh", str(config), "--json")
                with reaped(second):
                    out, err = second.communicate(timeout=60)
                assert second.returncode == 2, err[-2000:]
                assert out == ""
                lines = [line for line in err.splitlines() if line.strip()]
                assert lines[-1].startswith("corridor host: error: another host already serves fleet 'default'")
                assert first.poll() is None  # the first one is untouched


def test_bad_state_directory_is_one_line_and_exit_2(tmp_path: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    db = state / "state.db"
    db.write_bytes(b"\0" * 4096)
    host = corridor("host", "--missions", "0", "--agents", "1", "--state", str(state), "--json")
    with reaped(host):
        out, err = host.communicate(timeout=60)
    assert host.returncode == 2
    assert out == ""
    expected = f"corridor host: error: state {str(db)!r} is not a SQLite database (4096 bytes)"
    assert err.strip().splitlines() == [expected]
    assert db.read_bytes() == b"\0" * 4096


async def test_forged_parked_states_are_not_credited(free_port: int, tmp_path: Path) -> None:
    """Through a router a forger sees an agent's states and plan (its incarnation, seq, plan id,
    the plan's end) and claims "parked" at the end of the plan in the agent's own life: the host
    credits no mission for it; every claim is counted; the real missions all complete."""
    from corridor.protocol.messages import PlanCommand

    config = client_config_file(tmp_path, "client", free_port)
    with RouterProcess(["--listen", f"tcp/127.0.0.1:{free_port}"]):
        host = corridor("host", "--agents", "2", "--missions", "1", "--zenoh", str(config), "--json", *FAST)
        fleet = [corridor("agent", "--id", f"r{i}", "--zenoh", str(config), "--fleet-size", "2") for i in (1, 2)]
        forged = 0
        with reaped(host, *fleet):
            async with open_bus(load_config(config)) as bus:
                cmds = bus.subscribe(KEYS.agent_cmd("r1"))
                states = bus.subscribe(KEYS.agent_state("r1"))
                async with asyncio.timeout(120):
                    while not isinstance(plan := decode((await cmds.get()).payload), PlanCommand):
                        pass
                    real = decode((await states.get()).payload, expect=AgentState)
                    while real.plan_id != plan.plan_id or real.mode != "executing":
                        real = decode((await states.get()).payload, expect=AgentState)
                for i in range(50):
                    claim = AgentState(
                        agent_id="r1", seq=real.seq + 1 + i, stamp_ns=time.time_ns(), incarnation=real.incarnation,
                        mode="parked", x_m=plan.xs_m[-1], y_m=plan.ys_m[-1], heading_rad=0.0, speed_mps=0.0,
                        sim_time_s=real.sim_time_s + 0.01 * (i + 1), plan_id=plan.plan_id, progress=1.0, note="",
                    )  # fmt: skip
                    bus.put(KEYS.agent_state("r1"), encode(claim))
                    forged += 1
                out, err = host.communicate(timeout=240)
    assert host.returncode == 0, err[-3000:]
    summary = json_summary(out)
    assert summary["failure"] is None
    assert summary["missions_completed"] == summary["missions"] == 2
    assert summary["conflicts"] == 0
    refused = summary["dropped"]["r1"]
    # refused by admission (a jump from where r1 really was) or by the arrival check; a claim that
    # came after r1's real seq moved past it is stale
    assert sum(refused.values()) >= forged, refused
    assert set(refused) <= {"teleport", "time_backwards", "arrival_off_plan", "arrival_early", "arrival_jump",
                            "stale_seq_state", "seq_jump_state"}, refused  # fmt: skip
