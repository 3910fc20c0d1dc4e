"""The traffic core, pure and synchronous (DESIGN §3.4-3.8): one object owns the traffic state.

    PF map → 2D projection → area of navigation → safe + fast roadmaps → lanes and segments
           → docks → occupancy table → dispatcher (missions, re-planning) → validator

`TrafficController` holds the layout (AN, single-agent planner, lanes, docks), the occupancy table
and the dispatcher, and is driven sans-I/O (h11's shape): `handle(input) -> list[output]`, with the
inputs and outputs of `traffic.events`. It reads no clock (every input carries its time), opens no
socket, starts no thread and writes no file, so it is tested without processes and can be replayed
from a log of its inputs. The host (`host.fleet`) is the shell: it decodes messages into inputs,
runs `handle` on one worker thread, sends the plans, logs and records the notes and persists.

Rules of the state machine (every transition of the traffic state happens in here or in the
modules it calls: `traffic.dispatcher` for the plan lifecycle, `traffic.occupancy` for the table):

- **State arrived** (agent id and seq already checked by the shell): appended to the agent's
  reported track. On the agent's current plan, its lateness is measured at the state's own time
  `t_s` (`Dispatcher.lateness_s`), never at the time the host processed it, so a backlog in the
  host is not taken for late robots; beyond the slack the agent is re-planned with whoever it
  blocks (`Dispatcher.on_late`, at the processing time `now_s`, since plans start in the future).
  A state in mode "parked" on the current plan completes the mission (`on_arrived`).
- **Agent lost**: it becomes an obstacle on its segment and the plans through it are re-planned.
- **Headway**: the table keeps `MissionParams.headway_s` (0.5 s) between two agents' windows on a
  segment or on two segments in conflict: at an exact hand-over, lane ends of one junction can be
  0.495 m apart (measured on the warehouse, one diameter is 0.5 m). On top of it the table keeps
  the slack (`MissionParams.table_headway_s`): an agent late by up to the slack, not re-planned,
  is still out of a segment before the next agent is due on it.
- **Start margin**: a plan starts `Dispatcher.start_margin_s` after it is made, measured: the
  shell's turn-around (`Tick.turnaround_s`) and the lateness of agents on their first report after
  a plan's motion began (a plan that reached its robot late) raise it.
- **Tick**: waiting agents are retried; windows that ended more than `expire_after_s` ago leave
  the table (the dispatcher keeps them as executed history), and the table's change log is cut to
  what a mirror could still ask for.
- **Outputs**: plans to send, notes, executed history to append (`HistoryAppended`, rows once
  each) and `StateChanged` whenever a snapshot is due (the shell persists it before it sends the
  plans of the same call, so no reservation is ever only in memory).

Serving tasks (issue 11; `MissionParams.missions_per_agent == 0`, the service that runs until
stopped): the core keeps a `traffic.tasks.TaskBook`. A submitted task's stops are resolved to
docks and checked (unknown place, no dock near x,y, unreachable from every agent in service, no
agent of the asked type: refused with the reason). On every tick the ready tasks, highest priority
first, are assigned to idle agents by the `assignment` rule:

- `arrival` (the default): among the oldest `ASSIGN_WINDOW` ready tasks and the idle agents, the
  pair whose planned arrival at the task's first stop is earliest, planned on the occupancy table
  (SIPP from where the agent stands, against everyone's reservations) for the `ASSIGN_SHORTLIST`
  pairs best by lane-graph time; repeated while tasks and idle agents remain;
- `first-idle`: the oldest task to the agent idle the longest (the obvious rule, for comparison).

An agent lost or stuck with a task gives it back (queued again from the stop it had reached; a
task pinned to it fails). Joined agents are admitted when they stand in the AN; dismissed ones
finish their task, park and are retired (`AgentRetired`: the shell sends them a stop).

The run's verdict (`summary`): the independent validator (`traffic.validate`) on the executed
windows and on the executed motion of every agent (`traffic.execution.executed_motion`: its
reported states, followed along the plan it was executing in between, so a report every 2 s of
mission time at a high time scale is not read as a straight chord across a corner).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.admission import ARRIVAL_UNSEEN, Limits, Report, check_arrival
from corridor.traffic.dispatcher import FINAL, AgentStatus, Dispatch, Dispatcher, MissionParams
from corridor.traffic.docks import add_docks, way_keeps_margin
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
    MissionFinished,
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
from corridor.traffic.execution import ON_PLAN_M, executed_motion, min_separation
from corridor.traffic.geometry import densify
from corridor.traffic.lanes import LaneGraph, build_lanes
from corridor.traffic.motion import motion_start_s
from corridor.traffic.navarea import AgentType, AreaOfNavigation, area_of_navigation
from corridor.traffic.occupancy import OccupancyTable
from corridor.traffic.planner import plan_sipp
from corridor.traffic.single_agent import Planner, build_planner
from corridor.traffic.tasks import Task, TaskBook, TaskRefused, TaskState, resolve_stop
from corridor.traffic.validate import Conflict, Trajectory, validate

Points = NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Layout:
    """Everything built from one projection grid: deterministic, so a restarted host rebuilds it."""

    an: AreaOfNavigation
    planner: Planner
    lanes: LaneGraph
    docks: tuple[str, ...]


def build_layout(
    grid: NDArray[Any],
    *,
    resolution_m: float,
    robot_radius_m: float,
    navigation_error_m: float,
    segment_length_m: float,
    n_agents: int,
    docks_required: bool = True,
) -> Layout:
    """AN → roadmaps → lanes → docks. Raises ValueError when the map cannot carry the fleet (one
    dock per agent and a spare), unless `docks_required` is False: then agents without a free
    dock wait (benchmarks of a fleet larger than the map's docks)."""
    agent_type = AgentType(
        name="sim", radius_m=robot_radius_m, absolute_error_m=navigation_error_m, relative_error=0.0,
        corner_error_m=navigation_error_m,
    )  # fmt: skip
    an = area_of_navigation(grid, resolution_m=resolution_m, agent_type=agent_type)
    planner = build_planner(an)
    lanes = build_lanes(
        planner.safe_roadmap,
        agent_diameter_m=2 * robot_radius_m,
        navigation_error_m=navigation_error_m,
        segment_length_m=segment_length_m,
        lane_fits=lambda points: _clear(an, points, robot_radius_m + navigation_error_m),
    )
    docks = add_docks(lanes, count=2 * n_agents + 2, inside=an.contains, way_fits=way_keeps_margin(an, robot_radius_m))
    if len(docks) < (n_agents + 1 if docks_required else 1):
        raise ValueError(f"the map has room for {len(docks)} docks, a fleet of {n_agents} needs {n_agents + 1}")
    return Layout(an=an, planner=planner, lanes=lanes, docks=tuple(docks))


LANE_TOLERANCE_M = 1e-3  # outermost lanes run on the AN's boundary
WITHHOLD_AT_HEAD_M = 0.3  # a plan is held back only from an agent this close to where it begins
RESEND_AFTER = 20  # reports on an older plan (2 s at 10 Hz) before the current plan is sent again
ASSIGN_SHORTLIST = 4  # agents whose arrival is planned on the table, per task (nearest by lane time)
ASSIGN_PER_TICK = 16  # tasks assigned per tick at most (a burst is spread over ticks)
ASSIGN_WINDOW = 8  # the oldest ready tasks (of the top priority) an idle agent may be paired with
ASSIGN_EXPANSIONS = 20_000  # SIPP states per arrival estimate
ASSIGNMENT_RULES = ("arrival", "first-idle")
VERDICT_EVERY_S = 120.0  # serving: the validator runs on the recent past this often (mission s) ...
VERDICT_KEEP_S = 60.0  # ... and what ended longer ago than this before it is dropped (bounded memory)


def _clear(an: AreaOfNavigation, points: Points, clearance_m: float) -> bool:
    """Whether every point of the polyline (densified to 0.05 m) keeps `clearance_m` from the
    obstacles, within LANE_TOLERANCE_M: the AN's exact clearance (the distance to the non-free
    cells' squares; the field interpolated between cell centres read up to half a cell too much
    beside a wall on 1 m cells)."""
    dense = densify(points, step_m=0.05)
    return float(np.min(an.clearance_points(dense))) >= clearance_m - LANE_TOLERANCE_M


@dataclass(slots=True)
class ReportedTrack:
    """An agent's state reports: mission time, position, the plan it was on and the plan time it
    matched (NaN when it was not on its current plan)."""

    t_s: list[float] = field(default_factory=list)
    x_m: list[float] = field(default_factory=list)
    y_m: list[float] = field(default_factory=list)
    plan_id: list[str] = field(default_factory=list)
    plan_t_s: list[float] = field(default_factory=list)


@dataclass(frozen=True, slots=True, kw_only=True)
class TrafficSummary:
    missions: int
    missions_completed: int
    conflicts: int
    min_separation_margin_m: float
    replans: int
    agents_lost: tuple[str, ...]
    agents_stuck: tuple[str, ...]
    agents_unfinished: tuple[str, ...]
    state_msgs: int
    docks: int
    segments: int
    first_conflicts: tuple[Conflict, ...]
    tasks: Mapping[str, int] = field(default_factory=dict)  # serving: tasks ever, by state


class TrafficController:
    """The traffic core (module docstring). Not thread-safe: one thread calls `handle`."""

    def __init__(
        self,
        *,
        layout: Layout,
        agent_ids: Sequence[str],
        params: MissionParams,
        robot_radius_m: float,
        expire_after_s: float = 30.0,
        radii_m: Mapping[str, float] | None = None,
        type_of: Mapping[str, str] | None = None,
        places: Mapping[str, tuple[float, float]] | None = None,
        assignment: str = "arrival",
        keep_finished_tasks: int = 2000,
    ) -> None:
        if assignment not in ASSIGNMENT_RULES:
            raise ValueError(f"assignment must be one of {ASSIGNMENT_RULES}, got {assignment!r}")
        self.layout = layout
        self.params = params
        self.robot_radius_m = robot_radius_m
        self.radii_m = dict(radii_m or {})  # per agent (a fleet of several types); default robot_radius_m
        self.expire_after_s = expire_after_s
        self.dispatcher = Dispatcher(
            lanes=layout.lanes,
            table=OccupancyTable(headway_s=params.table_headway_s),
            docks=layout.docks,
            agent_ids=agent_ids,
            params=params,
        )
        self.reported: dict[str, ReportedTrack] = {}
        self._stale_reports: dict[str, int] = {}  # reports on an older plan since the current was sent
        self._off_plan: dict[str, tuple[str, float, float]] = {}  # agent → (plan, x, y) of a report off its plan
        self._start_seen: dict[str, str] = {}  # agent → the plan whose start lateness was observed
        self.withheld = 0  # plans the shell held back (they would have reached their robots late)
        self.stopped_off = 0  # agents that stopped off a plan they could not join (`Dispatcher.on_off_plan`)
        self.refused: dict[tuple[str, str], int] = {}  # (reason, agent) → "parked" claims not credited
        self.arrival_limits = Limits(max_speed_mps=max(5.0, 3.0 * params.speed_mps))
        self.plans: dict[str, tuple[Points, Points]] = {}  # every plan sent, for the executed motion
        self.state_msgs = 0
        self.started = False
        self._history_sent = 0
        self._finished_said = False
        self.type_of = dict(type_of or {})  # agent → its type ("" when unknown)
        self.places = dict(places or {})
        self.assignment = assignment
        self.book = TaskBook(keep_finished=keep_finished_tasks)
        self.task_types: dict[str, str] = {}  # task → the agent type it asked for (only when it asked)
        self.assign_estimates = 0  # SIPP arrival estimates made (the cost of the arrival rule)
        self._verdict_at_s = 0.0  # serving: the rolling verdict's last run
        self._conflict_keys: set[tuple[str, str, str, float]] = set()
        self._conflicts_seen: list[Conflict] = []  # the first ones, for the report
        self._min_margin_m = math.inf

    @property
    def serving(self) -> bool:
        return self.dispatcher.serve

    @property
    def finished(self) -> bool:
        return self.started and not self.serving and self.dispatcher.finished

    # -- the one entry point -------------------------------------------------------------------
    def handle(self, event: Input) -> list[Output]:
        out: list[Output] = []
        if isinstance(event, StateArrived):
            self._on_state(event, out)
        elif isinstance(event, Tick):
            self.dispatcher.observe_turnaround(event.turnaround_s)
            self._on_tick(event.now_s, out)
        elif isinstance(event, PlanWithheld):
            self._on_withheld((event,), out)
        elif isinstance(event, PlansWithheld):
            self._on_withheld(event.plans, out)
        elif isinstance(event, RollingVerdict):
            if self.started and self.serving and event.now_s - self._verdict_at_s >= VERDICT_EVERY_S:
                self._rolling_verdict(event.now_s, out)
        elif isinstance(event, AgentLost):
            self._on_lost(event, out)
        elif isinstance(event, AgentDisconnected):
            self._on_disconnected(event, out)
        elif isinstance(event, AgentReconnected):
            self._on_reconnected(event, out)
        elif isinstance(event, MissionStarted):
            self.started = True
            self._send(self.dispatcher.start(event.positions, event.now_s), out)
            out.append(StateChanged())
        elif isinstance(event, Resumed):
            self._on_resumed(event, out)
        elif isinstance(event, TaskSubmitted):
            self._on_submit(event, out)
        elif isinstance(event, TaskCancelled):
            self._on_cancel(event, out)
        elif isinstance(event, TaskQuery):
            self._on_query(event, out)
            return out
        elif isinstance(event, AgentJoined):
            self._on_joined(event, out)
        elif isinstance(event, AgentDismissed):
            self._on_dismissed(event, out)
        elif isinstance(event, ReservationsQuery):
            rows = tuple(
                r for r in self.dispatcher.table.reservations(agent_id=event.agent_id) if r.t_out_s > event.t_from_s
            )
            out.append(ReservationsAnswer(version=self.dispatcher.table.version, rows=rows))
            return out
        now_s = getattr(event, "now_s", 0.0)
        if self.serving and self.started:
            self._serve(now_s, out, assign=isinstance(event, Tick | TaskSubmitted | AgentJoined))
        self._drain(out, now_s, check_end=not isinstance(event, StateArrived) or bool(out))
        return out

    # -- serving tasks ---------------------------------------------------------------------------
    def _changed(self, task: Task, now_s: float, out: list[Output]) -> None:
        out.append(TaskChanged(task=task, t_s=now_s))
        out.append(StateChanged())

    def _candidates(self, agent_type: str = "") -> list[str]:
        """Agents in service (not final, not dismissed), of `agent_type` when given."""
        return [
            a for a, agent in self.dispatcher.agents.items()
            if agent.status not in FINAL and not agent.dismissed
            and (not agent_type or self.type_of.get(a, "") == agent_type)
        ]  # fmt: skip

    def _reaches(self, agent_id: str, stops: Sequence[str]) -> bool:
        agent = self.dispatcher.agents[agent_id]
        reachable = self.dispatcher._reachable(agent, agent.segment)
        return all(stop in reachable for stop in stops)

    def _on_submit(self, event: TaskSubmitted, out: list[Output]) -> None:
        d = self.dispatcher
        made = self.book.made_by(event.request_key)
        if made is not None:  # the same request again (a client retried): the task it made
            out.append(TaskAnswer(task_id=made))
            return
        try:
            if not self.serving:
                raise TaskRefused("this host runs a batch of missions (--missions), not a task service")
            stops = [
                resolve_stop(text, docks=self.layout.docks, dock_xy=self.layout.lanes.midpoint, places=self.places)
                for text in event.stops
            ]
            types = set(self.type_of.values())
            if event.agent_type and event.agent_type not in types:
                raise TaskRefused(f"no agent of type {event.agent_type!r} in this fleet (types: {sorted(types)})")
            if event.assign_to:
                agent = d.agents.get(event.assign_to)
                if agent is None:
                    raise TaskRefused(f"no agent {event.assign_to!r} in this fleet")
                if agent.status in FINAL or agent.dismissed:
                    raise TaskRefused(f"agent {event.assign_to} is not in service ({agent.status})")
                candidates = [event.assign_to]
            else:
                candidates = self._candidates(event.agent_type)
            if not candidates:
                raise TaskRefused("no agent in service can take it")
            if self.started and not any(self._reaches(a, stops) for a in candidates):
                raise TaskRefused(f"unreachable: no agent in service can reach {', '.join(sorted(set(stops)))}")
        except TaskRefused as refused:
            out.append(TaskAnswer(error=str(refused)))
            return
        task = self.book.submit(
            stops, requested=event.stops, now_s=event.now_s, assign_to=event.assign_to, priority=event.priority,
            earliest_start_s=event.earliest_start_s, request_key=event.request_key,
        )  # fmt: skip
        if event.agent_type:
            self.task_types[task.task_id] = event.agent_type
        out.append(TaskAnswer(task_id=task.task_id))
        self._changed(task, event.now_s, out)

    def _on_cancel(self, event: TaskCancelled, out: list[Output]) -> None:
        try:
            task = self.book.cancel(event.task_id, event.now_s)
        except TaskRefused as refused:
            out.append(TaskAnswer(task_id=event.task_id, error=str(refused)))
            return
        if task.agent and task.agent in self.dispatcher.agents:
            self.dispatcher.unassign(task.agent)
        out.append(TaskAnswer(task_id=task.task_id))
        self._changed(task, event.now_s, out)

    def _on_query(self, event: TaskQuery, out: list[Output]) -> None:
        counts = dict(self.book.counts)
        counts.update(self.book.open_counts())
        if event.task_id:
            task = self.book.get(event.task_id)
            error = "" if task is not None else f"no task {event.task_id!r}"
            out.append(TaskRows(tasks=() if task is None else (task,), counts=counts, error=error))
            return
        found = self.book.query(state=event.state, agent=event.agent, limit=event.limit)
        out.append(TaskRows(tasks=tuple(found), counts=counts))

    def _on_joined(self, event: AgentJoined, out: list[Output]) -> None:
        d = self.dispatcher
        if event.agent_id in d.agents:
            return
        why = ""
        if not self.serving:
            why = "this host runs a batch of missions: agents join before it starts"
        elif event.agent_type and self.type_of and event.agent_type not in set(self.type_of.values()) | {""}:
            why = f"agent type {event.agent_type!r} is not one this layout was built for"
        elif not self.layout.an.contains(event.x_m, event.y_m):
            why = f"its start pose ({event.x_m:.2f}, {event.y_m:.2f}) is outside the area of navigation"
        if not why:
            try:
                self._send(d.add_agent(event.agent_id, (event.x_m, event.y_m), event.now_s), out)
            except ValueError as error:
                why = str(error)
        if why:
            out.append(Note(text=f"{event.agent_id} refused: {why}", level="WARN", t_s=event.now_s, progress=True))
            out.append(AgentRetired(agent_id=event.agent_id, reason=f"refused: {why}"))
            return
        same_type = next((a for a, t in self.type_of.items() if t == event.agent_type and a in self.radii_m), None)
        if same_type is not None:
            self.radii_m[event.agent_id] = self.radii_m[same_type]
        self.type_of[event.agent_id] = event.agent_type
        text = f"{event.agent_id} joined at ({event.x_m:.1f}, {event.y_m:.1f}): {len(d.agents)} agents"
        out.append(Note(text=text, level="INFO", t_s=event.now_s, progress=True))
        out.append(StateChanged())

    def _on_dismissed(self, event: AgentDismissed, out: list[Output]) -> None:
        agent = self.dispatcher.agents.get(event.agent_id)
        if agent is None:
            out.append(TaskAnswer(error=f"no agent {event.agent_id!r} in this fleet"))
            return
        if agent.status in FINAL or agent.dismissed:
            out.append(TaskAnswer(error=f"agent {event.agent_id} is out of service already ({agent.status})"))
            return
        self.dispatcher.dismiss(event.agent_id, event.now_s)
        for task in self.book.open_tasks():  # tasks pinned to it and not started: failed
            if task.assign_to == event.agent_id and task.state == TaskState.QUEUED:
                failed = self.book.fail(task.task_id, f"{event.agent_id} was dismissed", event.now_s)
                self._changed(failed, event.now_s, out)
        text = f"{event.agent_id} dismissed: out of service after its current task"
        out.append(Note(text=text, level="INFO", t_s=event.now_s, progress=True))
        out.append(TaskAnswer())
        out.append(StateChanged())

    def _serve(self, now_s: float, out: list[Output], *, assign: bool) -> None:
        d = self.dispatcher
        for progress in d.task_events:
            if progress.kind == "retired":
                out.append(AgentRetired(agent_id=progress.agent_id, reason="dismissed"))
                text = f"{progress.agent_id} retired at {progress.segment}"
                out.append(Note(text=text, level="INFO", t_s=now_s, progress=True))
                continue
            task = self.book.get(progress.task_id)
            if task is None or task.state not in (TaskState.ASSIGNED, TaskState.ACTIVE):
                continue  # cancelled on the way
            task = self.book.reached(task.task_id, now_s)
            self._changed(task, now_s, out)
            if task.state == TaskState.DONE:
                text = f"task {task.task_id} done by {task.agent} ({len(task.stops)} stop(s))"
                out.append(Note(text=text, level="INFO", t_s=now_s, progress=True))
        d.task_events.clear()
        if d.pending:
            self._send(d.pending, out)
            d.pending.clear()
        for agent_id, agent in d.agents.items():  # lost or stuck with a task: it goes back
            if agent.task_id and agent.status in (AgentStatus.LOST, AgentStatus.STUCK):
                task = self.book.get(agent.task_id)
                agent.task_id, agent.stops = "", []
                if task is not None and task.state in (TaskState.ASSIGNED, TaskState.ACTIVE):
                    self._changed(self.book.requeue(task.task_id, f"{agent_id} {agent.status}"), now_s, out)
        if assign:
            self._assign(now_s, out)
        archived = self.book.take_archive()
        if archived:
            for task in archived:
                self.task_types.pop(task.task_id, None)
            out.append(TasksArchived(tasks=tuple(archived)))

    def _assign(self, now_s: float, out: list[Output]) -> None:
        """Ready tasks to idle agents. Pinned tasks first (to their agent, when it is idle); then,
        among the `ASSIGN_WINDOW` oldest ready tasks of the highest ready priority, the pairs
        (task, idle agent) one at a time by the assignment rule."""
        d = self.dispatcher
        ready = self.book.ready(now_s)
        if not ready:
            return
        idle = {a.agent_id: a for a in d.idle_agents()}
        # a task whose first stop another agent is bound for (or waits on) is left queued for now: its
        # agent would wait for the stop wherever it stands, maybe on a lane others need (a jam)
        busy = (AgentStatus.MOVING, AgentStatus.WAITING)
        bound = {a.goal for a in d.agents.values() if a.task_id and a.status in busy}
        bound |= {a.stops[0] for a in d.agents.values() if a.stops}
        window: list[Task] = []  # the oldest ASSIGN_WINDOW unpinned tasks of the top priority, stop free
        top: int | None = None
        for task in ready:
            first = task.stops[task.stop_index]
            if task.assign_to:
                pinned = d.agents.get(task.assign_to)
                if pinned is None or pinned.status in FINAL:
                    why = f"its agent {task.assign_to} is {'gone' if pinned is None else pinned.status}"
                    self._changed(self.book.fail(task.task_id, why, now_s), now_s, out)
                elif task.assign_to in idle and self._reaches(task.assign_to, [first]):
                    self._give(task, idle.pop(task.assign_to), now_s, out)
                continue
            top = task.priority if top is None else top
            if len(window) >= ASSIGN_WINDOW or task.priority != top or first in bound:
                continue  # (the rest of a long queue is not looked at: a tick stays short)
            if not any(self._reaches(a, [first]) for a in self._candidates(self.task_types.get(task.task_id, ""))):
                self._changed(self.book.fail(task.task_id, f"unreachable: {first}", now_s), now_s, out)
            else:
                window.append(task)
        for _ in range(ASSIGN_PER_TICK):
            if not window or not idle:
                break
            pair = self._choose(window, list(idle.values()), now_s)
            if pair is None:
                break
            task, agent = pair
            window.remove(task)
            del idle[agent.agent_id]
            self._give(task, agent, now_s, out)

    def _give(self, task: Task, agent: Any, now_s: float, out: list[Output]) -> None:
        task = self.book.assign(task.task_id, agent.agent_id, now_s)
        self._send(self.dispatcher.assign(agent.agent_id, task.task_id, self.book.remaining_stops(task), now_s), out)
        self._changed(task, now_s, out)

    def _choose(self, window: list[Task], idle: list[Any], now_s: float) -> tuple[Task, Any] | None:
        """The assignment rule (module docstring): first-idle gives the oldest task to the agent
        idle the longest; arrival gives the pair with the earliest planned arrival at the task's
        first stop (pairs ranked by lane-graph time, the best `ASSIGN_SHORTLIST` planned by SIPP
        on the table)."""
        d = self.dispatcher
        pairs = [
            (task, a) for task in window for a in idle
            if self.task_types.get(task.task_id, "") in ("", self.type_of.get(a.agent_id, ""))
            and self._reaches(a.agent_id, [task.stops[task.stop_index]])
        ]  # fmt: skip
        if not pairs:
            return None
        if self.assignment == "first-idle":
            return min(pairs, key=lambda p: (p[0].serial, p[1].idle_since_s, p[1].agent_id))
        speed = self.params.speed_mps
        t0 = now_s + d.start_margin_s

        def rough(pair: tuple[Task, Any]) -> float:
            task, a = pair
            h = d.heuristics.get(task.stops[task.stop_index], speed)
            if a.status == AgentStatus.MOVING and a.dispatch is not None:
                return float(a.dispatch.times_s[-1]) + h.get(a.goal, math.inf)
            return t0 + h.get(a.segment, math.inf)

        ranked = sorted(pairs, key=lambda p: (rough(p), p[0].serial, p[1].agent_id))[:ASSIGN_SHORTLIST]
        best, best_t = ranked[0], math.inf
        for task, a in ranked:
            first = task.stops[task.stop_index]
            if a.segment == first and a.status != AgentStatus.MOVING:
                return task, a
            if a.status == AgentStatus.MOVING:
                t = rough((task, a))
            else:
                self.assign_estimates += 1
                plan = plan_sipp(
                    d.lanes, d.table, agent_id=a.agent_id, start=a.segment, goal=first, t_start_s=t0, speed=speed,
                    heuristics=d.heuristics, max_expansions=ASSIGN_EXPANSIONS,
                )  # fmt: skip
                t = math.inf if plan is None else plan.arrival_s
            if t < best_t:
                best, best_t = (task, a), t
        return best

    # -- transitions ---------------------------------------------------------------------------
    def _on_state(self, state: StateArrived, out: list[Output]) -> None:
        d = self.dispatcher
        agent = d.agents.get(state.agent_id)
        if agent is None:
            return
        self.state_msgs += 1
        track = self.reported.setdefault(state.agent_id, ReportedTrack())
        if track.t_s and state.t_s <= track.t_s[-1]:
            return
        on_plan = agent.dispatch is not None and state.plan_id == agent.dispatch.plan_id
        if on_plan and state.mode == "parked" and agent.dispatch is not None and agent.status == AgentStatus.MOVING:
            # issue 10: credit an arrival only when the reported track is consistent with the plan
            # (position, time, continuity); a refused claim is counted and kept off the track
            end = agent.dispatch.points_m[-1]
            previous = Report(t_s=track.t_s[-1], x_m=track.x_m[-1], y_m=track.y_m[-1]) if track.t_s else None
            refused = check_arrival(
                self.arrival_limits, plan_end_s=float(agent.dispatch.times_s[-1]),
                plan_end_xy=(float(end[0]), float(end[1])), t_s=state.t_s, x_m=state.x_m, y_m=state.y_m,
                previous=previous,
            )  # fmt: skip
            if refused is not None:
                key = (refused, state.agent_id)
                self.refused[key] = self.refused.get(key, 0) + 1
                if self.refused[key] <= 3:
                    text = f"{state.agent_id}: arrival on {state.plan_id} not credited ({refused})"
                    out.append(Note(text=text, level="WARN", t_s=state.now_s))
                if refused != ARRIVAL_UNSEEN:
                    return
                # the first report after a host restart: on the track, credited from the next one
                track.t_s.append(state.t_s)
                track.x_m.append(state.x_m)
                track.y_m.append(state.y_m)
                track.plan_id.append(state.plan_id)
                track.plan_t_s.append(math.nan)
                return
        plan_t = math.nan
        lateness = 0.0
        stopped_off = False
        if on_plan and state.mode != "parked":
            match = d.match(state.agent_id, (state.x_m, state.y_m), state.t_s)
            if match is not None and match.distance_m > ON_PLAN_M:
                # off its plan's path: it stopped where a plan reached it that it could not join
                # (`execution.start_offset_s`); two reports in a row at one place say so (one alone,
                # a stray or forged report, does not move what the table holds for it)
                before = self._off_plan.get(state.agent_id)
                here = (state.plan_id, state.x_m, state.y_m)
                stopped_off = (
                    before is not None and before[0] == here[0] and math.dist(before[1:], here[1:]) <= ON_PLAN_M
                )
                self._off_plan[state.agent_id] = here
            elif match is not None:
                self._off_plan.pop(state.agent_id, None)
                lateness = match.lateness_s
                plan_t = state.t_s - lateness
        track.t_s.append(state.t_s)
        track.x_m.append(state.x_m)
        track.y_m.append(state.y_m)
        track.plan_id.append(state.plan_id)
        track.plan_t_s.append(plan_t)
        if not on_plan:
            # still on an older plan: the new one is on its way -- unless it was lost on the way
            # (issue 10: a plan sent while the agent's link was coming back after an outage never
            # arrives): after RESEND_AFTER reports on an older plan, the current one goes again
            if agent.dispatch is not None:
                stale = self._stale_reports[state.agent_id] = self._stale_reports.get(state.agent_id, 0) + 1
                if stale % RESEND_AFTER == 0:
                    out.append(PlanToSend(dispatch=agent.dispatch))
            return
        self._stale_reports.pop(state.agent_id, None)
        dispatch = agent.dispatch
        if (
            dispatch is not None and dispatch.from_rest and self._start_seen.get(state.agent_id) != dispatch.plan_id
            and state.t_s >= motion_start_s(dispatch.times_s, dispatch.points_m)
        ):  # fmt: skip
            self._start_seen[state.agent_id] = dispatch.plan_id
            d.observe_start(lateness, dispatch.start_margin_s)  # it reached its robot late: the margin was short
        if state.mode == "parked":
            before = d.missions_completed
            self._send(d.on_arrived(state.agent_id, state.plan_id, state.now_s), out)
            out.append(StateChanged())
            if d.missions_completed > before and not self.serving:
                total = self.params.missions_per_agent * len(d.agents)
                text = f"mission {d.missions_completed}/{total}: {state.agent_id} docked at {agent.segment}"
                out.append(Note(text=text, level="INFO", t_s=state.now_s, progress=True))
            return
        if stopped_off:
            self._off_plan.pop(state.agent_id, None)
            self.stopped_off += 1
            replanned = d.on_off_plan(state.agent_id, (state.x_m, state.y_m), state.now_s)
            others = len(replanned) - 1
            text = f"{state.agent_id} stopped off its plan: held where it stands, re-planned {others} other(s)"
            out.append(Note(text=text, level="WARN", t_s=state.now_s, progress=True))
            self._send(replanned, out)
            out.append(StateChanged())
            return
        if lateness > self.params.slack_s:
            replanned = d.on_late(state.agent_id, (state.x_m, state.y_m), state.now_s, lateness_s=lateness)
            text = f"{state.agent_id} is {lateness:.1f} s late: re-planned it and {max(len(replanned) - 1, 0)} other(s)"
            out.append(Note(text=text, level="WARN", t_s=state.now_s, progress=True))
            self._send(replanned, out)
            out.append(StateChanged())

    def _on_withheld(self, events: Sequence[PlanWithheld], out: list[Output]) -> None:
        """Plans that would have reached their robots late were not sent: the margin learns from
        them; each agent keeps the segment it stands on and is planned again
        (`Dispatcher.withhold`), or, if it does not stand where its plan begins, the plan goes as it
        is. All of one turn's are stood back first (`Dispatcher.stand_back`), then planned again
        one by one (measured with 300 robots: one by one, a robot could not hold the dock it stood
        on, as another plan of the same turn, itself held back an instant later, had reserved it;
        the robot stood there unheld, and a third one was sent in)."""
        d = self.dispatcher
        held: list[PlanWithheld] = []
        for event in events:
            agent = d.agents.get(event.agent_id)
            plan = None if agent is None else agent.dispatch
            if plan is None or plan.plan_id != event.plan_id:
                continue  # gone, or replaced since: the newer one went its own way
            d.observe_start(event.late_s, plan.start_margin_s)
            track = self.reported.get(event.agent_id)
            head = (float(plan.points_m[0, 0]), float(plan.points_m[0, 1]))
            here = (track.x_m[-1], track.y_m[-1]) if track is not None and track.x_m else head
            # held back only if the agent really stands where the plan begins (its last report)
            at_head = math.hypot(here[0] - head[0], here[1] - head[1]) <= WITHHOLD_AT_HEAD_M
            if at_head and d.can_withhold(event.agent_id, event.plan_id):
                held.append(event)
            else:
                out.append(PlanToSend(dispatch=plan, as_is=True))
        d.stand_back([(e.agent_id, e.plan_id) for e in held])
        for event in held:
            again = d.withhold(event.agent_id, event.plan_id, event.now_s)
            if again is None:
                continue  # (a stood-back agent cannot be cut: nothing replaced its plan)
            self.withheld += 1
            text = f"{event.agent_id}: {event.plan_id} would have arrived {event.late_s:.1f} s late: planned again"
            out.append(Note(text=text, level="INFO", t_s=event.now_s))
            self._send(again, out)
        if held:
            out.append(StateChanged())

    def _on_resumed(self, event: Resumed, out: list[Output]) -> None:
        """A restarted host: every agent with a plan is held where it reports it stands, then all are
        planned again against each other (`Dispatcher.hold_where_it_is`); agents that sent no report
        keep their plans (the presence check deals with them)."""
        d = self.dispatcher
        held = 0
        for agent_id in sorted(event.positions):
            if agent_id not in d.agents:
                continue
            hold = d.hold_where_it_is(agent_id, event.positions[agent_id], event.now_s)
            if hold is not None:
                held += 1
                self._send([hold], out)
        text = f"resumed: {held} agent(s) held where they stand, planned again from there"
        out.append(Note(text=text, level="WARN", t_s=event.now_s, progress=True))
        self._send(d.retry(event.now_s), out)
        out.append(StateChanged())

    def _on_disconnected(self, event: AgentDisconnected, out: list[Output]) -> None:
        """Issue 10: a disconnected agent may stand anywhere on its current segment (a frozen or cut
        off robot stops; agents hold position when they lose the host): its segment is held until it
        is back or lost, and the agents due to enter that zone are re-planned around it."""
        agent = self.dispatcher.agents.get(event.agent_id)
        if agent is None or agent.status != AgentStatus.MOVING:
            return  # parked, waiting or done: it holds its segment already
        replanned = self.dispatcher.on_disconnected(event.agent_id, event.now_s)
        if replanned:
            text = f"{event.agent_id} disconnected: its segment is held, {len(replanned)} agent(s) re-planned"
            out.append(Note(text=text, level="WARN", t_s=event.now_s, progress=True))
        self._send(replanned, out)
        out.append(StateChanged())

    def _on_reconnected(self, event: AgentReconnected, out: list[Output]) -> None:
        """Back within the grace period: planned again from the segment it held (its old plan's
        future windows were given up when it was disconnected)."""
        if event.agent_id not in self.dispatcher.disconnected:
            return
        replanned = self.dispatcher.on_reconnected(event.agent_id, event.now_s)
        text = f"{event.agent_id} reconnected: planned again from its held segment ({len(replanned)} plan(s) sent)"
        out.append(Note(text=text, level="WARN", t_s=event.now_s, progress=True))
        self._send(replanned, out)
        out.append(StateChanged())

    def _on_lost(self, event: AgentLost, out: list[Output]) -> None:
        agent = self.dispatcher.agents.get(event.agent_id)
        if agent is None or agent.status in (AgentStatus.LOST, AgentStatus.DONE):
            return
        replanned = self.dispatcher.on_lost(event.agent_id, event.now_s)
        text = f"{event.agent_id} lost: held as an obstacle, {len(replanned)} agent(s) re-planned"
        out.append(Note(text=text, level="ERROR", t_s=event.now_s, progress=True))
        self._send(replanned, out)
        out.append(StateChanged())

    def _on_tick(self, now_s: float, out: list[Output]) -> None:
        if not self.started:
            return
        sent = self.dispatcher.retry(now_s)
        self._send(sent, out)
        table = self.dispatcher.table
        before = table.version
        self.dispatcher.expire(now_s - self.expire_after_s)
        table.trim_log(table.version)
        if sent or table.version != before:
            out.append(StateChanged())

    # -- the rolling verdict (serving) -----------------------------------------------------------
    def _verdict_now(self, now_s: float) -> tuple[list[Conflict], float]:
        d = self.dispatcher
        motion = self.executed_trajectories()
        radii = {a: self.radii_m.get(a, self.robot_radius_m) for a in d.agents}
        real = {a: Trajectory(t_s=t, xy_m=p, parked=False, waiting_before=False) for a, (t, p) in motion.items()}
        conflicts = validate(
            d.executed_windows(now_s), conflicting=self.layout.lanes.conflicting, trajectories=real, radii_m=radii
        )
        separation = min_separation({a: (t, p[:, 0], p[:, 1]) for a, (t, p) in motion.items()}, radii)
        return conflicts, separation.margin_m

    def _count(self, conflicts: Sequence[Conflict]) -> int:
        """Conflicts not counted before (a rolling verdict's windows overlap); adds them."""
        new = 0
        for c in conflicts:
            a, b = sorted((c.agent_a, c.agent_b))
            key = (str(c.kind), a, b, round(c.t_s, 0))
            if key not in self._conflict_keys:
                self._conflict_keys.add(key)
                new += 1
                if len(self._conflicts_seen) < 10:
                    self._conflicts_seen.append(c)
        return new

    def _rolling_verdict(self, now_s: float, out: list[Output]) -> None:
        """A service runs for days: every VERDICT_EVERY_S the validator checks what was retained
        (the executed windows and motion since the last cut, and VERDICT_KEEP_S before it, so
        nothing crossing the cut goes unchecked), its findings are kept (counted once), and what
        ended before now − VERDICT_KEEP_S is dropped: memory and the stored history stay flat."""
        self._drain(out, now_s, check_end=False)  # every history row is out before rows are cut
        conflicts, margin = self._verdict_now(now_s)
        if self._count(conflicts):
            out.append(Note(text=f"validator: {len(self._conflict_keys)} conflict(s) so far", level="ERROR",
                            t_s=now_s, progress=True))  # fmt: skip
        self._min_margin_m = min(self._min_margin_m, margin)
        self._verdict_at_s = now_s
        cutoff = now_s - VERDICT_KEEP_S
        d = self.dispatcher
        kept = [r for r in d.history if r.t_out_s >= cutoff]
        self._history_sent -= len(d.history) - len(kept)
        d.history = kept
        for agent_id, parts in d.tracks.items():
            d.tracks[agent_id] = [(t, p) for t, p in parts if len(t) and float(t[-1]) >= cutoff]
        referenced = {a.dispatch.plan_id for a in d.agents.values() if a.dispatch is not None}
        for track in self.reported.values():
            first = next((i for i, t in enumerate(track.t_s) if t >= cutoff), len(track.t_s))
            first = max(first - 1, 0)  # one report before the cut: the motion stays continuous
            if first:
                for name in ("t_s", "x_m", "y_m", "plan_id", "plan_t_s"):
                    del getattr(track, name)[:first]
            referenced.update(track.plan_id)
        self.plans = {k: v for k, v in self.plans.items() if k in referenced}
        out.append(HistoryTrimmed(before_s=cutoff))

    def _send(self, dispatches: list[Dispatch], out: list[Output]) -> None:
        for dispatch in dispatches:
            self.plans[dispatch.plan_id] = (dispatch.times_s, dispatch.points_m)
            out.append(PlanToSend(dispatch=dispatch))

    def _drain(self, out: list[Output], now_s: float, *, check_end: bool) -> None:
        """New executed history and dispatcher events become outputs; the end is announced once."""
        d = self.dispatcher
        if len(d.history) > self._history_sent:
            out.append(HistoryAppended(rows=tuple(d.history[self._history_sent :])))
            self._history_sent = len(d.history)
        for text in d.events:
            out.append(Note(text=text, level="INFO", t_s=now_s))
        d.events.clear()  # handed out: a service that runs for days keeps none of them
        if check_end and not self._finished_said and self.finished:
            self._finished_said = True
            out.append(MissionFinished(now_s=now_s))

    # -- verdict -------------------------------------------------------------------------------
    def executed_trajectories(self) -> dict[str, tuple[Points, Points]]:
        """Every agent's executed motion: its reports, along its plans in between (module docstring)."""
        found: dict[str, tuple[Points, Points]] = {}
        for agent_id, track in self.reported.items():
            if len(track.t_s) < 2:
                continue
            found[agent_id] = executed_motion(
                np.asarray(track.t_s),
                np.column_stack([track.x_m, track.y_m]),
                np.asarray(track.plan_t_s),
                track.plan_id,
                self.plans,
            )
        return found

    def summary(self, now_s: float) -> TrafficSummary:
        d = self.dispatcher
        conflicts, margin = self._verdict_now(now_s)
        n_conflicts, first = len(conflicts), conflicts[:10]
        if self.serving:  # with what the rolling verdict found before (counted once)
            self._count(conflicts)
            n_conflicts, first = len(self._conflict_keys), list(self._conflicts_seen)
            margin = min(margin, self._min_margin_m)
        unfinished = tuple(
            sorted(a for a, agent in d.agents.items() if agent.completed < self.params.missions_per_agent)
        )
        missions, completed = self.params.missions_per_agent * len(d.agents), d.missions_completed
        if self.serving:  # a service's missions are its tasks (open ones at a stop are not a failure)
            missions, completed, unfinished = self.book.serial, self.book.counts[str(TaskState.DONE)], ()
        return TrafficSummary(
            missions=missions,
            missions_completed=completed,
            conflicts=n_conflicts,
            min_separation_margin_m=margin,
            replans=d.replans,
            agents_lost=tuple(sorted(a for a, agent in d.agents.items() if agent.status == AgentStatus.LOST)),
            agents_stuck=tuple(d.stuck),
            agents_unfinished=unfinished,
            state_msgs=self.state_msgs,
            docks=len(self.layout.docks),
            segments=len(self.layout.lanes.segments),
            first_conflicts=tuple(first),
            tasks={**self.book.counts, **self.book.open_counts()} if self.serving else {},
        )

    # -- persistence ---------------------------------------------------------------------------
    def export(self) -> dict[str, Any]:
        """A snapshot of what changes (table and dispatcher, without the executed history, which
        the shell appends as it comes in `HistoryAppended`)."""
        return {
            "table": self.dispatcher.table.export(), "dispatcher": self.dispatcher.export(with_history=False),
            "tasks": self.book.export(), "task_types": dict(self.task_types), "type_of": dict(self.type_of),
        }  # fmt: skip

    def restore(self, document: dict[str, Any], history: Sequence[Any] = ()) -> None:
        self.dispatcher.table = OccupancyTable.import_(document["table"])
        self.dispatcher.restore(document["dispatcher"])
        self.dispatcher.history = list(history)
        if "tasks" in document:
            self.book = TaskBook.restore(document["tasks"])
            self.task_types.update(document.get("task_types", {}))
            self.type_of.update(document.get("type_of", {}))
        self._history_sent = len(self.dispatcher.history)
        for agent in self.dispatcher.agents.values():
            if agent.dispatch is not None:
                self.plans[agent.dispatch.plan_id] = (agent.dispatch.times_s, agent.dispatch.points_m)
        self.started = True

    def current_plans(self) -> list[Dispatch]:
        return [a.dispatch for a in self.dispatcher.agents.values() if a.dispatch is not None]
