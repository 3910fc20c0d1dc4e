"""The agent process: a simulated robot (traffic.robot.SimRobot) behind Zenoh (DESIGN §2, §3.8).

One `AgentRuntime` per robot; `corridor agent --count K` runs K of them in one process, each with
its own id, key space and liveliness token.

Exploration (the paper's loop, driven by the host): the host sends a `MoveCommand` for round k;
the agent moves (eq 2; stopping at contact if the move would hit a true obstacle), takes its 16
sonar measurements and publishes a `Scan` for round k. Commands are idempotent: a repeat of the
last round's command re-sends the last scan; an older one is ignored. Round 0 is a move of length 0
(the scan at the start pose).

Missions: a `PlanCommand` gives timed samples of the reserved trajectory on the host's mission
clock; the agent follows them (linear interpolation between samples) and publishes `AgentState`
at `state_rate_hz`. A configured fault (`Fault`) makes it freeze for a while (a delay the host must
notice) or stop publishing entirely (a hang).

Incarnations: the agent picks its `incarnation` (wall-clock ns) when it starts and stamps it on
every message, `seq` counting within it, so a restarted agent is re-admitted by the host. Commands
are checked against the host's incarnation: one from an older host life is dropped; a newer one
(a restarted host) is adopted and starts the round count again; within one host life a move's
`step` may not jump further ahead than rounds could have passed (`MAX_STEP_JUMP` plus
`MAX_ROUNDS_PER_S` per second since the last command), so a forged `step = 999999` cannot make the
agent ignore every later real round.

The host's presence: the agent watches `alive/host`. When the token goes (the host died, or the
link to it was silent for the lease), the agent holds position on its plan (its mission clock
stops advancing for it; it reports speed 0 and note "holding: host lost"); when the host is back
it resumes from there, late, and the host re-plans it from where it is.

Error handling: a malformed command is logged, counted and dropped; the agent keeps serving. A
`StopCommand` or the stop event ends the runtime; the liveliness token goes with the session.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from corridor.protocol.codec import decode, encode
from corridor.protocol.errors import ProtocolError
from corridor.protocol.keys import Keys
from corridor.protocol.messages import AgentState, Message, MoveCommand, PlanCommand, Scan, StopCommand
from corridor.protocol.sequence import MAX_SKEW_NS
from corridor.protocol.transport import Bus, LivelinessEvent, Received
from corridor.traffic.execution import start_offset_s
from corridor.traffic.motion import motion_start_s
from corridor.traffic.robot import MoveOrder, Pose, SimRobot

log = logging.getLogger(__name__)

MAX_STEP_JUMP = 8  # rounds a move may skip at once (an agent re-admitted after a short loss)
MAX_ROUNDS_PER_S = 100.0  # the fastest the host runs rounds: a long silence allows a larger jump
IDLE_BEACON_AFTER_S = 3.0  # no plan and no command for this long: say where we are (a service admits us)
IDLE_BEACON_PERIOD_S = 1.0


@dataclass(frozen=True, slots=True, kw_only=True)
class Fault:
    """An injected fault for tests and demos: at mission time `at_s`, freeze for `duration_s`
    (kind "delay": the robot stands still but keeps publishing state)."""

    kind: str
    at_s: float
    duration_s: float


@dataclass(slots=True)
class AgentCounters:
    commands: int = 0
    bad_commands: int = 0
    old_host_commands: int = 0  # from an older host incarnation, or a step jump: dropped
    host_losses: int = 0  # times the host's liveliness token went while the agent ran
    scans_sent: int = 0
    states_sent: int = 0
    plans_completed: int = 0
    plans: list[str] = field(default_factory=list)


def _motion_start_s(plan: PlanCommand) -> float:
    """When the plan first leaves its first point (its last time when it never does)."""
    return motion_start_s(plan.times_s, tuple(zip(plan.xs_m, plan.ys_m, strict=True)))


class AgentRuntime:
    def __init__(
        self,
        *,
        bus: Bus,
        keys: Keys,
        agent_id: str,
        robot: SimRobot,
        max_range_m: float,
        state_rate_hz: float = 10.0,
        fault: Fault | None = None,
        state_when_idle: bool = False,
        agent_type: str = "",
    ) -> None:
        self.bus = bus
        self.keys = keys
        self.agent_id = agent_id
        self.robot = robot
        self.max_range_m = max_range_m
        self.state_period_s = 1.0 / state_rate_hz
        self.fault = fault
        self.state_when_idle = state_when_idle  # publish (mode "idle") before the first plan too
        self.agent_type = agent_type  # announced in every scan (the host builds one AN per type)
        self.counters = AgentCounters()
        self._seq = 0
        self.incarnation = time.time_ns()  # this life of the agent: a restart is a new one
        self._host_incarnation = -1  # the host life whose commands we follow
        self._last_command_ns = time.time_ns()
        self._host_seen = False
        self._host_alive = False
        self._hold_from_s: float | None = None  # mission time the current hold began
        self._last_step = -1
        self._last_scan: bytes | None = None
        self._plan: PlanCommand | None = None
        self._plan_done_sent = False
        self._pose_override: Pose | None = None
        self._frozen_until_s: float | None = None
        self._fault_used = False
        self._time_offset_s = 0.0  # accumulated delay (the robot runs late by this much)
        self._standing_at: tuple[float, float] | None = None  # off its plan's path: stopped here

    @property
    def pose(self) -> Pose:
        """Where the robot is: on its mission trajectory once it has one, else the simulated pose."""
        return self._pose_override if self._pose_override is not None else self.robot.pose

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    # -- exploration -------------------------------------------------------------------------
    def _on_move(self, command: MoveCommand) -> None:
        if command.step < self._last_step:
            log.debug("%s: ignoring old move for round %d", self.agent_id, command.step)
            return
        if command.step == self._last_step and self._last_scan is not None:
            self.bus.put(self.keys.agent_scan(self.agent_id), self._last_scan)
            return
        travelled_m, contact = 0.0, False
        if command.distance_m > 0.0:
            outcome = self.robot.move(MoveOrder(direction_rad=command.direction_rad, distance_m=command.distance_m))
            travelled_m, contact = outcome.travelled_m, outcome.contact
        ranges = self.robot.scan()
        pose = self.robot.pose
        scan = Scan(
            agent_id=self.agent_id,
            seq=self._next_seq(),
            stamp_ns=time.time_ns(),
            incarnation=self.incarnation,
            step=command.step,
            x_m=pose.x_m,
            y_m=pose.y_m,
            heading_rad=math.remainder(pose.heading_rad, math.tau),
            n_sensors=len(ranges),
            max_range_m=self.max_range_m,
            ranges_m=tuple(float(r) for r in ranges),
            contact=contact,
            travelled_m=travelled_m,
            agent_type=self.agent_type,
        )
        self._last_step = command.step
        self._last_scan = encode(scan)
        self.bus.put(self.keys.agent_scan(self.agent_id), self._last_scan)
        self.counters.scans_sent += 1

    # -- missions ----------------------------------------------------------------------------
    def _mission_time_s(self, plan: PlanCommand) -> float:
        return (time.time_ns() - plan.epoch_ns) * 1e-9 * plan.time_scale

    def _position_on_plan(self, plan: PlanCommand, t_s: float) -> tuple[float, float, float, float]:
        """(x, y, heading, speed) on the plan at mission time t (clamped to its ends)."""
        times = plan.times_s
        if t_s <= times[0]:
            return plan.xs_m[0], plan.ys_m[0], self.pose.heading_rad, 0.0
        if t_s >= times[-1]:
            return plan.xs_m[-1], plan.ys_m[-1], self.pose.heading_rad, 0.0
        index = int(np.searchsorted(times, t_s, side="right")) - 1
        t0, t1 = times[index], times[index + 1]
        a = (t_s - t0) / (t1 - t0)
        x0, y0 = plan.xs_m[index], plan.ys_m[index]
        x1, y1 = plan.xs_m[index + 1], plan.ys_m[index + 1]
        dx, dy = x1 - x0, y1 - y0
        step = math.hypot(dx, dy)
        heading = math.atan2(dy, dx) if step > 1e-9 else self.pose.heading_rad
        return x0 + a * dx, y0 + a * dy, heading, step / (t1 - t0)

    def _state_tick(self) -> None:
        plan = self._plan
        mode, plan_id, progress, speed = "idle", "", 0.0, 0.0
        x, y, heading = self.pose.x_m, self.pose.y_m, self.pose.heading_rad
        sim_time_s = 0.0
        if plan is not None:
            now_s = self._mission_time_s(plan)
            sim_time_s = max(now_s, 0.0)
            fault = self.fault
            if fault is not None and not self._fault_used and now_s >= fault.at_s and now_s < plan.times_s[-1]:
                self._fault_used = True
                self._frozen_until_s = now_s + fault.duration_s
                log.warning("%s: injected %s fault for %.1f s", self.agent_id, fault.kind, fault.duration_s)
            if self._frozen_until_s is not None:
                if now_s < self._frozen_until_s:
                    self._time_offset_s += self.state_period_s * plan.time_scale
                else:
                    self._frozen_until_s = None
            holding = self.holding and now_s - self._time_offset_s < plan.times_s[-1]
            if holding:  # the host is gone: stand still where we are (the plan's clock stops for us)
                if self._hold_from_s is None:
                    self._hold_from_s = now_s
                follow_s = self._hold_from_s - self._time_offset_s
            else:
                if self._hold_from_s is not None:  # resume from where we stood: late by the hold
                    self._time_offset_s += now_s - self._hold_from_s
                    self._hold_from_s = None
                follow_s = now_s - self._time_offset_s
            x, y, heading, speed = self._position_on_plan(plan, follow_s)
            if self._frozen_until_s is not None or holding:
                speed = 0.0
            if self._standing_at is not None:  # off the plan's path: stopped, the host plans it again
                (x, y), heading, speed = self._standing_at, self.pose.heading_rad, 0.0
            self._pose_override = Pose(x_m=x, y_m=y, heading_rad=heading)
            span = plan.times_s[-1] - plan.times_s[0]
            progress = 1.0 if span <= 0 else min(max((follow_s - plan.times_s[0]) / span, 0.0), 1.0)
            if self._standing_at is not None:
                progress = 0.0  # not at the plan's end, whatever the plan
            plan_id = plan.plan_id
            mode = "parked" if progress >= 1.0 else "executing"
            if progress >= 1.0 and not self._plan_done_sent:
                self._plan_done_sent = True
                self.counters.plans_completed += 1
        state = AgentState(
            agent_id=self.agent_id,
            seq=self._next_seq(),
            stamp_ns=time.time_ns(),
            incarnation=self.incarnation,
            mode=mode,
            x_m=x,
            y_m=y,
            heading_rad=math.remainder(heading, math.tau),
            speed_mps=min(speed, 100.0),
            sim_time_s=sim_time_s,
            plan_id=plan_id,
            progress=progress,
            note="holding: host lost" if self.holding else "off its plan: stopped" if self._standing_at else "",
            agent_type=self.agent_type,
        )
        self.bus.put(self.keys.agent_state(self.agent_id), encode(state), reliable=False)
        self.counters.states_sent += 1

    def _on_plan(self, command: PlanCommand) -> None:
        if self._plan is not None and command.plan_id == self._plan.plan_id:
            return  # a repeat of the plan we follow
        log.info("%s: plan %s (%d samples)", self.agent_id, command.plan_id, len(command.times_s))
        # its first plan begins at the nearest segment's middle: it is placed there (README, known defects)
        here = self._where_now() if self._plan is not None else (command.xs_m[0], command.ys_m[0])
        offset_s = self._start_offset_s(command, here)
        if offset_s is None:
            log.warning("%s: plan %s begins off where it stands (%.2f, %.2f): stopped there",
                        self.agent_id, command.plan_id, *here)  # fmt: skip
        self._standing_at = None if offset_s is not None else here
        self._plan = command
        self._plan_done_sent = False
        self._time_offset_s = offset_s or 0.0
        self._hold_from_s = None
        self.counters.plans.append(command.plan_id)

    def _where_now(self) -> tuple[float, float]:
        """Where the robot is at this instant: on the plan it follows (its pose is only updated at
        each state tick, up to a tick of mission time ago), else its pose."""
        old = self._plan
        if self._standing_at is not None:
            return self._standing_at
        if old is None or self._frozen_until_s is not None or self._hold_from_s is not None:
            return self.pose.x_m, self.pose.y_m
        x, y, _, _ = self._position_on_plan(old, self._mission_time_s(old) - self._time_offset_s)
        return x, y

    def _start_offset_s(self, plan: PlanCommand, here: tuple[float, float]) -> float | None:
        """How late the robot is on a plan that just reached it, None: it cannot join the plan from
        where it stands and stops there (`traffic.execution.start_offset_s`)."""
        times = np.asarray(plan.times_s, dtype=np.float64)
        points = np.column_stack([plan.xs_m, plan.ys_m]).astype(np.float64)
        return start_offset_s(times, points, here, self._mission_time_s(plan), _motion_start_s(plan))

    # -- the host's presence and incarnation --------------------------------------------------
    @property
    def holding(self) -> bool:
        """True while the host's token is gone (after it was seen): hold position."""
        return self._host_seen and not self._host_alive

    def on_host_liveliness(self, event: LivelinessEvent) -> None:
        if event.alive:
            if self._host_seen and not self._host_alive:
                log.warning("%s: the host is back: resuming", self.agent_id)
            self._host_seen = self._host_alive = True
        elif self._host_alive:
            self._host_alive = False
            self.counters.host_losses += 1
            log.warning("%s: the host is gone: holding position until it returns", self.agent_id)

    def _from_current_host(self, message: Message) -> bool:
        """Whether a command comes from the host life we follow (adopting a newer one)."""
        now_ns = time.time_ns()
        if message.incarnation < self._host_incarnation:
            log.warning("%s: dropped a %s from an older host life", self.agent_id, message.TYPE)
            return False
        if message.incarnation > now_ns + MAX_SKEW_NS:
            log.warning("%s: dropped a %s from a host life in the future", self.agent_id, message.TYPE)
            return False
        if message.incarnation > self._host_incarnation:
            if self._host_incarnation >= 0:
                log.warning("%s: a new host life: following it", self.agent_id)
            self._host_incarnation = message.incarnation
            self._last_step, self._last_scan = -1, None
        if isinstance(message, MoveCommand) and message.step > self._last_step + 1:
            elapsed_s = (now_ns - self._last_command_ns) * 1e-9
            if message.step - self._last_step > MAX_STEP_JUMP + MAX_ROUNDS_PER_S * elapsed_s:
                log.warning("%s: dropped a move for round %d after round %d: too far ahead", self.agent_id,
                            message.step, self._last_step)  # fmt: skip
                return False
        self._last_command_ns = now_ns
        return True

    # -- main loop ---------------------------------------------------------------------------
    def _handle(self, received: Received) -> bool:
        """Apply one command; False when the agent must stop."""
        try:
            message: Message = decode(received.payload)
        except ProtocolError as error:
            self.counters.bad_commands += 1
            log.warning("%s: dropped a bad command: %s", self.agent_id, error)
            return True
        if message.agent_id != self.agent_id:
            self.counters.bad_commands += 1
            log.warning("%s: dropped a command addressed to %s", self.agent_id, message.agent_id)
            return True
        if not self._from_current_host(message):
            self.counters.old_host_commands += 1
            return True
        self.counters.commands += 1
        if isinstance(message, MoveCommand):
            self._on_move(message)
        elif isinstance(message, PlanCommand):
            self._on_plan(message)
        elif isinstance(message, StopCommand):
            log.info("%s: stop (%s)", self.agent_id, message.reason)
            return False
        else:
            self.counters.bad_commands += 1
            log.warning("%s: dropped an unexpected %s on the command key", self.agent_id, message.TYPE)
        return True

    async def run(self, stop: asyncio.Event) -> AgentCounters:
        commands = self.bus.subscribe(self.keys.agent_cmd(self.agent_id), maxsize=256)
        # The token comes after the subscriber: a host that sees it can already reach us.
        self.bus.declare_token(self.keys.alive_agent(self.agent_id))
        hosts = self.bus.watch_liveliness(self.keys.alive_host)
        log.info("%s: ready at %s", self.agent_id, self.robot.pose)
        next_state = time.monotonic()
        next_beacon = time.monotonic() + IDLE_BEACON_AFTER_S
        while not stop.is_set():
            while (event := hosts.get_nowait()) is not None:
                self.on_host_liveliness(event)
            publishing = self._plan is not None or self.state_when_idle
            # issue 11: a robot started after the exploration (joining a running service) gets no
            # move: without a plan and without commands it reports an idle state every second, so
            # the host can admit it
            quiet_s = (time.time_ns() - self._last_command_ns) * 1e-9
            if not publishing and quiet_s >= IDLE_BEACON_AFTER_S and time.monotonic() >= next_beacon:
                next_beacon = time.monotonic() + IDLE_BEACON_PERIOD_S
                self._state_tick()
            timeout = max(next_state - time.monotonic(), 0.0) if publishing else 0.5
            try:
                async with asyncio.timeout(timeout):
                    received = await commands.get()
            except TimeoutError:
                received = None
            if received is not None and not self._handle(received):
                break
            if publishing and time.monotonic() >= next_state:
                self._state_tick()
                next_state = max(next_state + self.state_period_s, time.monotonic() - self.state_period_s)
        return self.counters
