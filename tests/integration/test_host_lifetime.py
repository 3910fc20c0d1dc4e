"""A finished host lets go of its mission phase (real Zenoh on loopback, real agent processes):
`bench lifelong --compare` runs one host after another in one process."""

from __future__ import annotations

import asyncio
import gc
import subprocess
import threading
import weakref
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from corridor.cli.bench_fleet import until_executing
from corridor.host.config import HostConfig
from corridor.host.fleet import FleetConfig
from corridor.host.service import HostService, HostSummary
from corridor.maps import load_workspace
from corridor.protocol.transport import loopback_host_config, open_bus
from corridor.traffic.exploration import ExplorationConfig
from tests.integration.procs import corridor, reaped


def _service_and_agents(fleet: str, free_port: int, tmp_path: Path) -> tuple[HostConfig, subprocess.Popen[str]]:
    """A serving host's config and a process of two agents for it (hall, time scale 20)."""
    config = HostConfig(
        fleet=fleet, expected_agents=2, exploration=ExplorationConfig(n_agents=2, steps=0, seed=0),
        startup_timeout_s=60.0, missions=FleetConfig(time_scale=20.0, serve=True), map_source="truth",
        state_dir=str(tmp_path / "state"),
    )  # fmt: skip
    agents = corridor(
        "agent", "--id", "b", "--count", "2", "--fleet", fleet, "--fleet-size", "2", "--port", str(free_port),
        "--exit-with-parent",
    )  # fmt: skip
    return config, agents


@asynccontextmanager
async def _executing(
    config: HostConfig, free_port: int
) -> AsyncIterator[tuple[HostService, asyncio.Task[HostSummary], asyncio.Event]]:
    """The host on a loopback bus, running and executing: (service, its run task, the stop event).
    A run the test did not end is stopped on the way out."""
    async with open_bus(loopback_host_config(free_port)) as bus:
        service = HostService(bus=bus, workspace=load_workspace("hall"), config=config)
        stop = asyncio.Event()
        host = asyncio.create_task(service.run(stop))
        try:
            await until_executing(service, host, timeout_s=90.0)
            yield service, host, stop
        finally:
            if not host.done():
                stop.set()
                await asyncio.wait({host}, timeout=30)


async def test_a_finished_host_frees_its_traffic_core_at_once_and_leaves_no_core_thread(
    free_port: int, tmp_path: Path
) -> None:
    # was: the phase held bound methods of the service (is_alive, next_seq, on_resumed) and the
    # service held the phase: a cycle that kept the core, its layout and table until a full garbage
    # collection, which a process that just built them runs late (30 agents, 3 rows: 335 -> 366 -> 389 MB)
    config, agents = _service_and_agents("lifetime", free_port, tmp_path)
    with reaped(agents):
        async with _executing(config, free_port) as (service, host, stop):
            try:
                await asyncio.sleep(1.0)  # the core thread runs turns, the queryables are up
            finally:
                stop.set()
                summary = await host
            assert summary.failure is None
            assert service.fleet is not None
            fleet, core = weakref.ref(service.fleet), weakref.ref(service.fleet.core)
            gc.disable()  # freed by reference counting, not by a collection that happens to run
        try:
            del service, host
            assert fleet() is None and core() is None, "the finished host's mission phase is still alive"
        finally:
            gc.enable()
    assert [t.name for t in threading.enumerate() if t.name == "traffic-core"] == []


async def test_a_traffic_core_that_fails_ends_the_run_with_a_failure_naming_it(free_port: int, tmp_path: Path) -> None:
    # a failure in the core thread's own loop (outside a turn) killed the thread silently: the
    # service ran on without a core until stopped, and said nothing of it
    config, agents = _service_and_agents("broken", free_port, tmp_path)
    with reaped(agents):
        async with _executing(config, free_port) as (service, host, stop):
            try:
                assert service.fleet is not None

                def broken(**_: object) -> list[object]:
                    raise RuntimeError("inbox broken")

                service.fleet.states.get_batch = broken  # type: ignore[method-assign]
                async with asyncio.timeout(30):  # the run ends by itself, no stop needed
                    summary = await asyncio.shield(host)
            finally:
                stop.set()
                async with asyncio.timeout(30):  # (a dead core thread never answered the summary call)
                    summary = await host
    assert summary.failure is not None and "traffic core failed: RuntimeError: inbox broken" in summary.failure
