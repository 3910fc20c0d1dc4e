"""A host with agents of two types over Zenoh: each type plans on its own area of navigation."""

from __future__ import annotations

import asyncio

from corridor.protocol.codec import decode, encode
from corridor.protocol.keys import Keys
from corridor.protocol.messages import HostStatus, PlanReply, PlanRequest
from corridor.protocol.transport import Bus, loopback_agent_config, open_bus
from tests.integration.procs import corridor, json_summary, reaped

KEYS = Keys("default")


async def plan(bus: Bus, agent_type: str) -> PlanReply:
    request = PlanRequest(
        agent_id="probe", seq=1, stamp_ns=1, start_x_m=3.0, start_y_m=3.0, goal_x_m=44.0, goal_y_m=28.0, mode="fast",
        agent_type=agent_type,
    )  # fmt: skip
    async with asyncio.timeout(30):
        while True:
            replies = await bus.query(KEYS.host_plan, encode(request), timeout_s=5)
            if replies:
                return decode(replies[0], expect=PlanReply)
            await asyncio.sleep(0.2)


async def test_host_plan_answers_per_type_and_the_summary_has_margins_per_type(free_port: int) -> None:
    port = str(free_port)
    host = corridor(
        "host", "--agents", "3", "--steps", "20", "--missions", "1", "--port", port, "--json",
        "--time-scale", "20", "--map-source", "truth",
    )  # fmt: skip
    fleet = [
        corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", "3", "--type", kind)
        for i, kind in ((1, "small"), (2, "small"), (3, "large"))
    ]
    with reaped(host, *fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            async with asyncio.timeout(120):
                while decode((await status.get()).payload, expect=HostStatus).phase != "executing":
                    pass
            small, large, unknown = await plan(bus, "small"), await plan(bus, "large"), await plan(bus, "huge")
            out, err = host.communicate(timeout=240)
    assert host.returncode == 0, err[-3000:]
    assert small.error == "" and large.error == "", (small.error, large.error)
    assert small.length_m > 0 and large.length_m > 0
    assert "unknown agent type 'huge'" in unknown.error
    summary = json_summary(out)
    assert summary["agent_types"] == {"small": 2, "large": 1}
    assert summary["an_m2"]["large"] < summary["an_m2"]["small"]
    assert summary["conflicts"] == 0 and summary["missions_completed"] == 3
    for shrink in summary["an_shrink_m2"].values():  # the true map (--map-source truth): no map error
        assert shrink["map_error"] == 0.0 and shrink["sensing"] > 0.0
    margins = summary["min_obstacle_margin_m"]
    assert set(margins) == {"small", "large"} and min(margins.values()) >= 0.0
