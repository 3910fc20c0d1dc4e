"""The agent runtime without Zenoh (a recording fake bus): it holds position while the host is
gone and resumes when it returns, and checks commands against the host's incarnation."""

from __future__ import annotations

import time
from typing import Any

from corridor.agents.runtime import AgentRuntime
from corridor.maps import load_workspace
from corridor.protocol.codec import decode, encode
from corridor.protocol.keys import Keys
from corridor.protocol.messages import AgentState, MoveCommand, PlanCommand, Scan
from corridor.protocol.sequence import MAX_SKEW_NS
from corridor.protocol.transport import LivelinessEvent, Received
from corridor.traffic.robot import SimRobot
from corridor.traffic.sonar import SonarConfig

KEYS = Keys("default")


class FakeBus:
    def __init__(self) -> None:
        self.sent: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes, *, reliable: bool = True) -> None:
        self.sent.append((key, payload))


def runtime() -> tuple[AgentRuntime, FakeBus]:
    workspace = load_workspace("hall", resolution_m=None)
    from corridor.traffic.robot import start_poses

    pose = start_poses(workspace, n_agents=1, seed=0, radius_m=0.25)[0]
    robot = SimRobot(workspace=workspace, pose=pose, sonar=SonarConfig(), radius_m=0.25, seed=1)
    bus = FakeBus()
    agent = AgentRuntime(bus=bus, keys=KEYS, agent_id="r1", robot=robot, max_range_m=10.0)  # type: ignore[arg-type]
    return agent, bus


def command(message: Any) -> Received:
    return Received(key=KEYS.agent_cmd("r1"), payload=encode(message), received_ns=time.time_ns())


def move(step: int, incarnation: int) -> MoveCommand:
    return MoveCommand(agent_id="r1", seq=step + 1, stamp_ns=time.time_ns(), incarnation=incarnation, step=step,
                       direction_rad=0.0, distance_m=0.0)  # fmt: skip


def scans(bus: FakeBus) -> list[Scan]:
    return [decode(p, expect=Scan) for k, p in bus.sent if k.endswith("/scan")]


def test_moves_follow_the_host_life_and_refuse_far_jumps() -> None:
    agent, bus = runtime()
    host = time.time_ns() - 10**9
    assert agent._handle(command(move(0, host)))
    assert agent._handle(command(move(1, host)))
    assert agent._handle(command(move(999_999, host)))  # forged: far ahead in the same life
    assert agent._handle(command(move(2, host)))  # the real next round is still served
    assert [s.step for s in scans(bus)] == [0, 1, 2]
    assert agent.counters.old_host_commands == 1
    restarted = host + 5 * 10**8
    assert agent._handle(command(move(0, restarted)))  # a new host life: round 0 again
    assert agent._handle(command(move(3, host)))  # the old life is over
    assert agent._handle(command(move(0, time.time_ns() + 2 * MAX_SKEW_NS)))  # a life in the future
    assert [s.step for s in scans(bus)] == [0, 1, 2, 0]
    assert agent.counters.old_host_commands == 3
    assert all(s.incarnation == agent.incarnation for s in scans(bus))


def test_holds_position_while_the_host_is_gone_and_resumes() -> None:
    agent, bus = runtime()
    now = time.time_ns()
    plan = PlanCommand(
        agent_id="r1", seq=1, stamp_ns=now, incarnation=now, plan_id="p1", mission_index=0, epoch_ns=now,
        time_scale=10.0, times_s=(0.0, 100.0), xs_m=(2.0, 12.0), ys_m=(2.0, 2.0), segment_ids=(), t_in_s=(),
        t_out_s=(),
    )  # fmt: skip
    agent.on_host_liveliness(LivelinessEvent(KEYS.alive_host, True))
    agent._handle(command(plan))
    agent._state_tick()
    time.sleep(0.2)
    agent.on_host_liveliness(LivelinessEvent(KEYS.alive_host, False))
    assert agent.holding and agent.counters.host_losses == 1
    held = []
    for _ in range(5):
        time.sleep(0.1)
        agent._state_tick()
        held.append(decode(bus.sent[-1][1], expect=AgentState))
    assert {round(s.x_m, 6) for s in held[1:]} == {round(held[0].x_m, 6)}  # stands still
    assert all(s.speed_mps == 0.0 and s.note == "holding: host lost" for s in held)
    agent.on_host_liveliness(LivelinessEvent(KEYS.alive_host, True))
    agent._state_tick()
    first = decode(bus.sent[-1][1], expect=AgentState)
    assert abs(first.x_m - held[-1].x_m) < 1e-9  # it goes on from where it stood (late by the hold)
    time.sleep(0.3)
    agent._state_tick()
    resumed = decode(bus.sent[-1][1], expect=AgentState)
    assert resumed.x_m > held[-1].x_m and resumed.speed_mps > 0 and resumed.note == ""
