"""The mission phase of the host (DESIGN §3.4-3.8): from the explored PF map to missions driven on
reserved trajectories, monitored, re-planned, persisted.

    PF map → 2D projection → area of navigation (one agent type) → safe + fast roadmaps
           → lanes and segments (+ docks) → occupancy table → missions (traffic.missions)

Mission clock: sim seconds since `epoch_ns`, scaled by `time_scale` (agents follow their plans on
the same clock: wall-clock ns − epoch, × scale). A plan goes to its agent as a `PlanCommand`
(reliable delivery, congestion BLOCK); agents report `AgentState` at ≥ 10 Hz.

Monitor, every state: lateness on the plan (traffic.execution.match_on_plan) beyond the slack →
`Dispatcher.on_late`; parked on its plan → `on_arrived`; every tick: waiting agents are retried,
agents whose liveliness ended are `on_lost` (held as obstacles, plans crossing them re-planned).

Queryables: `host/plan` (PlanRequest → PlanReply, on the host's AN and roadmaps) and
`host/reservations` (ReservationsRequest → ReservationsReply, the occupancy table).

Persistence (`state_dir`): the projection grid and exploration results once, then the table and
the dispatcher after every change, in one SQLite (WAL) transaction each (host.store). A host
started on a state directory holding a mission resumes it: same map, same lanes, same
reservations, same epoch; agents re-announce themselves through liveliness.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from corridor.host.store import Store
from corridor.protocol.codec import decode, encode
from corridor.protocol.errors import ProtocolError
from corridor.protocol.keys import HOST_ID, KeyError_, Keys
from corridor.protocol.messages import (
    AgentState,
    PlanCommand,
    PlanReply,
    PlanRequest,
    ReservationsReply,
    ReservationsRequest,
)
from corridor.protocol.sequence import ACCEPTED, SequenceGate
from corridor.protocol.transport import Bus, Inbox, Received
from corridor.traffic.admission import DropLedger, Limits, MapExtent, Report, check_state
from corridor.traffic.execution import min_separation
from corridor.traffic.lanes import LaneGraph, build_lanes
from corridor.traffic.missions import Dispatch, Dispatcher, MissionParams, add_docks
from corridor.traffic.navarea import AgentType, AreaOfNavigation, area_of_navigation
from corridor.traffic.occupancy import OccupancyTable
from corridor.traffic.roadmap import PlanningError
from corridor.traffic.single_agent import Planner, build_planner
from corridor.traffic.validate import Trajectory, validate

log = logging.getLogger(__name__)

MISSION_DOC = "mission"
MAP_DOC = "map"


@dataclass(frozen=True, slots=True, kw_only=True)
class FleetConfig:
    missions_per_agent: int = 0
    time_scale: float = 10.0  # simulated seconds per wall second
    speed_mps: float = 1.0
    slack_s: float = 3.0
    robot_radius_m: float = 0.25
    navigation_error_m: float = 0.1
    segment_length_m: float = 1.0
    timeout_s: float = 300.0  # wall seconds for the whole mission phase
    tick_s: float = 0.2  # wall seconds between monitor ticks
    seed: int = 0


@dataclass(frozen=True, slots=True, kw_only=True)
class FleetSummary:
    missions: int
    missions_completed: int
    conflicts: int
    min_separation_margin_m: float
    replans: int
    agents_lost: tuple[str, ...]
    agents_stuck: tuple[str, ...]
    sim_time_s: float
    state_msgs: int
    bad_states: int
    docks: int
    segments: int
    resumed: bool


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Layout:
    """Everything built from one projection grid: deterministic, so a restarted host rebuilds it."""

    an: AreaOfNavigation
    planner: Planner
    lanes: LaneGraph
    docks: tuple[str, ...]


def build_layout(grid: np.ndarray[Any, Any], *, resolution_m: float, config: FleetConfig, n_agents: int) -> Layout:
    """AN → roadmaps → lanes → docks. Raises ValueError when the map cannot carry the fleet."""
    agent_type = AgentType(
        name="sim", radius_m=config.robot_radius_m, absolute_error_m=config.navigation_error_m, relative_error=0.0,
        corner_error_m=config.navigation_error_m,
    )  # fmt: skip
    an = area_of_navigation(grid, resolution_m=resolution_m, agent_type=agent_type)
    planner = build_planner(an)
    lanes = build_lanes(
        planner.safe_roadmap,
        agent_diameter_m=2 * config.robot_radius_m,
        navigation_error_m=config.navigation_error_m,
        segment_length_m=config.segment_length_m,
    )
    docks = add_docks(lanes, count=2 * n_agents + 2, inside=an.contains)
    if len(docks) < n_agents + 1:
        raise ValueError(f"the map has room for {len(docks)} docks, a fleet of {n_agents} needs {n_agents + 1}")
    return Layout(an=an, planner=planner, lanes=lanes, docks=tuple(docks))


@dataclass(slots=True)
class _Track:
    t_s: list[float] = field(default_factory=list)
    x_m: list[float] = field(default_factory=list)
    y_m: list[float] = field(default_factory=list)
    last_seq: int = -1
    incarnation: int = -1  # the agent's life these reports come from (a new one resets `previous`)
    previous: Report | None = None  # the last admitted report (admission's continuity checks)


class FleetPhase:
    def __init__(
        self,
        *,
        bus: Bus,
        keys: Keys,
        config: FleetConfig,
        recorder: Any | None,
        store: Store | None,
        is_alive: Callable[[str], bool],
        next_seq: Callable[[], int],
        on_progress: Callable[[str], None] | None = None,
        incarnation: int = 0,
        drops: DropLedger | None = None,
        inboxes: list[Inbox[Received]] | None = None,
        extent: MapExtent | None = None,
        gate: SequenceGate | None = None,
    ) -> None:
        self.bus = bus
        self.keys = keys
        self.config = config
        self.recorder = recorder
        self.store = store
        self.is_alive = is_alive  # liveliness, kept current by the host service
        self.next_seq = next_seq
        self.on_progress = on_progress
        self.layout: Layout | None = None
        self.dispatcher: Dispatcher | None = None
        self.epoch_ns = 0
        self.tracks: dict[str, _Track] = {}
        self.bad_states = 0
        self.state_msgs = 0
        self.resumed = False
        self._lost_done: set[str] = set()
        self._dirty = False
        self.incarnation = incarnation  # the host's, on every message it sends
        self.drops = drops if drops is not None else DropLedger()
        self._inboxes = inboxes if inboxes is not None else []
        self.extent = extent
        self.limits = Limits(max_speed_mps=max(5.0, 3.0 * config.speed_mps))
        # one gate per agent for scans and states alike (one seq counter per agent life): the life
        # learnt during exploration is the one states must come from
        self.state_gate = gate if gate is not None else SequenceGate()

    def _progress(self, text: str) -> None:
        if self.on_progress is not None:
            self.on_progress(f"[sim {max(self.now_s(), 0.0):7.1f} s] {text}")

    def _drop(self, reason: str, agent_id: str) -> bool:
        """Count a drop; True when it is worth a log line (see DropLedger.count)."""
        self.bad_states += 1
        return self.drops.count(reason, agent_id)

    # -- clock ---------------------------------------------------------------------------------
    def now_s(self) -> float:
        return (time.time_ns() - self.epoch_ns) * 1e-9 * self.config.time_scale

    # -- preparation -----------------------------------------------------------------------------
    async def prepare(self, grid: np.ndarray[Any, Any], *, resolution_m: float, agent_ids: list[str]) -> None:
        started = time.monotonic()
        self.layout = await asyncio.to_thread(
            build_layout, grid, resolution_m=resolution_m, config=self.config, n_agents=len(agent_ids)
        )
        layout = self.layout
        log.info(
            "layout: %d roadmap edges, %d segments, %d docks in %.2f s",
            layout.planner.safe_roadmap.number_of_edges(), len(layout.lanes.segments), len(layout.docks),
            time.monotonic() - started,
        )  # fmt: skip
        self.dispatcher = Dispatcher(
            lanes=layout.lanes,
            table=OccupancyTable(),
            docks=layout.docks,
            agent_ids=agent_ids,
            params=MissionParams(
                missions_per_agent=self.config.missions_per_agent, speed_mps=self.config.speed_mps,
                slack_s=self.config.slack_s, seed=self.config.seed,
            ),
        )  # fmt: skip
        # subscribe now: once the host says "executing", states must reach it
        self.states: Inbox[Received] = self.bus.subscribe(self.keys.all_states, maxsize=16384, per_sender=256)
        self._inboxes.append(self.states)
        self.bus.serve(self.keys.host_plan, self._answer_plan)
        self.bus.serve(self.keys.host_reservations, self._answer_reservations)
        if self.recorder is not None:
            self.recorder.log_layout(layout)

    def restore(self, document: Mapping[str, Any]) -> None:
        assert self.dispatcher is not None
        self.dispatcher.table = OccupancyTable.import_(document["table"])
        self.dispatcher.restore(document["dispatcher"])
        self.epoch_ns = int(document["epoch_ns"])
        self.resumed = True
        log.info(
            "resumed the mission at %.1f s sim with %d reservations",
            self.now_s(),
            len(self.dispatcher.table.reservations()),
        )

    def persist(self) -> None:
        if self.store is None or self.dispatcher is None or not self._dirty:
            return
        self.store.save(
            MISSION_DOC,
            {
                "epoch_ns": self.epoch_ns,
                "table": self.dispatcher.table.export(),
                "dispatcher": self.dispatcher.export(),
            },
        )
        self._dirty = False

    # -- queryables -----------------------------------------------------------------------------
    async def _answer_plan(self, payload: bytes | None) -> bytes:
        assert self.layout is not None
        request = decode(payload or b"", expect=PlanRequest)
        base: dict[str, Any] = dict(
            agent_id=HOST_ID, seq=self.next_seq(), stamp_ns=time.time_ns(), incarnation=self.incarnation
        )
        try:
            planned = await asyncio.to_thread(
                self.layout.planner.plan,
                (request.start_x_m, request.start_y_m),
                (request.goal_x_m, request.goal_y_m),
                mode=request.mode,
            )
        except (PlanningError, ValueError) as error:
            reply = PlanReply(**base, error=str(error)[:1000], nodes=0, length_m=0.0, execution_time_s=0.0,
                              complexity=0.0, xs_m=(), ys_m=())  # fmt: skip
            return encode(reply)
        report = planned.report
        points = planned.path.points_m
        reply = PlanReply(
            **base, error="", nodes=report.nodes, length_m=report.length_m, execution_time_s=report.execution_time_s,
            complexity=report.complexity, xs_m=tuple(float(v) for v in points[:, 0]),
            ys_m=tuple(float(v) for v in points[:, 1]),
        )  # fmt: skip
        return encode(reply)

    async def _answer_reservations(self, payload: bytes | None) -> bytes:
        assert self.dispatcher is not None
        request = decode(payload or b"", expect=ReservationsRequest)
        rows = [
            r
            for r in self.dispatcher.table.reservations(agent_id=request.filter_agent_id or None)
            if r.t_out_s > request.t_from_s
        ]
        reply = ReservationsReply(
            agent_id=HOST_ID, seq=self.next_seq(), stamp_ns=time.time_ns(), incarnation=self.incarnation,
            version=self.dispatcher.table.version,
            segment_ids=tuple(str(r.segment_id) for r in rows), agent_ids=tuple(r.agent_id for r in rows),
            plan_ids=tuple(r.plan_id for r in rows), t_in_s=tuple(r.t_in_s for r in rows),
            t_out_s=tuple(r.t_out_s for r in rows),
        )  # fmt: skip
        return encode(reply)

    # -- sending ---------------------------------------------------------------------------------
    def send(self, dispatches: list[Dispatch]) -> None:
        for d in dispatches:
            command = PlanCommand(
                agent_id=d.agent_id, seq=self.next_seq(), stamp_ns=time.time_ns(), incarnation=self.incarnation,
                plan_id=d.plan_id,
                mission_index=d.mission_index, epoch_ns=self.epoch_ns, time_scale=self.config.time_scale,
                times_s=tuple(float(max(t, 0.0)) for t in d.times_s),
                xs_m=tuple(float(v) for v in d.points_m[:, 0]), ys_m=tuple(float(v) for v in d.points_m[:, 1]),
                segment_ids=tuple(str(w[0]) for w in d.windows), t_in_s=tuple(float(w[1]) for w in d.windows),
                t_out_s=tuple(float(w[2]) for w in d.windows),
            )  # fmt: skip
            self.bus.put(self.keys.agent_cmd(d.agent_id), encode(command))
            if self.recorder is not None and self.dispatcher is not None and self.layout is not None:
                self.recorder.log_dispatch(d, now_s=self.now_s())
                self.recorder.log_reservations(
                    self.layout.lanes, self.dispatcher.table, d.agent_id, horizon_s=float(d.times_s[-1]) + 10.0
                )
        if dispatches:
            self._dirty = True
            self.persist()  # before anything else happens: no reservation is ever only in memory

    def resend_current(self) -> None:
        """After a restart: every agent gets its current plan again (agents ignore repeats)."""
        assert self.dispatcher is not None
        self.send([a.dispatch for a in self.dispatcher.agents.values() if a.dispatch is not None])

    # -- monitor ---------------------------------------------------------------------------------
    def on_state(self, received: Received) -> None:
        assert self.dispatcher is not None
        try:
            sender = self.keys.agent_id_of(received.key)
        except KeyError_ as error:
            if self._drop("malformed_state", "?"):
                log.warning("dropped a state on %s: %s", received.key, error)
            return
        try:
            state = decode(received.payload, expect=AgentState)
        except ProtocolError as error:
            if self._drop("malformed_state", sender):
                log.warning("dropped a bad state on %s: %s", received.key, error)
            return
        if state.agent_id != sender:
            if self._drop("spoofed_state", sender):
                log.warning("dropped a state from key %s claiming agent %s", received.key, state.agent_id)
            return
        if sender not in self.dispatcher.agents:
            if self._drop("unknown_agent_state", sender):
                log.warning("dropped a state from %s, not in the fleet", sender)
            return
        track = self.tracks.setdefault(sender, _Track())
        now = self.now_s()
        # meaning first (map, clock, limits), then the sequence gate: a state refused for what it
        # says never makes the gate adopt its incarnation or seq
        if self.extent is not None:
            previous = track.previous if state.incarnation == track.incarnation else None
            reason = check_state(
                self.extent, self.limits, now_s=now, t_s=state.sim_time_s, x_m=state.x_m, y_m=state.y_m,
                speed_mps=state.speed_mps, previous=previous,
            )  # fmt: skip
            if reason is not None:
                if self._drop(reason, sender):
                    log.warning("dropped a state from %s: %s (t %.1f, at %.1f, %.1f)", sender, reason,
                                state.sim_time_s, state.x_m, state.y_m)  # fmt: skip
                return
        verdict = self.state_gate.admit(sender, state.incarnation, state.seq, received.received_ns)
        if verdict != ACCEPTED:
            if self._drop(f"{verdict}_state", sender):
                log.warning("dropped a state from %s: %s (seq %d)", sender, verdict, state.seq)
            return
        if state.incarnation != track.incarnation:  # a new life of the agent: no continuity with the old
            track.incarnation = state.incarnation
        track.previous = Report(t_s=state.sim_time_s, x_m=state.x_m, y_m=state.y_m)
        track.last_seq = state.seq
        self.state_msgs += 1
        if track.t_s and state.sim_time_s <= track.t_s[-1]:
            return
        track.t_s.append(state.sim_time_s)
        track.x_m.append(state.x_m)
        track.y_m.append(state.y_m)
        if self.recorder is not None:
            self.recorder.log_agent_state(state)
        agent = self.dispatcher.agents[sender]
        if agent.dispatch is None or state.plan_id != agent.dispatch.plan_id:
            return  # still on an older plan: the new one is on its way
        if state.mode == "parked":
            before = self.dispatcher.missions_completed
            self.send(self.dispatcher.on_arrived(sender, state.plan_id, now))
            if self.dispatcher.missions_completed > before:
                total = self.config.missions_per_agent * len(self.dispatcher.agents)
                self._progress(
                    f"mission {self.dispatcher.missions_completed}/{total}: {sender} docked at {agent.segment}"
                )
            return
        lateness = self.dispatcher.lateness_s(sender, (state.x_m, state.y_m), now)
        if lateness > self.config.slack_s:
            log.warning("%s is %.1f s late: re-planning", sender, lateness)
            self._progress(f"{sender} is {lateness:.1f} s late: re-planning it and whoever it blocks")
            replanned = self.dispatcher.on_late(sender, (state.x_m, state.y_m), now)
            if self.recorder is not None:
                self.recorder.log_event(f"{sender} late by {lateness:.1f} s: re-planned {len(replanned)} agent(s)",
                                        level="WARN", sim_time_s=now)  # fmt: skip
            self.send(replanned)

    def tick(self) -> None:
        assert self.dispatcher is not None
        now = self.now_s()
        for agent_id, agent in self.dispatcher.agents.items():
            if not self.is_alive(agent_id) and agent_id not in self._lost_done and agent.status != "done":
                self._lost_done.add(agent_id)
                replanned = self.dispatcher.on_lost(agent_id, now)
                log.warning(
                    "%s lost during its mission: held as an obstacle, %d agent(s) re-planned", agent_id, len(replanned)
                )
                self._progress(f"{agent_id} lost: held as an obstacle, {len(replanned)} agent(s) re-planned")
                if self.recorder is not None:
                    self.recorder.log_event(f"{agent_id} lost: re-planned {len(replanned)} agent(s)", level="ERROR",
                                            sim_time_s=now)  # fmt: skip
                self.send(replanned)
                self._dirty = True
        self.send(self.dispatcher.retry(now))
        if self.recorder is not None and self.layout is not None:
            self.recorder.log_occupancy(self.layout.lanes, self.dispatcher.table, now_s=now)
        self.persist()

    async def run(self, positions: Mapping[str, tuple[float, float]], stop: asyncio.Event) -> FleetSummary:
        assert self.dispatcher is not None and self.layout is not None
        states = self.states
        if self.resumed:
            self.resend_current()
        else:
            self.epoch_ns = time.time_ns()
            self._dirty = True
            self.send(self.dispatcher.start(positions, self.now_s()))
        layout = self.layout
        self._progress(
            f"missions: {len(self.dispatcher.agents)} agents, {self.config.missions_per_agent} each, "
            f"{len(layout.lanes.segments)} segments, {len(layout.docks)} docks"
        )
        self.persist()
        deadline = time.monotonic() + self.config.timeout_s
        next_tick = time.monotonic()
        while not self.dispatcher.finished and not stop.is_set():
            if time.monotonic() > deadline:
                log.error("mission phase timed out after %.0f s", self.config.timeout_s)
                break
            timeout = max(next_tick - time.monotonic(), 0.0)
            try:
                async with asyncio.timeout(timeout):
                    received = await states.get()
                self.on_state(received)
                while (more := states.get_nowait()) is not None:
                    self.on_state(more)
            except TimeoutError:
                pass
            if time.monotonic() >= next_tick:
                self.tick()
                next_tick = time.monotonic() + self.config.tick_s
        self._dirty = True
        self.persist()
        return self.summary()

    def summary(self) -> FleetSummary:
        assert self.dispatcher is not None and self.layout is not None
        d = self.dispatcher
        now = self.now_s()
        radii = {a: self.config.robot_radius_m for a in d.agents}
        # the real trajectories: what the agents reported (10 Hz, linear in between), not the plans
        actual = {
            a: (np.asarray(t.t_s), np.asarray(t.x_m), np.asarray(t.y_m))
            for a, t in self.tracks.items()
            if len(t.t_s) >= 2
        }
        real = {
            a: Trajectory(t_s=t, xy_m=np.column_stack([x, y]), parked=False, waiting_before=False)
            for a, (t, x, y) in actual.items()
        }
        conflicts = validate(
            d.executed_windows(now), conflicting=self.layout.lanes.conflicting, trajectories=real, radii_m=radii
        )
        for conflict in conflicts[:10]:
            log.error("validator: %s", conflict)
        separation = min_separation(actual, radii)
        return FleetSummary(
            missions=self.config.missions_per_agent * len(d.agents),
            missions_completed=d.missions_completed,
            conflicts=len(conflicts),
            min_separation_margin_m=separation.margin_m,
            replans=d.replans,
            agents_lost=tuple(sorted(a for a, agent in d.agents.items() if agent.status == "lost")),
            agents_stuck=tuple(d.stuck),
            sim_time_s=now,
            state_msgs=self.state_msgs,
            bad_states=self.bad_states,
            docks=len(self.layout.docks),
            segments=len(self.layout.lanes.segments),
            resumed=self.resumed,
        )
