"""Real Zenoh sessions on loopback: pub/sub, liveliness and queries through protocol.transport."""

from __future__ import annotations

import asyncio

from corridor.protocol.keys import Keys
from corridor.protocol.transport import loopback_agent_config, loopback_host_config, open_bus

KEYS = Keys("test")


async def test_pub_sub_liveliness_and_query(free_port: int) -> None:
    async with open_bus(loopback_host_config(free_port)) as host:
        scans = host.subscribe(KEYS.all_scans)
        alive = host.watch_liveliness(KEYS.alive_agents)

        async def answer(payload: bytes | None) -> bytes:
            return b"echo:" + (payload or b"")

        host.serve(KEYS.host_plan, answer)
        async with open_bus(loopback_agent_config(free_port)) as agent:
            agent.declare_token(KEYS.alive_agent("r1"))
            async with asyncio.timeout(10):
                event = await alive.get()
                assert event.alive and event.key == KEYS.alive_agent("r1")
                # publish until the route is up, then check the first sample that arrives
                while scans.qsize() == 0:
                    agent.put(KEYS.agent_scan("r1"), b"hello")
                    await asyncio.sleep(0.05)
                sample = await scans.get()
                assert sample.key == KEYS.agent_scan("r1") and sample.payload == b"hello"
                replies = await agent.query(KEYS.host_plan, b"abc", timeout_s=5)
                assert replies == [b"echo:abc"]
        async with asyncio.timeout(10):
            event = await alive.get()
            assert not event.alive and event.key == KEYS.alive_agent("r1")


async def test_more_queries_in_flight_than_the_default_thread_pool_has_threads(free_port: int) -> None:
    """Every get blocks a thread until its replies are in. On asyncio's default pool (cpu + 4
    threads: 6 on a 2-core machine) a task generator had 6 submissions in flight whatever it asked
    for, and a 300-agent row was never saturated. The queryable here answers none until 24 are
    waiting at once: on the default pool it would never see more than 6."""
    waiting = 24
    arrived = 0
    all_in = asyncio.Event()

    async def answer(payload: bytes | None) -> bytes:
        nonlocal arrived
        if payload == b"route":
            return b"up"
        arrived += 1
        if arrived >= waiting:
            all_in.set()
        await all_in.wait()
        return payload or b""

    async with open_bus(loopback_host_config(free_port)) as host:
        host.serve(KEYS.host_plan, answer)
        async with open_bus(loopback_agent_config(free_port)) as agent:
            async with asyncio.timeout(10):  # the route: one query answered before the real test
                while not await agent.query(KEYS.host_plan, b"route", timeout_s=1):
                    await asyncio.sleep(0.05)
            async with asyncio.timeout(20):
                replies = await asyncio.gather(
                    *(agent.query(KEYS.host_plan, str(i).encode(), timeout_s=15) for i in range(waiting))
                )
            assert arrived == waiting and all_in.is_set()
            assert sorted(r[0] for r in replies) == sorted(str(i).encode() for i in range(waiting))
