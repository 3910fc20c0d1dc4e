"""Missions over Zenoh with real processes: completion without conflict, a delay, a killed agent,
a killed and restarted host, and bad messages in the middle of it all."""

from __future__ import annotations

import asyncio
import re
import signal
from pathlib import Path

import numpy as np
import pytest

from corridor.host.fleet import MISSION_DOC
from corridor.host.store import Store
from corridor.protocol.codec import decode, encode
from corridor.protocol.keys import Keys
from corridor.protocol.messages import AgentState, HostStatus, ReservationsReply, ReservationsRequest
from corridor.protocol.transport import Bus, Inbox, Received, loopback_agent_config, open_bus
from corridor.traffic.occupancy import OccupancyTable
from tests.integration.procs import corridor, json_summary, reaped
from tests.rrd import entity_paths, timelines

KEYS = Keys("default")
FAST = ("--time-scale", "20", "--speed", "1.0")


def check_clean_run(summary: dict[str, object], *, missions: int) -> None:
    assert summary["failure"] is None
    assert summary["missions"] == missions
    assert summary["conflicts"] == 0
    margin = summary["min_separation_margin_m"]
    assert isinstance(margin, float) and margin >= 0.0


def test_up_runs_missions_to_completion_without_conflict(tmp_path: Path) -> None:
    record = tmp_path / "missions.rrd"
    up = corridor("up", "--agents", "3", "--missions", "2", "--record", str(record), "--json", *FAST)
    with reaped(up):
        out, err = up.communicate(timeout=240)
    assert up.returncode == 0, err[-3000:]
    summary = json_summary(out)
    check_clean_run(summary, missions=6)
    assert summary["missions_completed"] == 6
    assert set(summary["agent_exit_codes"].values()) == {0}  # type: ignore[union-attr]
    entities = entity_paths(record)
    for entity in (
        "world/an/sim", "world/roadmap/safe", "world/roadmap/fast", "world/lanes", "world/segments", "world/docks",
        "world/agents/r1/plan", "metrics/reservations", "reservations/r1", "events",
    ):  # fmt: skip
        assert entity in entities, sorted(entities)
    assert any(e.startswith("world/plan/") for e in entities)
    assert {"step", "sim_time"} <= timelines(record)


def test_delayed_agent_triggers_a_replan() -> None:
    up = corridor(
        "up", "--agents", "3", "--missions", "1", "--no-record", "--json", *FAST, "--agent-fault", "r2=delay:4:15"
    )
    with reaped(up):
        out, err = up.communicate(timeout=240)
    assert up.returncode == 0, err[-3000:]
    summary = json_summary(out)
    check_clean_run(summary, missions=3)
    assert summary["missions_completed"] == 3
    assert summary["replans"] >= 1  # type: ignore[operator]
    assert "r2 is" in err and "late: re-planned" in err


async def wait_for_phase(
    status: Inbox[Received], phase: str, timeout_s: float = 120, *, newer_than: int = -1
) -> HostStatus:
    """The first status in `phase` from a host incarnation newer than `newer_than` (a status the
    killed host sent before it died may still be queued)."""
    async with asyncio.timeout(timeout_s):
        while True:
            message = decode((await status.get()).payload, expect=HostStatus)
            if message.phase == phase and message.incarnation > newer_than:
                return message


async def reservations(bus: Bus) -> set[tuple[str, str, str, float, float]]:
    request = ReservationsRequest(agent_id="probe", seq=1, stamp_ns=1, filter_agent_id="", t_from_s=0.0)
    async with asyncio.timeout(20):
        while True:
            replies = await bus.query(KEYS.host_reservations, encode(request), timeout_s=5)
            if replies:
                reply = decode(replies[0], expect=ReservationsReply)
                return set(
                    zip(reply.segment_ids, reply.agent_ids, reply.plan_ids, reply.t_in_s, reply.t_out_s, strict=True)
                )
            await asyncio.sleep(0.2)


def agents(port: str, n: int) -> list:  # type: ignore[type-arg]
    return [corridor("agent", "--id", f"r{i}", "--port", port, "--fleet-size", str(n)) for i in range(1, n + 1)]


