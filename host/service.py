"""The host: corridor's traffic-control service (DESIGN §2, §3.3).

One asyncio task group owns the service's tasks: scan ingest, liveliness watch, status publisher
and the mission itself. The mission runs the paper's exploration loop in rounds against
`traffic.exploration.ExplorationSession` (pure, the same code `corridor explore` runs in-process):

    round 0: every live agent is told "move 0" and answers with the scan at its start pose
    round k: next_moves(poses of the live agents) → MoveCommand per agent → wait for their scans
             (up to `round_timeout_s`) → fold_round(scans) → record → status

A round waits only for the agents alive at its start, and no longer than its timeout: an agent
whose liveliness token goes (killed, crashed, frozen past the lease) is dropped from the round at
once and reported as lost; a slow one's late scan is folded into the next round.

Ingest (error handling): every payload is decoded and validated (`protocol.codec.decode`); a bad
one is logged, counted by reason and dropped; a scan whose sender key differs from its `agent_id`
is dropped as spoofed; a `seq` not newer than the last seen from that agent is dropped as stale.
The service keeps running through all of them.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from corridor.host.config import HostConfig
from corridor.host.fleet import MAP_DOC, MISSION_DOC, FleetPhase, FleetSummary
from corridor.host.recorder import Recorder
from corridor.host.store import Store, mark_finished
from corridor.protocol.codec import decode, encode
from corridor.protocol.errors import FleetTaken, ProtocolError
from corridor.protocol.keys import HOST_ID, KeyError_, Keys
from corridor.protocol.messages import MAX_DROP_ROWS, HostStatus, MoveCommand, Scan, StopCommand
from corridor.protocol.sequence import ACCEPTED, SequenceGate
from corridor.protocol.transport import Bus, Inbox, LivelinessEvent, Received, ThreadInbox
from corridor.traffic.admission import DropLedger, MapExtent, check_scan
from corridor.traffic.exploration import ExplorationSession, ScanRecord
from corridor.traffic.map_error import MapQuality, map_quality
from corridor.traffic.pfmap import MapMetrics, evaluate_map, project_free
from corridor.traffic.robot import Pose
from corridor.traffic.world import Workspace

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, kw_only=True)
class RoundReport:
    step: int
    scans: int
    waited_s: float
    missing: tuple[str, ...]
    metrics: MapMetrics


@dataclass(frozen=True, slots=True, kw_only=True)
class HostSummary:
    agents: int
    agents_lost: tuple[str, ...]
    steps: int
    scans: int
    coverage: float
    pf_rms_error: float
    free_space_iou: float
    bad_messages: dict[str, int]
    late_scans: int
    wall_s: float
    recording: str | None
    failure: str | None
    missions: int = 0
    missions_completed: int = 0
    conflicts: int = 0
    min_separation_margin_m: float | None = None
    replans: int = 0
    resumed: bool = False
    bad_states: int = 0
    agents_stuck: tuple[str, ...] = ()
    agent_types: dict[str, int] = field(default_factory=dict)  # type → agents of it
    an_m2: dict[str, float] = field(default_factory=dict)  # area of navigation per type
    an_shrink_m2: dict[str, dict[str, float]] = field(default_factory=dict)  # beyond the footprint: sensing, map
    an_parts: dict[str, int] = field(default_factory=dict)  # connected parts of each type's AN (1: accessible)
    lane_width_m: float | None = None
    min_obstacle_margin_m: dict[str, float] | None = None  # per type: reported poses vs the true map
    dropped: dict[str, dict[str, int]] = field(default_factory=dict)  # agent → reason → count
    incarnation: int = 0
    rejoined: int = 0  # times an agent's token came back after it had gone
    agents_unfinished: tuple[str, ...] = ()
    mission_sim_s: float = 0.0  # mission clock at the end of the mission phase
    tasks: dict[str, int] = field(default_factory=dict)  # serving (issue 11): tasks ever, by state
    plans_withheld: int = 0  # plans not sent because they would have reached their robots late
    stopped_off_plan: int = 0  # agents that stopped off a plan they could not join, planned again from there
    start_margin_s: float = 0.0  # mission s: how long after it is made a plan starts (measured)


@dataclass(slots=True)
class _AgentView:
    agent_id: str
    last_seq: int = -1
    pose: Pose | None = None
    alive: bool = True
    agent_type: str = ""  # announced in its scans


@dataclass(slots=True)
class HostState:
    """What the host knows; mutated only on the event loop."""

    agents: dict[str, _AgentView] = field(default_factory=dict)
    ever_seen: set[str] = field(default_factory=set)
    lost: list[str] = field(default_factory=list)
    rejoined: int = 0
    dismissed: set[str] = field(default_factory=set)  # told to stop: their leaving is no loss
    bad: Counter[str] = field(default_factory=Counter)
    drops: DropLedger = field(default_factory=DropLedger)  # every drop, per reason and per agent
    scan_gate: SequenceGate = field(default_factory=SequenceGate)  # incarnation + seq per agent
    pending: dict[str, Scan] = field(default_factory=dict)  # newest scan per agent not yet folded
    scans_total: int = 0
    late_scans: int = 0
    phase: str = "starting"
    last_metrics: MapMetrics | None = None

    def live_ids(self) -> list[str]:
        return sorted(a.agent_id for a in self.agents.values() if a.alive)


def mission_failure(summary: FleetSummary) -> str | None:
    """What makes a mission phase a failed run (None: it succeeded): conflicts, a negative
    separation margin, missions left undone, agents lost or stuck, the timeout."""
    problems = []
    if summary.core_error is not None:
        problems.append(summary.core_error)
    if summary.conflicts > 0:
        problems.append(f"{summary.conflicts} conflict(s)")
    if summary.min_separation_margin_m < 0:
        problems.append(f"separation margin {summary.min_separation_margin_m:.3f} m < 0")
    if summary.missions_completed < summary.missions and not summary.serving:  # a service's open tasks stay queued
        problems.append(f"{summary.missions - summary.missions_completed} mission(s) undone")
    if summary.agents_lost:
        problems.append(f"agents lost: {', '.join(summary.agents_lost)}")
    if summary.agents_stuck:
        problems.append(f"agents stuck: {', '.join(summary.agents_stuck)}")
    if summary.timed_out:
        problems.append("mission timed out")
    for type_name, margin in sorted((summary.min_obstacle_margin_m or {}).items()):
        if margin < 0:
            problems.append(f"type {type_name} came {-margin:.3f} m into a true obstacle")
    return "; ".join(problems) if problems else None


class HostService:
    def __init__(
        self,
        *,
        bus: Bus,
        workspace: Workspace,
        config: HostConfig,
        recorder: Recorder | None = None,
        on_round: Callable[[RoundReport], None] | None = None,
        on_progress: Callable[[str], None] | None = None,
    ) -> None:
        self.bus = bus
        self.keys = Keys(config.fleet)
        self.workspace = workspace
        self.config = config
        self.recorder = recorder
        self.on_round = on_round
        self.on_progress = on_progress
        self.state = HostState()
        self.session = ExplorationSession(
            width_cells=workspace.width_cells,
            height_cells=workspace.height_cells,
            resolution_m=workspace.resolution_m,
            config=config.exploration,
        )
        self._seq = 0
        self.incarnation = time.time_ns()  # this host's life: agents check commands against it
        # scans are folded into the map's grid: inside it exactly; states may drift 1 m beyond
        self.extent = MapExtent(width_m=workspace.width_m, height_m=workspace.height_m, margin_m=0.0)
        self.state_extent = MapExtent(width_m=workspace.width_m, height_m=workspace.height_m, margin_m=1.0)
        self._inboxes: list[Inbox[Received] | ThreadInbox[Received]] = []
        self._changed = asyncio.Event()
        self.failure: str | None = None
        self._token_declared = True  # alive/host (a resuming host declares it once its agents are held)
        self.store = Store(config.state_dir) if config.state_dir else None
        self.fleet: FleetPhase | None = None
        self.fleet_summary: FleetSummary | None = None
        self._exploration_steps = 0

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    # -- ingest ------------------------------------------------------------------------------
    def _drop(self, reason: str, agent_id: str) -> bool:
        """Count a drop; True when it should be logged (the first few per reason and agent, then
        every power of two: a flood is counted in full but does not flood the log)."""
        self.state.bad[reason] += 1
        return self.state.drops.count(reason, agent_id)

    def drop_rows(self) -> list[tuple[str, str, int]]:
        """Every drop so far: the ingest's (by reason), the inboxes' (overflow, backlog) and the
        arrivals the traffic core refused to credit."""
        ledger = DropLedger()
        for reason, agent_id, n in self.state.drops.rows():
            ledger.count(reason, agent_id, n)
        for inbox in self._inboxes:
            for (reason, key), n in inbox.drops_by_sender().items():
                try:
                    agent_id = self.keys.agent_id_of(key)
                except KeyError_:
                    agent_id = "?"
                ledger.count(reason, agent_id, n)
        core = self.fleet.core if self.fleet is not None else None
        if core is not None:  # "parked" claims the traffic core did not credit (arrival checks)
            for (reason, agent_id), n in dict(core.refused).items():
                ledger.count(reason, agent_id, n)
        return ledger.rows()

    def ingest_scan(self, received: Received) -> None:
        state = self.state
        try:
            sender = self.keys.agent_id_of(received.key)
        except KeyError_ as error:
            if self._drop("malformed", "?"):
                log.warning("dropped a scan on %s: %s", received.key, error)
            return
        try:
            scan = decode(received.payload, expect=Scan)
        except ProtocolError as error:
            if self._drop("malformed", sender):
                log.warning("dropped a bad scan on %s: %s", received.key, error)
            return
        if scan.agent_id != sender:
            if self._drop("spoofed", sender):
                log.warning("dropped a scan from key %s claiming agent %s", received.key, scan.agent_id)
            return
        sonar = self.config.exploration.sonar
        reason = check_scan(
            self.extent, x_m=scan.x_m, y_m=scan.y_m, n_sensors=scan.n_sensors, max_range_m=scan.max_range_m,
            expected_sensors=sonar.n_sensors, expected_max_range_m=sonar.max_range_m,
        )  # fmt: skip
        if reason is not None:
            if self._drop(reason, sender):
                log.warning("dropped a scan from %s: %s (at %.1f, %.1f)", sender, reason, scan.x_m, scan.y_m)
            return
        view = state.agents.get(sender)
        if view is None:
            if self._drop("unknown_agent", sender):
                log.warning("dropped a scan from %s, which holds no liveliness token", sender)
            return
        verdict = state.scan_gate.admit(sender, scan.incarnation, scan.seq, received.received_ns)
        if verdict != ACCEPTED:
            if self._drop(verdict, sender):
                log.warning("dropped a scan from %s: %s (seq %d)", sender, verdict, scan.seq)
            return
        view.last_seq = scan.seq
        view.pose = Pose(x_m=scan.x_m, y_m=scan.y_m, heading_rad=scan.heading_rad)
        view.agent_type = scan.agent_type
        state.pending[sender] = scan
        self._changed.set()

    def on_liveliness(self, event: LivelinessEvent) -> None:
        try:
            agent_id = self.keys.agent_id_of(event.key)
        except KeyError_:
            self._drop("liveliness_key", "?")
            return
        view = self.state.agents.get(agent_id)
        if event.alive:
            if view is None:
                self.state.agents[agent_id] = _AgentView(agent_id)
            else:
                view.alive = True
                if agent_id in self.state.lost:  # back (a freeze, a router restart): not lost after all
                    self.state.lost.remove(agent_id)
                    self.state.rejoined += 1
                    log.warning("agent %s is back", agent_id)
            self.state.ever_seen.add(agent_id)
            # a (re)declared token: the agent's next newer incarnation is a restart, not a forgery
            self.state.scan_gate.announce(agent_id)  # (the fleet phase shares this gate)
            log.info("agent %s is alive", agent_id)
        elif view is not None and view.alive:
            view.alive = False
            if agent_id in self.state.dismissed:
                log.info("agent %s left after dismissal", agent_id)
            else:
                self.state.lost.append(agent_id)
                log.warning("agent %s disconnected (liveliness token gone)", agent_id)
        self._changed.set()

    async def _pump_scans(self, inbox: Inbox[Received]) -> None:
        async for received in inbox:
            self.ingest_scan(received)

    async def _pump_liveliness(self, inbox: Inbox[LivelinessEvent]) -> None:
        async for event in inbox:
            self.on_liveliness(event)

    # -- status ------------------------------------------------------------------------------
    def status(self, message: str = "") -> HostStatus:
        metrics = self.state.last_metrics
        rows = self.drop_rows()[: MAX_DROP_ROWS]
        return HostStatus(
            agent_id=HOST_ID,
            seq=self._next_seq(),
            stamp_ns=time.time_ns(),
            incarnation=self.incarnation,
            dropped_reasons=tuple(r for r, _, _ in rows),
            dropped_agents=tuple(a for _, a, _ in rows),
            dropped_counts=tuple(n for _, _, n in rows),
            phase=self.state.phase,
            step=self.session.step,
            agents_alive=tuple(self.state.live_ids()),
            scans=self.state.scans_total,
            coverage=metrics.coverage if metrics else 0.0,
            pf_rms_error=metrics.pf_rms_error if metrics and math.isfinite(metrics.pf_rms_error) else 0.0,
            message=message,
        )

    def publish_status(self, message: str = "") -> None:
        if not message:
            by_reason: Counter[str] = Counter()
            for reason, _, n in self.drop_rows():
                by_reason[reason] += n
            if by_reason:
                message = ("dropped: " + ", ".join(f"{n} {r}" for r, n in sorted(by_reason.items())))[:1000]
        self.bus.put(self.keys.host_status, encode(self.status(message)))

    async def _status_loop(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            self.publish_status()
            try:
                async with asyncio.timeout(self.config.status_period_s):
                    await stop.wait()
            except TimeoutError:
                pass

    # -- the mission -------------------------------------------------------------------------
    async def _wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self._changed.clear()
            try:
                async with asyncio.timeout(remaining):
                    await self._changed.wait()
            except TimeoutError:
                return predicate()
        return True

    async def wait_for_fleet(self) -> list[str]:
        expected = self.config.expected_agents
        enough = await self._wait_until(lambda: len(self.state.live_ids()) >= expected, self.config.startup_timeout_s)
        live = self.state.live_ids()
        if not live:
            raise RuntimeError(f"no agent came alive within {self.config.startup_timeout_s:.0f} s")
        if not enough:
            log.warning(
                "starting with %d of %d agents after %.0f s", len(live), expected, self.config.startup_timeout_s
            )
        return live

    def _send(self, agent_id: str, payload: bytes) -> None:
        self.bus.put(self.keys.agent_cmd(agent_id), payload)

    async def run_round(self, moves: dict[str, tuple[float, float]]) -> RoundReport:
        """Send this round's moves (direction, distance) and fold the scans that come back."""
        step = self.session.step
        started = time.monotonic()
        for agent_id, (direction_rad, distance_m) in sorted(moves.items()):
            command = MoveCommand(
                agent_id=agent_id,
                seq=self._next_seq(),
                stamp_ns=time.time_ns(),
                incarnation=self.incarnation,
                step=step,
                direction_rad=direction_rad,
                distance_m=distance_m,
            )
            self._send(agent_id, encode(command))
        waiting = set(moves)

        def complete() -> bool:
            live = set(self.state.live_ids())
            return all(
                agent_id in self.state.pending and self.state.pending[agent_id].step == step
                for agent_id in waiting & live
            )

        await self._wait_until(complete, self.config.round_timeout_s)
        pause_s = self.config.min_round_s - (time.monotonic() - started)
        if pause_s > 0:
            await asyncio.sleep(pause_s)
        scans: list[ScanRecord] = []
        for agent_id in sorted(self.state.pending):
            scan = self.state.pending.pop(agent_id)
            if scan.step != step:
                self.state.late_scans += 1
            scans.append(
                ScanRecord(
                    agent_id=agent_id,
                    pose=Pose(x_m=scan.x_m, y_m=scan.y_m, heading_rad=scan.heading_rad),
                    ranges_m=np.asarray(scan.ranges_m, dtype=np.float64),
                    contact=scan.contact,
                )
            )
        missing = tuple(sorted(waiting - {s.agent_id for s in scans}))
        if missing:
            log.warning("round %d: no scan from %s", step, ", ".join(missing))
        self.session.fold_round(scans)
        self.state.scans_total += len(scans)
        snapshot = self.session.snapshot()
        metrics = evaluate_map(snapshot, self.workspace, self.config.exploration.sonar, self.config.exploration.pf)
        self.state.last_metrics = metrics
        if self.recorder is not None:
            self.recorder.log_round(
                step=step, snapshot=snapshot, scans=scans, metrics=metrics, trajectories=self.session.trajectories()
            )
        report = RoundReport(
            step=step, scans=len(scans), waited_s=time.monotonic() - started, missing=missing, metrics=metrics
        )
        if self.on_round is not None:
            self.on_round(report)
        self.publish_status()
        return report

    async def explore(self) -> None:
        self.state.phase = "exploring"
        live = self.state.live_ids()
        await self.run_round({agent_id: (0.0, 0.0) for agent_id in live})
        while not self.session.done:
            poses = {
                agent_id: view.pose
                for agent_id, view in sorted(self.state.agents.items())
                if view.alive and view.pose is not None
            }
            if not poses:
                raise RuntimeError("every agent is lost: exploration cannot go on")
            orders = self.session.next_moves(poses)
            await self.run_round({a: (o.direction_rad, o.distance_m) for a, o in orders.items()})

    def dismiss_fleet(self, reason: str) -> None:
        for agent_id in self.state.live_ids():
            self.state.dismissed.add(agent_id)
            command = StopCommand(
                agent_id=agent_id, seq=self._next_seq(), stamp_ns=time.time_ns(), incarnation=self.incarnation,
                reason=reason,
            )  # fmt: skip
            self._send(agent_id, encode(command))

    async def wait_for_departures(self, timeout_s: float = 5.0) -> None:
        """Keep the session open until the dismissed agents' tokens are gone (they got the stop
        command and left), at most `timeout_s`: closing at once could drop the queued commands on
        their way through a router."""
        left = await self._wait_until(lambda: not (self.state.dismissed & set(self.state.live_ids())), timeout_s)
        if not left:
            staying = sorted(self.state.dismissed & set(self.state.live_ids()))
            log.warning("agents %s did not leave within %.0f s of their dismissal", ", ".join(staying), timeout_s)

    async def claim_fleet(self, *, declare: bool = True) -> None:
        """One host per fleet: ask for a live `alive/host` token first; only if none answers,
        declare ours (`declare=False`: a resuming host declares it once its agents are planned
        again, so they hold position until then). Raises FleetTaken (the CLI prints one line,
        exit 2) if another host holds it."""
        holders = await self.bus.alive_tokens(self.keys.alive_host, timeout_s=self.config.claim_timeout_s)
        if holders:
            raise FleetTaken(
                f"another host already serves fleet {self.keys.fleet!r} (its token {holders[0]} is alive): "
                "not starting a second one"
            )
        if declare:
            self.bus.declare_token(self.keys.alive_host)

    def declare_alive(self) -> None:
        if not self._token_declared:
            self._token_declared = True
            self.bus.declare_token(self.keys.alive_host)

    async def run(self, stop: asyncio.Event) -> HostSummary:
        started = time.monotonic()
        self._stop = stop
        # fair: one agent's flood evicts only its own scans (a round needs one per agent)
        scans = self.bus.subscribe(self.keys.all_scans, maxsize=8192, per_sender=64)
        self._inboxes.append(scans)
        alive = self.bus.watch_liveliness(self.keys.alive_agents)
        resuming = self._resumable()
        await self.claim_fleet(declare=not resuming)
        self._token_declared = not resuming
        if self.recorder is not None:
            self.recorder.log_truth(self.workspace)
        service_stop = asyncio.Event()
        async with asyncio.TaskGroup() as group:
            pumps = [
                group.create_task(self._pump_scans(scans)),
                group.create_task(self._pump_liveliness(alive)),
                group.create_task(self._status_loop(service_stop)),
            ]
            mission = group.create_task(self._mission())
            stopper = group.create_task(stop.wait())
            await asyncio.wait([mission, stopper], return_when=asyncio.FIRST_COMPLETED)
            if not mission.done():
                serving = self.config.missions.serve and self.state.phase == "executing"
                log.warning("stop requested: %s", "the service stops" if serving else "ending the mission")
                # a service stopped is not a failed run: its tasks stay in the state, the next start resumes them
                self.failure = None if serving else "interrupted"
                if self.state.phase == "executing":
                    # the mission loop sees `stop` within a tick and returns its summary: an
                    # interrupted run still reports what was done (missions, conflicts, margin)
                    await asyncio.wait([mission], timeout=15.0)
                if not mission.done():
                    mission.cancel()
                self.state.phase = "done" if serving else "failed"
            stopper.cancel()
            service_stop.set()
            for pump in pumps:
                pump.cancel()
        if mission.cancelled():
            self.dismiss_fleet("host stopped")
        metrics = self.state.last_metrics
        self.publish_status("finished")
        if self.store is not None:
            # a run that ended is kept as a record, not resumed; a service is resumed when it starts again
            if self.failure != "interrupted" and not self.config.missions.serve:
                mark_finished(self.store)
            self.store.close()
        fleet = self.fleet_summary
        return HostSummary(
            agents=len(self.state.ever_seen),
            # exploration: whoever is gone at the end; missions: the wrecks (gone past the grace period)
            agents_lost=tuple(sorted(set(self.state.lost) if fleet is None else set(fleet.agents_lost))),
            rejoined=self.state.rejoined,
            steps=self.session.move_rounds or self._exploration_steps,
            scans=self.state.scans_total,
            coverage=metrics.coverage if metrics else 0.0,
            pf_rms_error=metrics.pf_rms_error if metrics else math.nan,
            free_space_iou=metrics.free_space_iou if metrics else 0.0,
            bad_messages=dict(self.state.bad),
            late_scans=self.state.late_scans,
            wall_s=time.monotonic() - started,
            recording=self.recorder.path if self.recorder is not None else None,
            failure=self.failure,
            missions=fleet.missions if fleet else 0,
            missions_completed=fleet.missions_completed if fleet else 0,
            conflicts=fleet.conflicts if fleet else 0,
            min_separation_margin_m=fleet.min_separation_margin_m if fleet else None,
            replans=fleet.replans if fleet else 0,
            plans_withheld=fleet.plans_withheld if fleet else 0,
            stopped_off_plan=fleet.stopped_off_plan if fleet else 0,
            start_margin_s=fleet.start_margin_s if fleet else 0.0,
            resumed=fleet.resumed if fleet else False,
            bad_states=fleet.bad_states if fleet else 0,
            agents_stuck=fleet.agents_stuck if fleet else (),
            agent_types=dict(Counter(fleet.agent_types.values())) if fleet else {},
            an_m2=dict(fleet.an_m2) if fleet else {},
            an_shrink_m2=dict(fleet.an_shrink_m2) if fleet else {},
            an_parts=dict(fleet.an_parts) if fleet else {},
            lane_width_m=fleet.lane_width_m if fleet else None,
            min_obstacle_margin_m=fleet.min_obstacle_margin_m if fleet else None,
            dropped=self.dropped_summary(),
            incarnation=self.incarnation,
            agents_unfinished=fleet.agents_unfinished if fleet else (),
            mission_sim_s=fleet.sim_time_s if fleet else 0.0,
            tasks=dict(fleet.tasks) if fleet else {},
        )

    def dropped_summary(self) -> dict[str, dict[str, int]]:
        ledger = DropLedger()
        for reason, agent_id, n in self.drop_rows():
            ledger.count(reason, agent_id, n)
        return ledger.by_agent()

    def _is_alive(self, agent_id: str) -> bool:
        view = self.state.agents.get(agent_id)
        return view is not None and view.alive

    def _new_fleet_phase(self) -> FleetPhase:
        phase = FleetPhase(
            bus=self.bus, keys=self.keys, config=self.config.missions, recorder=self.recorder, store=self.store,
            is_alive=self._is_alive, next_seq=self._next_seq, on_progress=self.on_progress,
            incarnation=self.incarnation, drops=self.state.drops, inboxes=self._inboxes, extent=self.state_extent,
            gate=self.state.scan_gate,
        )  # fmt: skip
        phase.on_retired = self.state.dismissed.add  # a retired agent's leaving is no loss
        phase.on_resumed = self.declare_alive
        return phase

    async def _missions(self, stop: asyncio.Event) -> None:
        """Plan and run the missions on the explored map (or resume them from the store)."""
        self.state.phase = "planning"
        self.publish_status("building the area of navigation, roadmaps and lanes")
        saved = self.store.load(MISSION_DOC) if self.store is not None else None
        grid_saved = self.store.load_array("map/grid") if self.store is not None else None
        if saved is not None and grid_saved is not None and self.store is not None:
            meta = self.store.load(MAP_DOC) or {}
            grid, agent_ids = grid_saved, list(meta["agent_ids"])
            type_of = dict(meta.get("agent_types", {}))
            store = self.store
            quality = self._map_quality(store.load_array("pf/visited"), store.load_array("pf/obstacle_evidence"))
            self._exploration_steps = int(meta.get("steps", 0))
            self.state.scans_total = int(meta.get("scans", 0))
        elif self.config.map_source == "truth":  # exploration skipped (benchmarks): the true map
            grid = np.where(self.workspace.free, 1, -1).astype(np.int8)
            agent_ids = self.state.live_ids()
            type_of, quality = self._announced_types(agent_ids), None
            if self.store is not None:  # a resumed host needs the map and the fleet (check_state_dir)
                self.store.save(MAP_DOC, {"agent_ids": agent_ids, "steps": 0, "scans": self.state.scans_total},
                                arrays={"map/grid": grid})  # fmt: skip
        else:
            pf = self.config.exploration.pf
            snapshot = self.session.snapshot()
            grid = project_free(snapshot, threshold=pf.free_threshold, obstacle_share_max=pf.obstacle_share_max)
            agent_ids = self.state.live_ids()
            type_of = self._announced_types(agent_ids)
            quality = self._map_quality(snapshot.visited, snapshot.obstacle_evidence)
            if self.store is not None:  # the PF map itself, its projection, and who the fleet is
                self.store.save(
                    MAP_DOC,
                    {"agent_ids": agent_ids, "steps": self.session.move_rounds, "scans": self.state.scans_total,
                     "agent_types": type_of},  # fmt: skip
                    arrays={
                        "map/grid": grid,
                        "pf/u": snapshot.u,
                        "pf/estimated": snapshot.estimated,
                        "pf/obstacle_evidence": snapshot.obstacle_evidence,
                        "pf/visited": snapshot.visited,
                    },
                )
        fleet = self._new_fleet_phase()
        self.fleet = fleet
        try:
            try:
                await fleet.prepare(
                    grid, resolution_m=self.workspace.resolution_m, agent_ids=agent_ids, type_of=type_of,
                    quality=quality, truth=self.workspace,
                )  # fmt: skip
            except ValueError as error:
                raise RuntimeError(f"cannot lay out missions on this map: {error}") from None
            if saved is not None:
                fleet.restore(saved)
            positions = {
                a: (view.pose.x_m, view.pose.y_m)
                for a, view in self.state.agents.items()
                if a in agent_ids and view.pose is not None
            }
            self.state.phase = "executing"
            self.publish_status(
                "serving tasks" if self.config.missions.serve
                else f"{self.config.missions.missions_per_agent} mission(s) per agent"
            )  # fmt: skip
            self.fleet_summary = await fleet.run(positions, stop)
        finally:
            await asyncio.to_thread(fleet.close)
        verdict = mission_failure(self.fleet_summary)
        if verdict is not None and self.failure in (None, "interrupted"):
            self.failure = verdict if self.failure is None else f"interrupted: {verdict}"
            log.error("mission failed: %s", self.failure)

    def _announced_types(self, agent_ids: list[str]) -> dict[str, str]:
        """agent id → the type it announced in its scans ("" when it announced none)."""
        return {a: self.state.agents[a].agent_type for a in agent_ids if a in self.state.agents}

    def _map_quality(self, visited: Any, evidence: Any) -> MapQuality | None:
        """The PF map's own error (traffic.map_error) from its visited cells and shadow evidence."""
        if visited is None or evidence is None:
            return None
        pf = self.config.exploration.pf
        return map_quality(
            visited=np.asarray(visited, dtype=np.bool_), obstacle_evidence=np.asarray(evidence), eta=pf.eta,
            radius_cells=pf.association_radius_cells,
        )  # fmt: skip

    def _resumable(self) -> bool:
        return self.store is not None and self.store.load(MISSION_DOC) is not None

    async def _mission(self) -> None:
        try:
            if self._resumable():
                log.warning("resuming the mission saved in %s", self.config.state_dir)
                await self._wait_until(lambda: bool(self.state.live_ids()), self.config.startup_timeout_s)
                await self._missions(self._stop)
            else:
                await self.wait_for_fleet()
                runs_missions = self.config.missions.missions_per_agent > 0 or self.config.missions.serve
                if self.config.map_source == "truth" and runs_missions:
                    self.state.phase = "exploring"
                    await self.run_round({a: (0.0, 0.0) for a in self.state.live_ids()})  # poses only
                else:
                    await self.explore()
                if runs_missions:
                    await self._missions(self._stop)
            if self.config.missions.serve and self._stop.is_set():
                # the service stops (an upgrade, a restart): the robots hold position until a host is back
                self.state.phase = "done"
                return
            self.state.phase = "failed" if self._stop.is_set() else "done"
            self.dismiss_fleet("host stopped" if self._stop.is_set() else "mission complete")
            await self.wait_for_departures()
        except RuntimeError as error:
            self.state.phase = "failed"
            self.failure = str(error)
            log.error("mission failed: %s", error)
            self.publish_status(str(error))
            self.dismiss_fleet(f"mission failed: {error}")
            await self.wait_for_departures()
