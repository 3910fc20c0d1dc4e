"""Outages with real processes and real routers (issue 10): a router restarted mid-mission and an
agent frozen for 3 s end with every mission done, no conflict, and the disconnections reported."""

from __future__ import annotations

import asyncio
import signal
from pathlib import Path

from corridor.protocol.transport import load_config, open_bus
from tests.integration.procs import corridor, json_summary, reaped
from tests.integration.router_util import RouterProcess
from tests.integration.test_hostile import FAST, KEYS, client_config_file, status_where


def check_all_done(summary: dict[str, object], missions: int) -> None:
    assert summary["failure"] is None, summary["failure"]
    assert summary["missions"] == summary["missions_completed"] == missions
    assert summary["conflicts"] == 0
    assert summary["agents_lost"] == [] and summary["agents_stuck"] == []
    margin = summary["min_separation_margin_m"]
    assert isinstance(margin, float) and margin >= 0.0


async def test_router_restart_mid_mission_ends_with_every_mission_done(free_port: int, tmp_path: Path) -> None:
    config = client_config_file(tmp_path, "client", free_port)
    listen = ["--listen", f"tcp/127.0.0.1:{free_port}"]
    router = RouterProcess(listen).__enter__()
    host = corridor("host", "--agents", "3", "--missions", "2", "--zenoh", str(config), "--json", *FAST)
    fleet = [corridor("agent", "--id", f"r{i}", "--zenoh", str(config), "--fleet-size", "3") for i in (1, 2, 3)]
    try:
        with reaped(host, *fleet):
            async with open_bus(load_config(config)) as bus:
                status = bus.subscribe(KEYS.host_status)
                await status_where(status, lambda m: m.phase == "executing")
            await asyncio.sleep(1.0)  # the agents are on their way
            router.__exit__(None, None, None)  # every link goes: host and agents lose each other
            await asyncio.sleep(1.0)
            router = RouterProcess(listen).__enter__()
            out, err = host.communicate(timeout=240)
            for agent in fleet:
                assert agent.wait(timeout=30) == 0  # dismissed through the new router
    finally:
        router.__exit__(None, None, None)
    assert host.returncode == 0, err[-3000:]
    summary = json_summary(out)
    check_all_done(summary, 6)
    assert summary["rejoined"] == 3  # type: ignore[operator]
    assert "disconnected: its windows are held" in err and "is back after" in err


async def test_agent_frozen_for_3_s_is_readmitted_and_finishes(free_port: int) -> None:
    port = str(free_port)
    host = corridor("host", "--agents", "3", "--missions", "2", "--port", port, "--json", *FAST)
    fleet = [corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", "3") for i in (1, 2, 3)]
    with reaped(host, *fleet):
        from corridor.protocol.transport import loopback_agent_config

        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            await status_where(status, lambda m: m.phase == "executing")
            await asyncio.sleep(0.5)
            fleet[1].send_signal(signal.SIGSTOP)
            await asyncio.sleep(3.0)  # past the 2 s lease: its token goes
            fleet[1].send_signal(signal.SIGCONT)
            out, err = host.communicate(timeout=240)
        for agent in fleet:
            assert agent.wait(timeout=30) == 0
    assert host.returncode == 0, err[-3000:]
    summary = json_summary(out)
    check_all_done(summary, 6)
    assert "r2 disconnected" in err and "r2 is back after" in err


async def test_host_killed_during_exploration_starts_it_again(free_port: int, tmp_path: Path) -> None:
    """The agents follow the new host's life (its incarnation): round 0 of the restarted host is
    answered, not ignored as an old round."""
    from corridor.protocol.transport import loopback_agent_config

    port = str(free_port)
    args = ("host", "--missions", "0", "--agents", "3", "--steps", "8", "--port", port, "--json", "--min-round", "0.3",
            "--state", str(tmp_path / "state"))  # fmt: skip
    host = corridor(*args)
    fleet = [corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", "3") for i in (1, 2, 3)]
    with reaped(host, *fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            await status_where(status, lambda m: m.step >= 3)
        host.kill()
        host.wait(timeout=10)
        restarted = corridor(*args)
        with reaped(restarted):
            out, err = restarted.communicate(timeout=180)
        for agent in fleet:
            assert agent.wait(timeout=30) == 0
    assert restarted.returncode == 0, err[-3000:]
    summary = json_summary(out)
    assert summary["failure"] is None and summary["steps"] == 8
    assert summary["agents_lost"] == []
    assert "no scan from" not in err
    assert summary["scans"] == 3 * 9


async def test_interrupted_run_reports_what_was_done(free_port: int) -> None:
    from corridor.protocol.transport import loopback_agent_config

    port = str(free_port)
    host = corridor("host", "--agents", "2", "--missions", "3", "--port", port, "--json", *FAST)
    fleet = [corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", "2") for i in (1, 2)]
    with reaped(host, *fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            await status_where(status, lambda m: m.phase == "executing")
        await asyncio.sleep(4.0)
        host.send_signal(signal.SIGINT)
        out, err = host.communicate(timeout=60)
        for agent in fleet:
            assert agent.wait(timeout=30) == 0  # dismissed
    assert host.returncode == 130, err[-3000:]
    summary = json_summary(out)
    assert summary["missions"] == 6
    assert isinstance(summary["failure"], str) and summary["failure"].startswith("interrupted")
    assert "mission(s) undone" in summary["failure"]
    assert summary["conflicts"] == 0
    assert isinstance(summary["min_separation_margin_m"], float)
    assert 0 <= summary["missions_completed"] < 6


async def test_agent_restarted_during_exploration_is_readmitted(free_port: int) -> None:
    """A restarted agent process is a new incarnation: its scans (seq counting from 1 again) are
    admitted once its token is back, not dropped as stale."""
    from corridor.protocol.transport import loopback_agent_config

    port = str(free_port)
    host = corridor("host", "--missions", "0",
                    "--agents", "3", "--steps", "14", "--port", port, "--json", "--min-round", "0.3",
                    "--round-timeout", "2")  # fmt: skip
    fleet = [corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", "3") for i in (1, 2, 3)]
    with reaped(host, *fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            await status_where(status, lambda m: m.step >= 3)
            fleet[1].kill()
            fleet[1].wait(timeout=10)
            again = corridor("agent", "--id", "r2", "--port", port, "--fleet-size", "3")
            with reaped(again):
                out, err = host.communicate(timeout=180)
                assert again.wait(timeout=30) == 0
        for agent in (fleet[0], fleet[2]):
            assert agent.wait(timeout=30) == 0
    assert host.returncode == 0, err[-3000:]
    summary = json_summary(out)
    assert summary["failure"] is None and summary["steps"] == 14
    assert summary["agents_lost"] == [] and summary["rejoined"] == 1
    assert "stale_seq" not in summary["dropped"].get("r2", {})
    last_rounds = [line for line in err.splitlines() if line.startswith("step ")][-3:]
    assert all("scans 3" in line for line in last_rounds), last_rounds