async def test_killed_agent_is_an_obstacle_and_the_others_finish(free_port: int) -> None:
    port = str(free_port)
    host = corridor("host", "--agents", "3", "--missions", "2", "--port", port, "--json", *FAST)
    fleet = agents(port, 3)
    with reaped(host, *fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            await wait_for_phase(status, "executing")
            # (peers do not relay each other's data: this probe sees the host, not the agents)
            await asyncio.sleep(0.5)  # 10 s of mission time: r2 is on its way to its first dock
            fleet[1].send_signal(signal.SIGKILL)
            out, err = host.communicate(timeout=240)
    # an honest outcome (issue 10): a wreck leaves its missions undone, so the run failed and says why
    assert host.returncode == 1, err[-3000:]
    summary = json_summary(out)
    failure = summary["failure"]
    assert isinstance(failure, str) and "agents lost: r2" in failure and "mission(s) undone" in failure
    assert summary["missions"] == 6 and summary["conflicts"] == 0
    margin = summary["min_separation_margin_m"]
    assert isinstance(margin, float) and margin >= 0.0
    assert summary["agents_lost"] == ["r2"]
    # r1 and r3 finish their two missions, unless the wreck walls one of them in (then it says so)
    stuck = summary["agents_stuck"]
    assert isinstance(stuck, list) and set(stuck) <= {"r1", "r3"}
    assert summary["missions_completed"] >= 4 - 2 * len(stuck)
    assert "r2 disconnected: its windows are held" in err and "r2 lost: held as an obstacle" in err


async def test_host_killed_mid_run_resumes_with_the_same_reservations(free_port: int, tmp_path: Path) -> None:
    port = str(free_port)
    state = tmp_path / "state"
    args = ("host", "--agents", "3", "--missions", "2", "--port", port, "--json", "--state", str(state), *FAST)
    host = corridor(*args)
    fleet = agents(port, 3)
    with reaped(host, *fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            first = await wait_for_phase(status, "executing")
            await asyncio.sleep(0.5)
            before = await reservations(bus)
            assert before
            host.send_signal(signal.SIGKILL)
            host.wait(timeout=10)
            # what the dead host left on disk is everything it had reserved
            with Store(state) as store:
                saved = OccupancyTable.import_(store.load(MISSION_DOC)["table"])
                pf_u = store.load_array("pf/u")
                assert pf_u is not None and pf_u.shape == (64, 96)  # the PF map of the hall
                assert np.isfinite(pf_u).mean() > 0.5
            on_disk = {(str(r.segment_id), r.agent_id, r.plan_id, r.t_in_s, r.t_out_s) for r in saved.reservations()}
            assert before <= on_disk
            restarted = corridor(*args)
            with reaped(restarted):
                await wait_for_phase(status, "executing", newer_than=first.incarnation)
                after = await reservations(bus)
                # nothing is lost: a row is still there, or its agent has moved on to a newer plan, or
                # it is over (it ended before every window its agent still holds: expired)
                lost = {r for r in before if r not in after and not _superseded(r, after) and not _expired(r, after)}
                assert lost == set()
                out, err = restarted.communicate(timeout=240)
    assert restarted.returncode == 0, err[-3000:]
    summary = json_summary(out)
    assert summary["resumed"] is True
    check_clean_run(summary, missions=6)
    assert summary["missions_completed"] == 6
    for agent in fleet:
        assert agent.wait(timeout=20) == 0


def _plan_number(plan_id: str) -> int:
    return int(re.sub(r"^.*\.[a-z](\d+)$", r"\1", plan_id))


def _expired(row: tuple[str, str, str, float, float], after: set[tuple[str, str, str, float, float]]) -> bool:
    held = [r[3] for r in after if r[1] == row[1]]
    return bool(held) and row[4] <= min(held)


def _superseded(row: tuple[str, str, str, float, float], after: set[tuple[str, str, str, float, float]]) -> bool:
    """The agent holds a newer plan now (its mission went on after the restart)."""
    newer = [_plan_number(r[2]) for r in after if r[1] == row[1]]
    return bool(newer) and max(newer) > _plan_number(row[2])


async def test_bad_and_forged_states_do_not_disturb_a_run(free_port: int) -> None:
    port = str(free_port)
    # time scale 5, not FAST: the mission phase must outlast the 1 s status period and the time the
    # route to this probe takes to form, or the probe never sees "executing" (seen once under load)
    host = corridor("host", "--agents", "2", "--missions", "1", "--port", port, "--json", "--time-scale", "5")
    fleet = agents(port, 2)
    with reaped(host, *fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            await wait_for_phase(status, "executing")
            forged = AgentState(
                agent_id="r1", seq=10**12, stamp_ns=1, mode="parked", x_m=0.0, y_m=0.0, heading_rad=0.0,
                speed_mps=0.0, sim_time_s=1.0, plan_id="nope", progress=1.0, note="",
            )  # fmt: skip
            # a barrier (issue 10): junk until the host counted one, so the route to it is up (Zenoh
            # drops puts nobody is known to subscribe to yet), then the three
            sentinels = 0
            async with asyncio.timeout(60):
                while True:
                    bus.put(KEYS.agent_state("r2"), b"sentinel")
                    sentinels += 1
                    try:
                        async with asyncio.timeout(1.5):
                            while "malformed_state" not in decode((await status.get()).payload,
                                                                  expect=HostStatus).dropped_reasons:  # fmt: skip
                                pass
                        break
                    except TimeoutError:
                        continue
            for payload in (b"junk", b"\x00" * 100_000, encode(forged)):
                bus.put(KEYS.agent_state("r2"), payload)  # wrong agent / garbage on r2's key
            bus.put(KEYS.agent_cmd("r1"), b"not a command")  # the agent drops it and keeps going
            out, err = host.communicate(timeout=240)
    assert host.returncode == 0, err[-3000:]
    summary = json_summary(out)
    check_clean_run(summary, missions=2)
    assert summary["missions_completed"] == 2
    dropped = summary["dropped"]["r2"]  # type: ignore[index]
    counted_sentinels = dropped["malformed_state"] - 2
    assert 1 <= counted_sentinels <= sentinels
    assert dropped == {"malformed_state": 2 + counted_sentinels, "spoofed_state": 1}
    assert summary["bad_states"] == 3 + counted_sentinels


async def test_plan_queryable_answers_on_the_hosts_map_and_count_agents_share_a_process(free_port: int) -> None:
    """`host/plan` serves safe and fast paths on the map the host built; one `--count 3` process
    carries the whole fleet (three ids, three tokens)."""
    from corridor.protocol.messages import PlanReply, PlanRequest

    port = str(free_port)
    host = corridor("host", "--agents", "3", "--missions", "1", "--port", port, "--json", *FAST)
    fleet = corridor("agent", "--id", "r", "--count", "3", "--port", port, "--fleet-size", "3")
    with reaped(host, fleet):
        async with open_bus(loopback_agent_config(free_port)) as bus:
            status = bus.subscribe(KEYS.host_status)
            seen = await wait_for_phase(status, "executing")
            assert seen.agents_alive == ("r1", "r2", "r3")
            replies = {}
            for mode in ("safe", "fast"):
                request = PlanRequest(
                    agent_id="probe", seq=1, stamp_ns=1, start_x_m=3.0, start_y_m=3.0, goal_x_m=44.0, goal_y_m=28.0,
                    mode=mode,
                )  # fmt: skip
                answer = await bus.query(KEYS.host_plan, encode(request), timeout_s=10)
                replies[mode] = decode(answer[0], expect=PlanReply)
            outside = PlanRequest(
                agent_id="probe", seq=2, stamp_ns=1, start_x_m=-5.0, start_y_m=3.0, goal_x_m=44.0, goal_y_m=28.0,
                mode="fast",
            )  # fmt: skip
            refused = decode((await bus.query(KEYS.host_plan, encode(outside), timeout_s=10))[0], expect=PlanReply)
            out, err = host.communicate(timeout=240)
    for reply in replies.values():
        assert reply.error == "" and reply.nodes >= 2 and len(reply.xs_m) >= 2
        assert (reply.xs_m[0], reply.ys_m[0]) == pytest.approx((3.0, 3.0), abs=0.05)
        assert (reply.xs_m[-1], reply.ys_m[-1]) == pytest.approx((44.0, 28.0), abs=0.05)
    assert replies["fast"].length_m <= replies["safe"].length_m + 1e-6
    assert "start" in refused.error and "outside" in refused.error
    assert host.returncode == 0, err[-3000:]
    summary = json_summary(out)
    check_clean_run(summary, missions=3)
    assert fleet.wait(timeout=20) == 0
