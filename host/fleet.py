"""The mission phase of the host: a thin async shell around the traffic core (DESIGN §3.4-3.8).

The traffic state (layout, occupancy table, dispatcher, validator) lives in
`traffic.controller.TrafficController`, a synchronous sans-I/O state machine. This module moves
messages between Zenoh and it:

    Zenoh threads ── state samples ─▶ ThreadInbox ─▶ core thread (one, "traffic-core"):
                                                  decode + check → StateArrived → handle()
                                                  every tick_s: AgentLost for dead tokens, Tick
    event loop (asyncio) ── calls (start, host/reservations query, summary) ─▶ same thread
                                                  outputs: persist (SQLite: snapshot + appended
                                                  history), then send plans (Bus.put, congestion
                                                  BLOCK: it may block, never on the loop), notes
                                                  → log, recorder, progress

Nothing that can take more than a few milliseconds runs on the event loop: decoding, the core,
SIPP re-plan cascades, persistence, recording and the validator all run on the core thread; the
`host/plan` queryable runs the single-agent planner in `asyncio.to_thread` on the immutable layout.

Mission clock: sim seconds since `epoch_ns`, scaled by `time_scale` (agents follow their plans on
the same clock). A state's own time (`AgentState.sim_time_s`) is what lateness is measured at.

Measured as it runs (`FleetMetrics`, for `corridor bench fleet`): the latency of every state from
its agent's `stamp_ns` to the moment the core has processed it, and the event loop's lag (how
late a 5 ms sleep wakes up).

Persistence (`state_dir`): the projection grid and exploration results once; then on every change
a snapshot of what changes (table + dispatcher without history: bounded by the fleet) and the
executed history appended to its own table (host.store), both before the plans of that change go
out. A host started on a state directory holding a mission resumes it.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from corridor.host.store import Store
from corridor.protocol.codec import decode, encode
from corridor.protocol.errors import ProtocolError
from corridor.protocol.keys import HOST_ID, KeyError_, Keys
from corridor.protocol.messages import (
    AgentState,
    FleetCommand,
    PlanCommand,
    PlanReply,
    PlanRequest,
    ReservationsReply,
    ReservationsRequest,
    StopCommand,
    TaskCancel,
    TaskEvent,
    TaskList,
    TaskReply,
    TaskSubmit,
)
from corridor.protocol.messages import TaskQuery as TaskQueryMessage
from corridor.protocol.sequence import ACCEPTED, SequenceGate
from corridor.protocol.transport import Bus, Inbox, Received, ThreadInbox
from corridor.traffic.admission import DropLedger, Limits, MapExtent, Report, check_pose, check_state
from corridor.traffic.agent_types import BUILTIN_TYPES, AgentSpec
from corridor.traffic.controller import Layout, TrafficController
from corridor.traffic.dispatcher import AgentStatus, Dispatch, MissionParams, late_on_arrival_s
from corridor.traffic.events import (
    AgentDisconnected,
    AgentDismissed,
    AgentJoined,
    AgentLost,
    AgentReconnected,
    AgentRetired,
    HistoryAppended,
    HistoryTrimmed,
    Input,
    MissionStarted,
    Note,
    Output,
    PlansWithheld,
    PlanToSend,
    PlanWithheld,
    ReservationsAnswer,
    ReservationsQuery,
    Resumed,
    RollingVerdict,
    StateArrived,
    StateChanged,
    TaskAnswer,
    TaskCancelled,
    TaskChanged,
    TaskQuery,
    TaskRows,
    TasksArchived,
    TaskSubmitted,
    Tick,
)
from corridor.traffic.fleet_types import TypedLayout, build_typed_layout, controller_layout
from corridor.traffic.map_error import MapQuality
from corridor.traffic.obstacle_margin import obstacle_margins
from corridor.traffic.occupancy import Reservation
from corridor.traffic.roadmap import PlanningError
from corridor.traffic.tasks import Task
from corridor.traffic.world import Workspace

__all__ = [
    "MAP_DOC",
    "MISSION_DOC",
    "FleetConfig",
    "FleetMetrics",
    "FleetPhase",
    "FleetSummary",
    "Layout",
    "SampleRing",
]

log = logging.getLogger(__name__)

MISSION_DOC = "mission"
MAP_DOC = "map"
BATCH_MAX = 65536  # states taken from the inbox a turn: all of them (each checked and counted)
STATES_PER_AGENT = 64  # states of one agent the inbox holds (its oldest go first: counted inbox_overflow)
LAG_PROBE_S = 0.005

SLOW_TURN_S = 0.25  # wall seconds: a core turn this long is logged (its plans' margin grows with it)


@dataclass(frozen=True, slots=True, kw_only=True)
class FleetConfig:
    missions_per_agent: int = 0
    time_scale: float = 10.0  # simulated seconds per wall second
    speed_mps: float = 1.0
    slack_s: float = 0.5  # late beyond it: re-planned; up to it: covered by the table's headway
    # the agent types the host knows (built-ins + --agent-types); an agent announcing none is `default_type`.
    # Their AN, lanes and docks come from each type's radius and sonar error model (traffic.fleet_types).
    agent_types: Mapping[str, AgentSpec] = field(default_factory=lambda: dict(BUILTIN_TYPES))
    default_type: str = "sim"
    segment_length_m: float = 1.0
    timeout_s: float = 300.0  # wall seconds for the whole mission phase
    tick_s: float = 0.2  # wall seconds between monitor ticks
    grace_s: float = 15.0  # wall seconds a disconnected agent's windows are held before it is a wreck
    delivery_s: float = 0.2  # wall seconds a new plan is given to reach its agent (start margin)
    plan_cost_s: float = 0.005  # wall seconds per agent planned in one go: the first turn's estimated turn-around
    link_s: float = 0.05  # wall seconds a plan from rest must have before its motion begins when sent
    docks_required: bool = True  # False: a fleet larger than the map's docks (waiting agents; benchmarks)
    until_stopped: bool = False  # keep serving after the missions are over, until stopped (benchmarks)
    seed: int = 0
    serve: bool = False  # issue 11: a task service that runs until stopped (missions_per_agent unused)
    assignment: str = "arrival"  # task assignment rule (traffic.controller): arrival | first-idle
    places: Mapping[str, tuple[float, float]] = field(default_factory=dict)  # named task stops (x, y m)
    keep_finished_tasks: int = 200  # finished tasks in the core's book (older: the store's archive)
    archive_keep: int = 5000  # finished tasks the store's archive keeps (older ones: only counted)
    capacity: int = 0  # serving: docks for this many robots (those that join later too); 0 = the fleet
    trd_weight: float | None = None  # eq (19)'s traffic-density term; None: 1.0 when serving, off in a batch
    layout_kind: str = "auto"  # lanes | grid | auto (traffic.fleet_types: grid for one-robot-wide aisles)


@dataclass(frozen=True, slots=True, kw_only=True)
class FleetSummary:
    missions: int
    missions_completed: int
    conflicts: int
    min_separation_margin_m: float
    replans: int
    agents_lost: tuple[str, ...]
    agents_stuck: tuple[str, ...]
    agents_unfinished: tuple[str, ...]
    sim_time_s: float
    state_msgs: int
    bad_states: int
    docks: int
    segments: int
    resumed: bool
    timed_out: bool
    core_error: str | None = None
    agent_types: dict[str, str] = field(default_factory=dict)  # agent id → type
    an_m2: dict[str, float] = field(default_factory=dict)  # per type
    an_shrink_m2: dict[str, dict[str, float]] = field(default_factory=dict)  # per type: sensing, map error
    an_parts: dict[str, int] = field(default_factory=dict)  # per type: connected parts of its AN (1: accessible)
    lane_width_m: float = 0.0
    min_obstacle_margin_m: dict[str, float] | None = None  # per type, vs the true map (simulation)
    serving: bool = False
    tasks: dict[str, int] = field(default_factory=dict)  # serving: tasks ever, by state
    plans_withheld: int = 0  # plans from rest not sent: they would have reached their robots late
    stopped_off_plan: int = 0  # agents that stopped off a plan they could not join, planned again from there
    start_margin_s: float = 0.0  # the start margin at the end (measured: turn-around, late starts)


class SampleRing:
    """The newest `capacity` samples of a measurement, in memory that does not grow: a float64 ring
    allocated and written through once at construction (a deque of floats of the same bound grows by
    32 bytes a sample until it is full: at 200 lag samples a second, 6 MB over a host's first 17
    minutes, which a soak reads as a leak). `count` is every sample ever added; `newest(n)` the
    last min(n, kept) in order. Appends come from one thread, reads from another: a lock."""

    __slots__ = ("_buffer", "_lock", "count")

    def __init__(self, capacity: int) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        self._buffer = np.full(capacity, np.nan)  # written: its pages are resident from the start
        self._lock = threading.Lock()
        self.count = 0

    def __len__(self) -> int:
        return min(self.count, len(self._buffer))

    def append(self, value: float) -> None:
        with self._lock:
            self._buffer[self.count % len(self._buffer)] = value
            self.count += 1

    def extend(self, values: Sequence[float]) -> None:
        for value in values:
            self.append(value)

    def newest(self, n: int) -> np.ndarray:
        """A copy of the last min(n, kept) samples, oldest first (an array: a list of 200,000
        Python floats is 6 MB more that the allocator keeps, and a soak's last sample saw it)."""
        with self._lock:
            n = min(max(n, 0), len(self))
            end = self.count % len(self._buffer)
            return self._buffer[np.arange(end - n, end) % len(self._buffer)]

    def __iter__(self) -> Iterator[float]:
        return iter(self.newest(len(self)).tolist())


@dataclass(slots=True)
class FleetMetrics:
    """What the shell measures while it runs (bounded: the newest samples only, in fixed memory)."""

    state_latency_ms: SampleRing = field(default_factory=lambda: SampleRing(200_000))
    loop_lag_ms: SampleRing = field(default_factory=lambda: SampleRing(200_000))
    states_processed: int = 0  # = samples ever appended to state_latency_ms
    states_superseded: int = 0  # checked states the core did not get: a newer one of the agent came in the same turn
    lag_samples: int = 0  # = samples ever appended to loop_lag_ms
    batches: int = 0
    inbox_dropped: int = 0


@dataclass(slots=True)
class _Admitted:
    """What admission remembers of one agent's reports: the life they come from and the last one."""

    incarnation: int = -1
    previous: Report | None = None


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
        inboxes: list[Inbox[Received] | ThreadInbox[Received]] | None = None,
        extent: MapExtent | None = None,
        gate: SequenceGate | None = None,
    ) -> None:
        self.bus = bus
        self.keys = keys
        self.config = config
        self.recorder = recorder
        self.store = store
        self.is_alive = is_alive  # liveliness, kept current by the host service (read on the core thread)
        self.next_seq = next_seq
        self.on_progress = on_progress
        self.layout: Layout | None = None
        self.typed: TypedLayout | None = None
        self.type_of: dict[str, str] = {}
        self.truth: Workspace | None = None
        self.core: TrafficController | None = None
        self.epoch_ns = 0
        self.bad_states = 0
        self.resumed = False
        self.metrics = FleetMetrics()
        self._lost_sent: set[str] = set()
        self._disconnected: dict[str, float] = {}  # agent → monotonic time its token went
        self.disconnections = 0
        self.states: ThreadInbox[Received] = ThreadInbox(maxsize=1)  # replaced in prepare()
        self._calls: queue.SimpleQueue[tuple[Callable[..., Any], tuple[Any, ...], concurrent.futures.Future[Any]]] = (
            queue.SimpleQueue()
        )
        self._running = threading.Event()
        self._core_stop = threading.Event()
        self._on_finished: Callable[[], object] | None = None
        self._core_thread: threading.Thread | None = None
        self.core_error: str | None = None
        self.incarnation = incarnation  # the host's, on every message it sends
        self.drops = drops if drops is not None else DropLedger()
        self._inboxes = inboxes if inboxes is not None else []
        self.extent = extent
        self.limits = Limits(max_speed_mps=max(5.0, 3.0 * config.speed_mps))
        # one gate per agent for scans and states alike (one seq counter per agent life): the life
        # learnt during exploration is the one states must come from
        self.state_gate = gate if gate is not None else SequenceGate()
        self._admitted: dict[str, _Admitted] = {}
        self._refused_joins: set[str] = set()  # agents refused when they tried to join (told to stop)
        self._turnaround_s = 0.0  # the core thread's longest turn since the last tick (mission s)
        self._sent_plans: dict[str, str] = {}  # agent → the last plan sent to it
        self.on_retired: Callable[[str], None] | None = None  # the service marks them as leaving
        self.on_resumed: Callable[[], None] | None = None  # the service declares its token then
        self._poses: dict[str, tuple[float, float]] = {}  # last reported position before the run
        self.resume_wait_s = 5.0  # wall seconds a restarted host waits for the agents' first reports

    def _drop(self, reason: str, agent_id: str) -> bool:
        """Count a drop; True when it is worth a log line (see DropLedger.count)."""
        self.bad_states += 1
        return self.drops.count(reason, agent_id)

    # -- clock ---------------------------------------------------------------------------------
    def now_s(self) -> float:
        return (time.time_ns() - self.epoch_ns) * 1e-9 * self.config.time_scale

    # -- preparation -----------------------------------------------------------------------------
    async def prepare(
        self,
        grid: np.ndarray[Any, Any],
        *,
        resolution_m: float,
        agent_ids: list[str],
        type_of: Mapping[str, str] | None = None,
        quality: MapQuality | None = None,
        truth: Workspace | None = None,
    ) -> None:
        """The layout of the fleet's types on the explored map (`quality`: the PF map's own error);
        `truth` (simulation) lets the summary check every reported pose against the real obstacles.
        Raises ValueError on an agent of an unknown type or a map without room for the fleet."""
        started = time.monotonic()
        c = self.config
        self.type_of = {a: (type_of or {}).get(a) or c.default_type for a in agent_ids}
        unknown = sorted({t for t in self.type_of.values() if t not in c.agent_types})
        if unknown:
            raise ValueError(f"agent type(s) {', '.join(unknown)} unknown to the host (known: {sorted(c.agent_types)})")
        specs = [c.agent_types[name] for name in sorted(set(self.type_of.values()))]
        self.truth = truth
        self.typed = await asyncio.to_thread(
            build_typed_layout, grid, resolution_m=resolution_m, specs=specs,
            n_agents=max(len(agent_ids), c.capacity), layout_kind=c.layout_kind,
            segment_length_m=c.segment_length_m, quality=quality, docks_required=c.docks_required,
        )  # fmt: skip
        self.layout = controller_layout(self.typed)
        layout = self.layout
        log.info(
            "layout: %d roadmap edges, %d segments, %d docks in %.2f s",
            layout.planner.safe_roadmap.number_of_edges(), len(layout.lanes.segments), len(layout.docks),
            time.monotonic() - started,
        )  # fmt: skip
        params = MissionParams(
            missions_per_agent=0 if c.serve else c.missions_per_agent, speed_mps=c.speed_mps, slack_s=c.slack_s,
            seed=c.seed, trd_weight=(1.0 if c.serve else 0.0) if c.trd_weight is None else c.trd_weight,
            start_margin_s=max(1.0, c.delivery_s * c.time_scale),
        )  # fmt: skip
        radii = {a: c.agent_types[t].radius_m for a, t in self.type_of.items()}
        self.core = TrafficController(
            layout=layout, agent_ids=agent_ids, params=params, robot_radius_m=max(radii.values()),
            expire_after_s=max(30.0, 4 * c.slack_s), radii_m=radii, type_of=self.type_of, places=c.places,
            assignment=c.assignment, keep_finished_tasks=c.keep_finished_tasks,
        )  # fmt: skip
        for name, an in self.typed.areas.items():
            access = self.typed.accessibility[name]
            log.info(
                "agent type %s: AN %.1f m² in %d part(s), %d narrow gap(s), e(x) up to %.3f m", name, an.area_m2,
                len(access.components), len(access.narrow_gaps), an.max_error_m,
            )  # fmt: skip
        # subscribe now: once the host says "executing", states must reach it
        # fair: one agent's flood evicts only its own states; fresh: a turn takes every state queued
        # and hands the core each agent's newest (`_work`; measured, 300 agents at 10 Hz: with 1,024
        # a sender, 2,048 a turn, the core worked on reports 30 s old and lost 77 s of a track at once)
        self.states = self.bus.subscribe_thread(self.keys.all_states, maxsize=65536, per_sender=STATES_PER_AGENT)
        self._inboxes.append(self.states)
        self._core_thread = threading.Thread(target=self._core_loop, name="traffic-core", daemon=True)
        self._core_thread.start()
        self.bus.serve(self.keys.host_plan, self._answer_plan)
        self.bus.serve(self.keys.host_reservations, self._answer_reservations)
        if self.recorder is not None:
            await self._on_core(self.recorder.log_layout, layout)
            if len(self.typed.areas) > 1:  # world/an/<type> of every type (the shared one is logged above)
                await self._on_core(self.recorder.log_type_areas, self.typed.areas)

    def restore(self, document: Mapping[str, Any]) -> None:
        assert self.core is not None
        history = self.store.load_history() if self.store is not None else []
        self.core.restore(dict(document), history)
        # issue 10: the saved reservations must name segments of the layout rebuilt from the saved
        # map (a state directory from another map, or edited, would reserve segments that do not exist)
        assert self.layout is not None
        unknown = sorted({str(r.segment_id) for r in self.core.dispatcher.table.reservations()}
                         - {str(s) for s in self.layout.lanes.segments})  # fmt: skip
        if unknown:
            raise RuntimeError(
                f"the saved mission does not fit its layout: {len(unknown)} reserved segment(s) do not exist "
                f"(e.g. {unknown[0]!r}); move the state directory away to start a new run"
            )
        self.epoch_ns = int(document["epoch_ns"])
        self.resumed = True
        log.info(
            "resumed the mission at %.1f s sim with %d reservations",
            self.now_s(),
            len(self.core.dispatcher.table.reservations()),
        )

    # -- queryables -----------------------------------------------------------------------------
    async def _answer_plan(self, payload: bytes | None) -> bytes:
        assert self.layout is not None and self.typed is not None
        request = decode(payload or b"", expect=PlanRequest)
        base: dict[str, Any] = dict(
            agent_id=HOST_ID, seq=self.next_seq(), stamp_ns=time.time_ns(), incarnation=self.incarnation
        )
        type_name = request.agent_type or self.config.default_type
        planner = self.typed.planners.get(type_name)
        if planner is None:  # per type (issue 14): each type plans on its own AN
            known = ", ".join(sorted(self.typed.planners))
            reply = PlanReply(**base, error=f"unknown agent type {type_name!r} (this fleet: {known})", nodes=0,
                              length_m=0.0, execution_time_s=0.0, complexity=0.0, xs_m=(), ys_m=())  # fmt: skip
            return encode(reply)
        try:
            planned = await asyncio.to_thread(
                planner.plan,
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
        assert self.core is not None
        request = decode(payload or b"", expect=ReservationsRequest)
        query = ReservationsQuery(t_from_s=request.t_from_s, agent_id=request.filter_agent_id or None)
        outputs: list[Output] = await self._on_core(self.core.handle, query)
        answer = next(o for o in outputs if isinstance(o, ReservationsAnswer))
        rows = answer.rows
        reply = ReservationsReply(
            agent_id=HOST_ID, seq=self.next_seq(), stamp_ns=time.time_ns(), incarnation=self.incarnation,
            version=answer.version,
            segment_ids=tuple(str(r.segment_id) for r in rows), agent_ids=tuple(r.agent_id for r in rows),
            plan_ids=tuple(r.plan_id for r in rows), t_in_s=tuple(r.t_in_s for r in rows),
            t_out_s=tuple(r.t_out_s for r in rows),
        )  # fmt: skip
        return encode(reply)

    # -- the core thread -------------------------------------------------------------------------
    def _decode_state(self, received: Received, now_s: float) -> tuple[Input, int] | None:
        """The checked input of a state sample and its agent's publish time (`stamp_ns`)."""
        assert self.core is not None
        try:
            sender = self.keys.agent_id_of(received.key)
        except KeyError_ as error:
            if self._drop("malformed_state", "?"):
                log.warning("dropped a state on %s: %s", received.key, error)
            return None
        try:
            state = decode(received.payload, expect=AgentState)
        except ProtocolError as error:
            if self._drop("malformed_state", sender):
                log.warning("dropped a bad state on %s: %s", received.key, error)
            return None
        if state.agent_id != sender:
            if self._drop("spoofed_state", sender):
                log.warning("dropped a state from key %s claiming agent %s", received.key, state.agent_id)
            return None
        if sender not in self.core.dispatcher.agents:
            return self._decode_join(state, sender, received, now_s)
        if state.mode == "idle" and not state.plan_id and state.sim_time_s == 0.0:
            return None  # an agent without a plan yet says where it is (a join beacon): nothing to do
        admitted = self._admitted.setdefault(sender, _Admitted())
        # meaning first (map, clock, limits), then the sequence gate: a state refused for what it
        # says never makes the gate adopt its incarnation or seq
        if self.extent is not None:
            previous = admitted.previous if state.incarnation == admitted.incarnation else None
            reason = check_state(
                self.extent, self.limits, now_s=now_s, t_s=state.sim_time_s, x_m=state.x_m, y_m=state.y_m,
                speed_mps=state.speed_mps, previous=previous,
            )  # fmt: skip
            if reason is not None:
                if self._drop(reason, sender):
                    log.warning("dropped a state from %s: %s (t %.1f, at %.1f, %.1f)", sender, reason,
                                state.sim_time_s, state.x_m, state.y_m)  # fmt: skip
                return None
        if not self._passes_gate(state, sender, received):
            return None
        admitted.incarnation = state.incarnation
        admitted.previous = Report(t_s=state.sim_time_s, x_m=state.x_m, y_m=state.y_m)
        if self.recorder is not None:
            self.recorder.log_agent_state(state)
        arrived = StateArrived(
            agent_id=sender, t_s=state.sim_time_s, now_s=now_s, x_m=state.x_m, y_m=state.y_m, mode=state.mode,
            plan_id=state.plan_id,
        )  # fmt: skip
        return arrived, state.stamp_ns

    def _passes_gate(self, state: AgentState, sender: str, received: Received) -> bool:
        """The sequence gate (one life, seq newer); a refused state is counted and logged."""
        verdict = self.state_gate.admit(sender, state.incarnation, state.seq, received.received_ns)
        if verdict != ACCEPTED:
            if self._drop(f"{verdict}_state", sender):
                log.warning("dropped a state from %s: %s (seq %d)", sender, verdict, state.seq)
            return False
        return True

    def _decode_join(
        self, state: AgentState, sender: str, received: Received, now_s: float
    ) -> tuple[Input, int] | None:
        """A state from an agent the core does not know: in a running service, a robot that joins
        (issue 11); its pose must be on the map (the core checks it against the AN)."""
        assert self.core is not None
        if not (self.core.serving and self._running.is_set()) or sender in self._refused_joins:
            if self._drop("unknown_agent_state", sender):
                log.warning("dropped a state from %s, not in the fleet", sender)
            return None
        reason = check_pose(self.extent, state.x_m, state.y_m) if self.extent is not None else None
        if reason is not None:
            if self._drop(reason, sender):
                log.warning("dropped a state from %s joining at (%.1f, %.1f): %s", sender, state.x_m, state.y_m, reason)
            return None
        if not self._passes_gate(state, sender, received):
            return None
        joined = AgentJoined(
            agent_id=sender, x_m=state.x_m, y_m=state.y_m, agent_type=state.agent_type or self.config.default_type,
            now_s=now_s,
        )  # fmt: skip
        return joined, state.stamp_ns

    def _handle_now(self, event: Input) -> list[Output]:
        """One input from a query (task interface), handled and applied (persisted first) on the core thread."""
        assert self.core is not None
        outputs = self.core.handle(event)
        self._apply(outputs)
        return outputs

    def _run_calls(self) -> None:
        """The calls queued from the event loop, in order. Consecutive task-interface inputs
        (`_handle_now`) are handled one by one and applied together, a group commit: one snapshot
        written for the lot before any of them is answered. A snapshot a submission made the core
        write whole (its book, its table) for 25 submissions a second left no time for the fleet."""
        group: list[tuple[concurrent.futures.Future[Any], list[Output]]] = []

        def commit() -> None:
            if not group:
                return
            try:
                self._apply([o for _, outputs in group for o in outputs])
            except BaseException as error:  # each caller hears that its input was not applied
                for future, _ in group:
                    future.set_exception(error)
            else:
                for future, outputs in group:
                    future.set_result(outputs)
            group.clear()

        while True:
            try:
                function, args, future = self._calls.get_nowait()
            except queue.Empty:
                break
            if not future.set_running_or_notify_cancel():
                continue
            if function == self._handle_now and self.core is not None:
                try:
                    group.append((future, self.core.handle(args[0])))
                except BaseException as error:
                    future.set_exception(error)
                continue
            commit()  # what came before is applied before anything else runs
            try:
                future.set_result(function(*args))
            except BaseException as error:  # handed to the awaiting coroutine
                future.set_exception(error)
        commit()

    # -- the task interface (issue 11) -------------------------------------------------------------
    def _reply_base(self) -> dict[str, Any]:
        return dict(agent_id=HOST_ID, seq=self.next_seq(), stamp_ns=time.time_ns(), incarnation=self.incarnation)

    async def _answer_submit(self, payload: bytes | None) -> bytes:
        try:
            request = decode(payload or b"", expect=TaskSubmit)
        except ProtocolError as error:
            return encode(TaskReply(**self._reply_base(), task_id="", error=f"bad request: {error}"[:1000]))
        event = TaskSubmitted(
            stops=request.stops, now_s=self.now_s(), assign_to=request.assign_to, agent_type=request.agent_type,
            priority=request.priority, earliest_start_s=request.earliest_start_s,
            request_key=f"{request.agent_id}/{request.request_id}" if request.request_id else "",
        )  # fmt: skip
        outputs: list[Output] = await self._on_core(self._handle_now, event)
        answer = next(o for o in outputs if isinstance(o, TaskAnswer))
        if answer.error:
            log.warning("task refused (from %s: %s): %s", request.agent_id, ",".join(request.stops), answer.error)
        return encode(TaskReply(**self._reply_base(), task_id=answer.task_id, error=answer.error[:1000]))

    async def _answer_cancel(self, payload: bytes | None) -> bytes:
        return await self._answer_command(
            payload, TaskCancel, lambda r: TaskCancelled(task_id=r.task_id, now_s=self.now_s()), lambda r: r.task_id
        )

    async def _answer_fleet(self, payload: bytes | None) -> bytes:
        return await self._answer_command(
            payload, FleetCommand, lambda r: AgentDismissed(agent_id=r.target, now_s=self.now_s()), lambda r: ""
        )

    async def _answer_command(
        self, payload: bytes | None, expect: type[Any], to_input: Callable[[Any], Input], task_id: Callable[[Any], str]
    ) -> bytes:
        """A cancel or fleet command: decoded (a bad one is refused with why), handled and applied
        on the core thread, answered with the core's TaskAnswer."""
        try:
            request = decode(payload or b"", expect=expect)
        except ProtocolError as error:
            return encode(TaskReply(**self._reply_base(), task_id="", error=f"bad request: {error}"[:1000]))
        outputs: list[Output] = await self._on_core(self._handle_now, to_input(request))
        answer = next(o for o in outputs if isinstance(o, TaskAnswer))
        return encode(TaskReply(**self._reply_base(), task_id=task_id(request), error=answer.error[:1000]))

    async def _answer_tasks(self, payload: bytes | None) -> bytes:
        assert self.core is not None
        try:
            request = decode(payload or b"", expect=TaskQueryMessage)
        except ProtocolError as error:
            return encode(_task_list(self._reply_base(), (), {}, f"bad request: {error}"))
        query = TaskQuery(task_id=request.task_id, state=request.state, agent=request.assigned, limit=request.limit)
        outputs: list[Output] = await self._on_core(self.core.handle, query)
        rows = next(o for o in outputs if isinstance(o, TaskRows))
        tasks, error = rows.tasks, rows.error
        if error and request.task_id and self.store is not None:  # finished long ago: in the archive
            found = await self._on_core(self.store.archived_task, request.task_id)
            if found is not None:
                tasks, error = (Task.from_doc(found),), ""
        return encode(_task_list(self._reply_base(), tasks, rows.counts, error))

    def _task_event(self, changed: TaskChanged) -> None:
        task = changed.task
        log.info("task %s %s%s%s", task.task_id, task.state, f" by {task.agent}" if task.agent else "",
                 f": {task.why}" if task.why else "")  # fmt: skip
        event = TaskEvent(
            **self._reply_base(), task_id=task.task_id, state=str(task.state), assigned=task.agent,
            stop_index=task.stop_index, stops_total=len(task.stops), why=task.why[:1000],
            sim_time_s=min(max(changed.t_s, 0.0), 1e7),
        )  # fmt: skip
        self.bus.put(self.keys.task_events, encode(event))
        if self.recorder is not None and task.state in ("done", "failed", "cancelled"):
            self.recorder.log_event(f"task {task.task_id} {task.state} {task.why}".strip(), level="INFO",
                                    sim_time_s=changed.t_s)  # fmt: skip

    def _retire(self, retired: AgentRetired) -> None:
        if retired.reason.startswith("refused"):
            self._refused_joins.add(retired.agent_id)
        elif self.on_retired is not None:
            self.on_retired(retired.agent_id)
        stop = StopCommand(**{**self._reply_base(), "agent_id": retired.agent_id}, reason=retired.reason[:256])
        self.bus.put(self.keys.agent_cmd(retired.agent_id), encode(stop))

    def _work(self, batch: list[Received], tick: bool, extra: Input | None = None) -> bool:
        """One turn of the core thread: the states, then (when due) liveliness and a tick, then
        the outputs. Returns whether the mission is finished."""
        core = self.core
        assert core is not None
        began_s = self.now_s()
        outputs: list[Output] = []
        if extra is not None:
            outputs += core.handle(extra)
        stamps: list[int] = []
        inputs: list[Input | None] = []
        newest: dict[str, int] = {}  # agent → index in `inputs` of its newest state
        for received in batch:  # every state is checked (and a bad one counted) ...
            decoded = self._decode_state(received, self.now_s())
            if decoded is None:
                continue
            event = decoded[0]
            if isinstance(event, StateArrived):
                if event.agent_id in newest:
                    inputs[newest[event.agent_id]] = None
                    self.metrics.states_superseded += 1
                newest[event.agent_id] = len(inputs)
            inputs.append(event)
            stamps.append(decoded[1])
        for kept in inputs:  # ... the core gets each agent's newest: a turn's work is bounded by the fleet
            if kept is not None:
                outputs += core.handle(kept)
        if tick:
            now = self.now_s()
            outputs += self._presence(now)
            outputs += core.handle(Tick(now_s=now, turnaround_s=self._turnaround_s))
            self._turnaround_s = 0.0
        self._apply(outputs)
        turn_s = self.now_s() - began_s
        self._turnaround_s = max(self._turnaround_s, turn_s)
        if turn_s > SLOW_TURN_S * self.config.time_scale:
            plans = sum(1 for o in outputs if isinstance(o, PlanToSend))
            log.info("slow core turn: %.0f ms (%d states, %d plans, tick %s): new plans start later",
                     turn_s / self.config.time_scale * 1e3, len(batch), plans, tick)  # fmt: skip
        if tick:  # after the plans are out: the validator is the core's longest computation
            self._apply(core.handle(RollingVerdict(now_s=self.now_s())))
        done_ns = time.time_ns()
        self.metrics.state_latency_ms.extend([(done_ns - stamp) * 1e-6 for stamp in stamps])
        self.metrics.states_processed += len(stamps)
        self.metrics.batches += 1
        if tick and self.recorder is not None and self.layout is not None:
            self.recorder.log_occupancy(self.layout.lanes, core.dispatcher.table, now_s=self.now_s())
        return core.finished

    def _presence(self, now_s: float) -> list[Output]:
        """Presence with a grace period: a lost token first means *disconnected* (its windows stay
        held: it may still be driving); back within `grace_s` it simply goes on (late: re-planned
        from where it is, by the lateness monitor); only past the grace period is it lost, a wreck."""
        assert self.core is not None
        outputs: list[Output] = []
        wall = time.monotonic()
        for agent_id, agent in self.core.dispatcher.agents.items():
            if agent_id in self._lost_sent or agent.status == AgentStatus.DONE:
                continue
            if self.is_alive(agent_id):
                since = self._disconnected.pop(agent_id, None)
                if since is not None:
                    self._note(Note(text=f"{agent_id} is back after {wall - since:.1f} s: it goes on", t_s=now_s,
                                    level="WARN", progress=True))  # fmt: skip
                    outputs += self.core.handle(AgentReconnected(agent_id=agent_id, now_s=now_s))
                continue
            if agent_id not in self._disconnected:
                self._disconnected[agent_id] = wall
                self.disconnections += 1
                self._note(Note(text=f"{agent_id} disconnected: its windows are held for {self.config.grace_s:.0f} s",
                                t_s=now_s, level="WARN", progress=True))  # fmt: skip
                outputs += self.core.handle(AgentDisconnected(agent_id=agent_id, now_s=now_s))
            elif wall - self._disconnected[agent_id] >= self.config.grace_s:
                del self._disconnected[agent_id]
                self._lost_sent.add(agent_id)
                outputs += self.core.handle(AgentLost(agent_id=agent_id, now_s=now_s))
        return outputs

    def _apply(self, outputs: list[Output]) -> None:
        """Persist first (so no reservation is only in memory), then send, then tell."""
        assert self.core is not None
        history: list[Reservation] = []
        changed = False
        archived: list[Task] = []
        for output in outputs:
            if isinstance(output, HistoryAppended):
                history.extend(output.rows)
            elif isinstance(output, StateChanged):
                changed = True
            elif isinstance(output, TasksArchived):
                archived.extend(output.tasks)
        if self.store is not None and archived:  # before the snapshot that no longer holds them
            self.store.archive_tasks([t.to_doc() for t in archived])
            self.store.trim(archive_keep=self.config.archive_keep)
        trimmed = [o.before_s for o in outputs if isinstance(o, HistoryTrimmed)]
        if self.store is not None and trimmed:
            self.store.trim(history_before_s=max(trimmed))
        if self.store is not None and (changed or history):
            document = {"epoch_ns": self.epoch_ns, **self.core.export()} if changed else None
            self.store.save_mission(MISSION_DOC, document, history)
        withheld: list[PlanWithheld] = []
        for output in outputs:
            if isinstance(output, PlanToSend):
                late_s = 0.0 if output.as_is else self._late_on_arrival_s(output.dispatch)
                if late_s > 0.0:
                    withheld.append(PlanWithheld(agent_id=output.dispatch.agent_id, plan_id=output.dispatch.plan_id,
                                                 late_s=late_s, now_s=self.now_s()))  # fmt: skip
                    continue
                self._send(output.dispatch)
            elif isinstance(output, Note):
                self._note(output)
            elif isinstance(output, TaskChanged):
                self._task_event(output)
            elif isinstance(output, AgentRetired):
                self._retire(output)
        if withheld:  # the core re-plans each as a late agent that has not left, all at once
            self._apply(self.core.handle(PlansWithheld(plans=tuple(withheld))))

    def _late_on_arrival_s(self, d: Dispatch) -> float:
        """How late a plan from rest would reach its agent if sent now (≤ 0: in time): its motion
        must not have begun when it arrives, `link_s` (wall) from now. A turn that took longer than
        the start margin (a burst of plans, a busy machine at 20x) would make that robot late from
        its first metre, where the table no longer covers it: such a plan is not sent."""
        if self._sent_plans.get(d.agent_id) == d.plan_id:
            return 0.0  # a plan sent before (sent again: the agent may be on it)
        return late_on_arrival_s(d, self.now_s() + self.config.link_s * self.config.time_scale)

    def _send(self, d: Dispatch) -> None:
        command = PlanCommand(
            agent_id=d.agent_id, seq=self.next_seq(), stamp_ns=time.time_ns(), incarnation=self.incarnation,
            plan_id=d.plan_id,
            mission_index=d.mission_index, epoch_ns=self.epoch_ns, time_scale=self.config.time_scale,
            times_s=tuple(float(t) for t in d.times_s),
            xs_m=tuple(float(v) for v in d.points_m[:, 0]), ys_m=tuple(float(v) for v in d.points_m[:, 1]),
            segment_ids=tuple(str(w[0]) for w in d.windows), t_in_s=tuple(float(w[1]) for w in d.windows),
            t_out_s=tuple(float(w[2]) for w in d.windows),
        )  # fmt: skip
        self.bus.put(self.keys.agent_cmd(d.agent_id), encode(command))  # congestion BLOCK: core thread only
        self._sent_plans[d.agent_id] = d.plan_id
        if self.recorder is not None and self.core is not None and self.layout is not None:
            self.recorder.log_dispatch(d, now_s=self.now_s())
            self.recorder.log_reservations(
                self.layout.lanes,
                self.core.dispatcher.table,
                d.agent_id,
                horizon_s=float(d.times_s[-1]) + 10.0,
                now_s=self.now_s(),
            )

    def _note(self, note: Note) -> None:
        level = {"INFO": logging.INFO, "WARN": logging.WARNING, "ERROR": logging.ERROR}[note.level]
        log.log(level, "%s", note.text)
        if note.progress and self.on_progress is not None:
            self.on_progress(f"[sim {max(note.t_s, 0.0):7.1f} s] {note.text}")
        if self.recorder is not None and note.level != "INFO":
            self.recorder.log_event(note.text, level=note.level, sim_time_s=note.t_s)

    # -- the loop --------------------------------------------------------------------------------
    async def _probe_lag(self, stop: asyncio.Event) -> None:
        lag = self.metrics.loop_lag_ms
        while not stop.is_set():
            before = time.perf_counter()
            await asyncio.sleep(LAG_PROBE_S)
            lag.append(max((time.perf_counter() - before - LAG_PROBE_S) * 1e3, 0.0))
            self.metrics.lag_samples += 1

    async def run(self, positions: Mapping[str, tuple[float, float]], stop: asyncio.Event) -> FleetSummary:
        core, layout = self.core, self.layout
        assert core is not None and layout is not None
        probe_stop = asyncio.Event()
        probe = asyncio.create_task(self._probe_lag(probe_stop))
        if self.resumed:
            # issue 10: the agents hold position while no host is alive (this host's token is not
            # declared yet); each is held where its first report says it stands and all are planned
            # again against each other, and only then does the token go up and they move
            moving = {d.agent_id for d in core.current_plans()}
            deadline = time.monotonic() + self.resume_wait_s
            while not moving <= set(self._poses) and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            positions = {a: xy for a, xy in self._poses.items() if a in moving}
            missing = sorted(moving - set(positions))
            if missing:
                log.warning("resumed without a report from %s: their plans are sent again as they were",
                            ", ".join(missing))  # fmt: skip
            await self._on_core(self._work, [], False, Resumed(positions=positions, now_s=self.now_s()))
            await self._on_core(self._apply, [PlanToSend(dispatch=d, as_is=True) for d in core.current_plans()
                                              if d.agent_id in missing])  # fmt: skip
            if self.on_resumed is not None:
                self.on_resumed()
        else:
            self.epoch_ns = time.time_ns()
            # the first turn plans every agent at once, before any turn-around was measured (a
            # restarted host has its own, in the snapshot): its plans start later by an estimate
            first_turn_s = len(core.dispatcher.agents) * self.config.plan_cost_s * self.config.time_scale
            await self._on_core(core.handle, Tick(now_s=self.now_s(), turnaround_s=first_turn_s))
            await self._on_core(self._work, [], False, MissionStarted(positions=dict(positions), now_s=self.now_s()))
        if self.config.serve:  # the task interface, once the mission clock runs
            self.bus.serve(self.keys.task_submit, self._answer_submit)
            self.bus.serve(self.keys.task_cancel, self._answer_cancel)
            self.bus.serve(self.keys.task_query, self._answer_tasks)
            self.bus.serve(self.keys.fleet_command, self._answer_fleet)
        if self.on_progress is not None:
            what = "serving tasks" if self.config.serve else f"{self.config.missions_per_agent} mission(s) each"
            self.on_progress(
                f"[sim {max(self.now_s(), 0.0):7.1f} s] {what}: {len(core.dispatcher.agents)} agents, "
                f"{len(layout.lanes.segments)} segments, {len(layout.docks)} docks"
            )
        loop = asyncio.get_running_loop()
        finished = asyncio.Event()
        self._on_finished = lambda: loop.call_soon_threadsafe(finished.set)
        self._running.set()
        self.states.wake()
        timed_out = False
        try:
            waiters = [asyncio.create_task(finished.wait()), asyncio.create_task(stop.wait())]
            timeout = None if self.config.serve else self.config.timeout_s  # a service runs until stopped
            done, _ = await asyncio.wait(waiters, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            for waiter in waiters:
                waiter.cancel()
            if not done:
                log.error("mission phase timed out after %.0f s", self.config.timeout_s)
                timed_out = True
        finally:
            self._running.clear()
            probe_stop.set()
            await probe
        self.metrics.inbox_dropped = self.states.dropped
        summary: FleetSummary = await self._on_core(self._summary, timed_out)
        return summary

    # -- the core thread's loop ---------------------------------------------------------------
    def _core_loop(self) -> None:
        """The one thread that touches the core: calls from the event loop, and while the mission
        runs, batches of states from the thread inbox and a tick every `tick_s`."""
        next_tick = time.monotonic()
        said_finished = False
        while not self._core_stop.is_set():
            running = self._running.is_set()
            wait = max(next_tick - time.monotonic(), 0.0) if running else 0.5
            try:
                batch = self.states.get_batch(max_items=BATCH_MAX, timeout_s=wait)
            except Exception as error:  # the thread must not die silently: the run fails and says why
                self._core_failed(error, "the traffic core's inbox failed")
                batch = []
                time.sleep(0.5)  # no hot loop if it fails again; the calls below are still served
            self._run_calls()
            if not self._running.is_set():
                for received in batch:  # before the mission runs (or after it): checked and counted only
                    decoded = self._decode_state(received, self.now_s())
                    if decoded is not None and isinstance(decoded[0], StateArrived):
                        self._poses[decoded[0].agent_id] = (decoded[0].x_m, decoded[0].y_m)
                continue
            tick = time.monotonic() >= next_tick
            if tick:
                next_tick = time.monotonic() + self.config.tick_s
            try:
                ended = self._work(batch, tick)
            except Exception as error:  # the run fails and says why; the thread keeps serving calls
                self._core_failed(error, "the traffic core failed")
                continue
            if ended and not said_finished and not self.config.until_stopped and self._on_finished is not None:
                said_finished = True
                self._on_finished()

    def _core_failed(self, error: Exception, what: str) -> None:
        log.exception("%s", what)
        self.core_error = f"traffic core failed: {type(error).__name__}: {error}"
        self._running.clear()
        if self._on_finished is not None:
            self._on_finished()

    async def _on_core(self, function: Callable[..., Any], *args: Any) -> Any:
        """Run `function(*args)` on the core thread and await its result."""
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        self._calls.put((function, args, future))
        self.states.wake()
        return await asyncio.wrap_future(future)

    def _summary(self, timed_out: bool) -> FleetSummary:
        assert self.core is not None
        now = self.now_s()
        if self.store is not None:
            self.store.save_mission(MISSION_DOC, {"epoch_ns": self.epoch_ns, **self.core.export()}, [])
        s = self.core.summary(now)
        for conflict in s.first_conflicts:
            log.error("validator: %s", conflict)
        margins = None
        for agent_id, type_name in self.core.type_of.items():  # agents that joined the running service
            if agent_id not in self.type_of:
                self.type_of[agent_id] = type_name if type_name in self.config.agent_types else self.config.default_type
        if self.truth is not None and self.typed is not None:  # every reported pose vs the real obstacles
            reported = {a: np.column_stack([t.x_m, t.y_m]) for a, t in self.core.reported.items() if t.t_s}
            radii = {a: self.typed.specs[t].radius_m for a, t in self.type_of.items()}
            report = obstacle_margins(self.truth, reported, radius_of=radii, type_of=self.type_of)
            margins = report.per_type_m
            for agent in report.violations():
                log.error(
                    "%s (%s) came %.3f m into a true obstacle at (%.2f, %.2f)", agent.agent_id, agent.type_name,
                    -agent.margin_m, *agent.location_m,
                )  # fmt: skip
        return FleetSummary(
            missions=s.missions, missions_completed=s.missions_completed, conflicts=s.conflicts,
            min_separation_margin_m=s.min_separation_margin_m, replans=s.replans, agents_lost=s.agents_lost,
            agents_stuck=s.agents_stuck, agents_unfinished=s.agents_unfinished, sim_time_s=now,
            state_msgs=s.state_msgs, bad_states=self.bad_states, docks=s.docks, segments=s.segments,
            resumed=self.resumed, timed_out=timed_out, core_error=self.core_error, agent_types=dict(self.type_of),
            an_m2={} if self.typed is None else {n: round(an.area_m2, 2) for n, an in self.typed.areas.items()},
            an_shrink_m2={} if self.typed is None else {
                n: {"sensing": round(r.shrink_sensing_m2, 2), "map_error": round(r.shrink_map_m2, 2)}
                for n, r in self.typed.shrink.items()
            },
            an_parts={} if self.typed is None else {n: len(a.components) for n, a in self.typed.accessibility.items()},
            lane_width_m=self.layout.lanes.lane_width_m if self.layout is not None else 0.0,
            min_obstacle_margin_m=margins, serving=self.config.serve, tasks=dict(s.tasks),
            plans_withheld=self.core.withheld if self.core is not None else 0,
            stopped_off_plan=self.core.stopped_off if self.core is not None else 0,
            start_margin_s=round(self.core.dispatcher.start_margin_s, 3) if self.core is not None else 0.0,
        )  # fmt: skip

    def close(self) -> None:
        """End the core thread (after the summary), then let go of the owner's callbacks: they are
        bound methods of the host service, which holds this phase, a cycle that kept the core, its
        layout and its table alive until a full garbage collection (`bench lifelong --compare` runs
        one host after another in one process)."""
        self._core_stop.set()
        self.states.wake()
        if self._core_thread is not None:
            self._core_thread.join(timeout=10.0)
            if self._core_thread.is_alive():  # still in a turn: it may call them yet (and holds this phase)
                log.warning("the traffic core thread did not end within 10 s")
                return
        self.is_alive = self.next_seq = _phase_over
        self.on_retired = self.on_resumed = None


def _phase_over(*_: object) -> Any:
    """What a closed phase calls instead of its owner's callbacks (a query answered late fails)."""
    raise RuntimeError("the mission phase is over")


def _task_list(base: Mapping[str, Any], tasks: Sequence[Task], counts: Mapping[str, int], error: str) -> TaskList:
    return TaskList(
        **base, error=error[:1000], task_ids=tuple(t.task_id for t in tasks), states=tuple(str(t.state) for t in tasks),
        agents=tuple(t.agent for t in tasks), stops=tuple(",".join(t.requested)[:256] for t in tasks),
        stop_index=tuple(t.stop_index for t in tasks), priorities=tuple(t.priority for t in tasks),
        submitted_s=tuple(min(max(t.submitted_s, 0.0), 1e7) for t in tasks),
        finished_s=tuple(-1.0 if t.finished_s != t.finished_s else min(t.finished_s, 1e7) for t in tasks),
        whys=tuple(t.why[:256] for t in tasks), count_states=tuple(sorted(counts)),
        count_values=tuple(int(counts[k]) for k in sorted(counts)),
    )  # fmt: skip
