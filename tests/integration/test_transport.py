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
