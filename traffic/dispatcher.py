"""The dispatcher state machine, pure (DESIGN §3.7-3.8): missions handed out, reserved, re-planned.

**Dispatch.** Every agent first holds the lane segment nearest to where exploration left it
(window to ∞). Missions are handed out one at a time per agent: the goal is a dock no other agent
holds or is heading to (seeded choice); the plan is a SIPP search (`traffic.planner.plan_sipp`) on
the lane graph against the occupancy table from the agent's current segment, reserved atomically,
and timed by `traffic.motion.trajectory_of`. An agent that cannot be planned now (its way is held)
keeps holding its segment and is retried.

**Re-planning** (DESIGN §3.8), all in the table, so the result stays conflict-free by construction:
- *Late* agent L (behind its schedule by more than the slack, measured at the time of its own
  state report, not when the host got round to it) is physically on segment S. Agents due to
  *enter* S (or a segment in conflict with it) after now are its victims: each keeps its plan up
  to the segment before (the pivot, current or ahead of it, never one it has left), and is
  re-planned from it with the same entry time, so its motion is continuous; one that cannot be
  re-planned stops on its pivot. L drives on as late as it is until a plan made now can reach
  it (the start margin): it keeps that way, held in the table (its victims are cut the same way;
  one due there before a plan can reach it is not cut), and is re-planned from the first segment
  it enters after the margin (`on_late`); when that way cannot be held, from S starting now.
- *Lost* agent (liveliness gone): its future windows are released, its current segment is held
  to ∞ as an obstacle, and every agent whose future windows touch that segment is re-planned the
  same way.

**Executed history.** Every window an agent actually held (plans truncated where they were
replaced) is kept, so an independent validator can check what really happened.

Statuses (`AgentStatus`): WAITING (holds a segment, retried), MOVING (on a reserved plan), PARKED
(at a dock between missions), DONE, LOST, STUCK (no free dock reachable, or a deadlock).

**Serving tasks** (issue 11; `MissionParams.missions_per_agent == 0`): goals come from the
agent's task instead of a random dock. An agent with a task drives to its stops in order (each
reached stop is a `TaskProgress` in `task_events`); one without goes to the nearest free dock and
parks there, out of the through lanes, idle until `assign` gives it a task. A stop held by an idle
parked agent is cleared first: that agent is sent to another free dock (`make way`). Agents can
join after the start (`add_agent`: it holds the segment it stands on, the agents due there are
re-planned around it) and be dismissed (`dismiss`: out of service once it has no task and is
parked; it keeps its dock).
"""

from __future__ import annotations

import enum
import heapq
import json
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.density import DensityTracker, lane_groups, trd_penalties
from corridor.traffic.execution import Lateness, match_on_plan
from corridor.traffic.gridlock import GridlockMap, Holds
from corridor.traffic.lanes import LaneGraph
from corridor.traffic.motion import MERGE_TOL_S, motion_start_s, trajectory_of
from corridor.traffic.occupancy import OccupancyTable, Reservation, ReservationConflict, Window
from corridor.traffic.planner import HeuristicCache, plan_sipp

Points = NDArray[np.float64]


class AgentStatus(enum.StrEnum):
    WAITING = "waiting"
    MOVING = "moving"
    PARKED = "parked"
    DONE = "done"
    LOST = "lost"
    STUCK = "stuck"


FINAL = frozenset({AgentStatus.DONE, AgentStatus.LOST, AgentStatus.STUCK})
UNJAM_TRIES = 3  # other docks tried per waiting agent to break a deadlock
ASIDE_PLACES = 48  # waiting places looked at per agent to break a gridlock (nearest first)
ASIDE_TRIES = 3  # of which planned at most (the best ones)
START_SAMPLES = 32  # plans whose start lateness sets the start margin (`Dispatcher.start_margin_s`)
TURNAROUND_SAMPLES = 150  # ticks whose turn-around sets the start margin (30 s of the host's 0.2 s ticks)
START_HEADROOM = 1.25  # the margin is this times the latest plans' worst start lateness
MAX_START_MARGIN_S = 60.0
STANDS_ON_M = 0.05  # an agent this near a segment's middle at the start stands on it (a grid cell)
ACTIVE = frozenset({AgentStatus.MOVING, AgentStatus.WAITING})


@dataclass(frozen=True, slots=True, kw_only=True)
class MissionParams:
    missions_per_agent: int = 3
    speed_mps: float = 1.0
    slack_s: float = 0.5  # late beyond this → re-plan; up to it the table's headway still covers it
    start_margin_s: float = 1.0  # a new plan starts at least this long after it is made (delivery)
    seed: int = 0
    attempts_per_retry: int = 16  # planning attempts per retry call (round robin)
    headway_s: float = 0.5  # between two agents' windows on one segment or two conflicting ones

    @property
    def table_headway_s(self) -> float:
        """The occupancy table's gap between two agents' windows: the bodies' headway plus the
        slack, so an agent late by up to the slack still leaves before the next one is due (a late
        leader on an exclusive segment is otherwise in its follower's window at once)."""
        return self.headway_s + self.slack_s

    max_expansions: int = 200_000  # SIPP states expanded per attempt before it counts as failed
    trd_weight: float = 0.0  # issue 11: eq (19)'s traffic-density term (traffic.density); 0 = off
    trd_horizon_s: float = 60.0  # the density is the lane's share held by others over this horizon


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Dispatch:
    """A plan to send to an agent: its segment windows and its timed trajectory."""

    agent_id: str
    plan_id: str
    mission_index: int
    goal: str
    windows: tuple[Window, ...]
    times_s: Points
    points_m: Points
    # the agent stands where the plan begins (it was waiting or parked, no kept prefix): a plan
    # that would reach it late can be held back and made again (`withhold`)
    from_rest: bool = False
    start_margin_s: float = 0.0  # the start margin it was made with


def late_on_arrival_s(dispatch: Dispatch, arrives_s: float) -> float:
    """How long after its motion began a plan from rest would reach its agent at `arrives_s`
    (≤ 0: in time; 0 for a plan not from rest, or one without motion). The shell holds such a
    plan back (`Dispatcher.withhold`) instead of sending a robot that is late from its first metre."""
    if not dispatch.from_rest:
        return 0.0
    start_s = motion_start_s(dispatch.times_s, dispatch.points_m)
    if start_s >= float(dispatch.times_s[-1]):
        return 0.0  # no motion: nothing to be late for
    return arrives_s - start_s


@dataclass(slots=True)
class _Agent:
    agent_id: str
    status: AgentStatus = AgentStatus.WAITING
    segment: str = ""  # where it is (held) when not moving
    completed: int = 0
    goal: str = ""
    dispatch: Dispatch | None = None
    plan_counter: int = 0
    matched_index: int = 0
    ready_s: float = 0.0  # a waiting agent is retried once it stands on its held segment
    failed_version: int = -1  # table version of its last failed attempt (no change: no retry)
    task_id: str = ""  # serving tasks: the task it works on ("" = idle)
    stops: list[str] = field(default_factory=list)  # the task's stops still to reach
    dismissed: bool = False  # out of service once idle
    idle_since_s: float = 0.0
    aside: bool = False  # its plan goes to a waiting place (gridlock: step aside, vacate), not a mission


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskProgress:
    """A serving agent reached a stop of its task (`kind` "reached"), or a dismissed agent is
    out of service (`kind` "retired")."""

    kind: str
    agent_id: str
    task_id: str
    segment: str


class Dispatcher:
    """Mission state of a fleet on one lane graph and one occupancy table (module docstring)."""

    def __init__(
        self,
        *,
        lanes: LaneGraph,
        table: OccupancyTable,
        docks: Sequence[str],
        agent_ids: Sequence[str],
        params: MissionParams,
    ) -> None:
        if len(docks) < 1:
            raise ValueError("missions need at least one dock")
        self.lanes = lanes
        self.table = table
        self.docks = list(docks)
        self.params = params
        self.agents = {agent_id: _Agent(agent_id) for agent_id in sorted(agent_ids)}
        self.rng = np.random.default_rng(params.seed)
        self.heuristics = HeuristicCache(lanes)
        self.history: list[Reservation] = []
        self.tracks: dict[str, list[tuple[Points, Points]]] = {a: [] for a in self.agents}
        self._recorded_until: dict[str, float] = {}  # history and tracks are recorded up to here
        self.replans = 0
        self.events: list[str] = []
        self._reach_cache: dict[frozenset[str], dict[str, set[str]]] = {}
        self._retry_cursor = 0
        self._unjam_cursor = 0
        self._gridlock_map: GridlockMap | None = None
        self.disconnected: set[str] = set()  # issue 10: silent agents, holding their segment, not planned
        self.serve = params.missions_per_agent == 0  # issue 11: goals come from tasks
        self.task_events: list[TaskProgress] = []  # drained by the controller
        self.pending: list[Dispatch] = []  # plans made on the side (make way), drained by the controller
        self._trd: DensityTracker | None = None  # follows the table's change log (TrD, eq 19)
        self._trd_groups: Mapping[Any, Sequence[str]] | None = None
        self._exported: dict[str, tuple[Dispatch, dict[str, Any]]] = {}  # agent → its plan as last exported
        # where an agent stands off its segment's usual start (stopped late, or after a host
        # restart): its next plan sets off from there (`_plan`)
        self.resume_xy: dict[str, tuple[float, float]] = {}
        self._start_needed: deque[float] = deque(maxlen=START_SAMPLES)  # see `start_margin_s`
        self._turnaround: deque[float] = deque(maxlen=TURNAROUND_SAMPLES)

    # -- bookkeeping ---------------------------------------------------------------------------
    @property
    def start_margin_s(self) -> float:
        """How long after it is made a new plan starts. A plan that reaches its robot after its
        motion began makes the robot late from its first metre, so the margin is measured, not
        assumed: `MissionParams.start_margin_s` (the link) plus `START_HEADROOM` times the
        shell's worst recent turn-around (`observe_turnaround`: its backlog, the core, the
        store), and at least `START_HEADROOM` times what recent late plans needed
        (`observe_start`), all in mission time (a busy host at 20x is 20x later), at most
        `MAX_START_MARGIN_S`; over the last `TURNAROUND_SAMPLES` and `START_SAMPLES` samples."""
        base = self.params.start_margin_s + START_HEADROOM * max(self._turnaround, default=0.0)
        needed = START_HEADROOM * max(self._start_needed, default=0.0)
        return min(max(base, needed), MAX_START_MARGIN_S)

    def observe_turnaround(self, seconds: float) -> None:
        """How long the shell took to act on an input (mission s; 0: not measured)."""
        if math.isfinite(seconds) and seconds > 0.0:
            self._turnaround.append(seconds)

    def observe_start(self, lateness_s: float, margin_s: float) -> None:
        """An agent's lateness on its first report after its plan's motion began (or a plan held
        back as late): a late one needed the margin it was made with (`Dispatch.start_margin_s`,
        not the one in use now: several late plans of one turn must not compound) plus its
        lateness; one in time needed nothing more (so a spike leaves the window after
        `START_SAMPLES` plans in time)."""
        if not (math.isfinite(lateness_s) and math.isfinite(margin_s)):
            return
        self._start_needed.append(margin_s + lateness_s if lateness_s > MERGE_TOL_S else 0.0)

    @property
    def missions_completed(self) -> int:
        return sum(a.completed for a in self.agents.values())

    @property
    def finished(self) -> bool:
        return all(a.status in FINAL for a in self.agents.values())

    @property
    def stuck(self) -> list[str]:
        """Agents that can reach no free dock any more (walled in by agents held forever)."""
        return sorted(a.agent_id for a in self.agents.values() if a.status == AgentStatus.STUCK)

    def _reachable(self, agent: _Agent, start: str) -> set[str]:
        """Segments reachable from `start` avoiding those held forever (by lost, finished or stuck
        agents, and the zones in conflict with them); waiting agents' holds are temporary.
        Cached per set of such holds (it changes only when an agent is lost, done or stuck)."""
        permanent = [a for a in self.agents.values() if a.status in FINAL and a is not agent]
        held: set[str] = set()
        for other in permanent:
            held.update(
                str(r.segment_id) for r in self.table.reservations(agent_id=other.agent_id) if math.isinf(r.t_out_s)
            )
        key = frozenset(held)
        cache = self._reach_cache.get(key)
        if cache is None:
            if len(self._reach_cache) > 64:
                self._reach_cache.clear()
            cache = self._reach_cache[key] = {}
        found = cache.get(start)
        if found is not None:
            return found
        blocked = held | {str(c) for segment in held for c in self.lanes.conflicting(segment)}
        if start in blocked:
            found = {start}  # it stands in a zone that conflicts with a wreck: it cannot leave
        else:
            seen, frontier = {start}, [start]
            successors = self.lanes.successor_ids
            while frontier:
                for nxt in successors(frontier.pop()):
                    if nxt not in seen and nxt not in blocked:
                        seen.add(nxt)
                        frontier.append(nxt)
            found = seen
        cache[start] = found
        return found

    def _hold(self, agent: _Agent, segment: str, t_from_s: float, chain: Sequence[Window] = ()) -> bool:
        """The agent holds `segment` from `t_from_s` to ∞, or the windows of `chain` (the way it
        drives before a new plan can reach it, `on_late`) when they are free; False: not the chain."""
        agent.plan_counter += 1
        plan_id = f"{agent.agent_id}.h{agent.plan_counter}"
        self.table.release_agent(agent.agent_id)
        held = False
        if chain:
            try:
                self.table.reserve_plan(agent.agent_id, plan_id, chain)
                held = True
            except ReservationConflict as conflict:
                self.events.append(f"{agent.agent_id}: cannot hold its way on: {conflict}")
        if not held:
            try:
                self.table.reserve_plan(agent.agent_id, plan_id, [(segment, t_from_s, math.inf)])
            except ReservationConflict as conflict:
                self.events.append(f"{agent.agent_id}: cannot hold {segment}: {conflict}")
        agent.segment = segment
        agent.dispatch = None
        return held

    def _truncate_history(self, agent: _Agent, now_s: float) -> None:
        """Record the part of the agent's current plan that happened before now (windows and
        trajectory) and was not recorded yet: a plan truncated again (a parked agent asked again
        and again) or one that repeats a kept prefix added the same windows and samples each time
        (measured: a parked agent's dock window once more at every attempt to plan it)."""
        if agent.dispatch is None:
            return
        d = agent.dispatch
        since = self._recorded_until.get(agent.agent_id, -math.inf)
        before = (d.times_s < now_s) & (d.times_s > since)
        if before.any():
            self.tracks.setdefault(agent.agent_id, []).append((d.times_s[before], d.points_m[before]))
        for segment, t_in, t_out in agent.dispatch.windows:
            t_from, t_to = max(t_in, since), min(t_out, now_s)
            if t_from < t_to:
                self.history.append(
                    Reservation(
                        segment_id=segment, agent_id=agent.agent_id, plan_id=d.plan_id, t_in_s=t_from, t_out_s=t_to
                    )
                )
        self._recorded_until[agent.agent_id] = max(since, now_s)

    def _free_docks(self, agent: _Agent) -> list[str]:
        taken = {a.goal for a in self.agents.values() if a is not agent and a.status in ACTIVE}
        taken |= {a.segment for a in self.agents.values() if a is not agent and a.status != AgentStatus.MOVING}
        return [d for d in self.docks if d not in taken and d != agent.segment]

    def _plan(
        self,
        agent: _Agent,
        start: str,
        t_start_s: float,
        prefix: Sequence[Window] = (),
        on_start_since_s: float | None = None,
        held_from_s: float | None = None,
    ) -> Dispatch | None:
        """Plan `agent` from `start` at `t_start_s` to its goal; on success its reservations are
        replaced by prefix + plan atomically, on failure the table is left as it was.

        `on_start_since_s`: it enters `start` then (its window there begins then). `held_from_s`:
        it stands on `start` from then until the plan sets off: its window there is held from then,
        and its motion is the plan's (a late robot planned again, `on_late`: planned from the start
        margin on, it had no window where it stood until then, 40-60 s with 300 robots). Where that
        is not free, somebody was let in already: it is planned as before, and the event says so.
        (Not done for every plan from rest: measured in process, the longer windows on the docks
        made more cuts, and 12 conflicts in 7,000 s instead of 1; README, known defects.)

        A robot that stands off the place a plan from `start` begins (`resume_xy`: stopped late,
        or held after a host restart) first drives there: the plan sets off later by that approach
        at the agent's speed (`_approach`)."""
        if not self._may_reach(agent, start, t_start_s):
            return None  # walled in by holds to ∞ that began already: SIPP would search in vain
        xy = None if prefix else self.resume_xy.get(agent.agent_id)
        approach_s = 0.0 if xy is None else math.dist(xy, self.lanes.midpoint(start)) / self.params.speed_mps
        now_s = t_start_s - self.start_margin_s
        t_start_s += approach_s
        plan = plan_sipp(
            self.lanes,
            self.table,
            extra_cost_s=self._density_penalties(agent.agent_id, t_start_s),
            agent_id=agent.agent_id,
            start=start,
            goal=agent.goal,
            t_start_s=t_start_s,
            speed=self.params.speed_mps,
            heuristics=self.heuristics,
            max_expansions=self.params.max_expansions,
        )
        if plan is None:
            return None
        first = plan.windows[0]
        if on_start_since_s is not None and on_start_since_s < first[1]:  # it is (or will be) on `start` earlier
            first = (first[0], on_start_since_s, first[2])
        windows = (*prefix, first, *plan.windows[1:])
        moves = held = windows
        if held_from_s is not None and held_from_s < first[1]:
            held = (*prefix, (first[0], held_from_s, first[2]), *plan.windows[1:])
        from_rest = not prefix and agent.status in (AgentStatus.WAITING, AgentStatus.PARKED)
        agent.plan_counter += 1
        plan_id = f"{agent.agent_id}.m{agent.completed}.p{agent.plan_counter}"
        previous = self.table.reservations(agent_id=agent.agent_id)
        self.table.release_agent(agent.agent_id)
        reserved = self._reserve_first(agent.agent_id, plan_id, (held, moves) if held is not moves else (moves,))
        if reserved is not None and reserved is not held:
            self.events.append(f"{agent.agent_id}: cannot hold {start} until it sets off")
        if reserved is None:  # cannot happen with a correct search: put things back
            by_plan: dict[str, list[Window]] = {}
            for r in previous:
                by_plan.setdefault(r.plan_id, []).append((r.segment_id, r.t_in_s, r.t_out_s))
            for old_id, rows in by_plan.items():
                self.table.reserve_plan(agent.agent_id, old_id, rows)
            return None
        windows = reserved
        times, points = trajectory_of(self.lanes, moves, self.params.speed_mps)
        dispatch = Dispatch(
            agent_id=agent.agent_id,
            plan_id=plan_id,
            mission_index=agent.completed,
            goal=agent.goal,
            windows=windows,
            times_s=times,
            points_m=points,
            from_rest=from_rest,
            start_margin_s=self.start_margin_s,
        )
        agent.dispatch = dispatch
        agent.status = AgentStatus.MOVING
        agent.matched_index = 0
        # whatever plan it gets, the place it stood is stale afterwards (measured in process: kept
        # past a later plan, it sent a robot from a dock it had left long before across the lanes)
        self.resume_xy.pop(agent.agent_id, None)
        if xy is not None:
            dispatch = agent.dispatch = self._approach(dispatch, now_s, xy, approach_s)
        return dispatch

    @staticmethod
    def _approach(dispatch: Dispatch, now_s: float, xy: tuple[float, float], approach_s: float) -> Dispatch:
        """The plan from where the robot stands: it waits at `xy` from now, leaves `approach_s`
        before the plan begins and reaches its first point at its first time (never ahead of it)."""
        if math.dist(xy, dispatch.points_m[0]) < 1e-9:  # it stands where the plan begins
            return dispatch
        t0 = float(dispatch.times_s[0])
        leave_s = max(now_s, t0 - approach_s)
        times = [now_s, leave_s, *dispatch.times_s.tolist()]
        points = [xy, xy, *dispatch.points_m.tolist()]
        keep = [0, *(i for i in range(1, len(times)) if times[i] - times[i - 1] >= MERGE_TOL_S)]
        return replace(
            dispatch, times_s=np.array([times[i] for i in keep]), points_m=np.array([points[i] for i in keep])
        )

    def _density_penalties(self, agent_id: str, t_start_s: float) -> Mapping[str, float] | None:
        """Eq (19)'s TrD term (`params.trd_weight` > 0): a penalty per segment entered, in seconds,
        weight × the density of its lane over `trd_horizon_s` × its traversal time, so that among
        routes of similar length the search takes the one fewer agents use (traffic.density)."""
        p = self.params
        if p.trd_weight <= 0:
            return None
        if self._trd is None or self._trd.table is not self.table:  # a restored table is a new one
            self._trd = DensityTracker(self.table, horizon_s=p.trd_horizon_s)
            self._trd_groups = self._trd_groups or lane_groups(self.lanes, by="lane")
        return trd_penalties(
            self.lanes, self.table, t0_s=t_start_s, horizon_s=p.trd_horizon_s, speed=p.speed_mps,
            weight=p.trd_weight, groups=self._trd_groups, ignore_agent=agent_id, tracker=self._trd,
        )  # fmt: skip

    def _next_mission(self, agent: _Agent, now_s: float) -> Dispatch | None:
        if self.serve:
            return self._next_stop(agent, now_s)
        if agent.completed >= self.params.missions_per_agent:
            agent.status = AgentStatus.DONE
            return None
        if agent.aside:  # a step aside cut short (re-planned around a late agent): it is dropped
            agent.aside = False
            agent.goal = ""
        start = agent.segment
        reachable: set[str] | None = None
        # a mission is a drive to another dock: a goal it stands on is none (it waits there for one)
        needs_goal = agent.status != AgentStatus.WAITING or not agent.goal or agent.goal == start
        if not needs_goal:
            reachable = self._reachable(agent, start)
            needs_goal = agent.goal not in reachable
        if needs_goal:
            free = self._free_docks(agent)
            if not free:  # every dock is taken: wait until the table changes
                agent.status = AgentStatus.WAITING
                agent.failed_version = self.table.version
                return None
            if reachable is None:
                reachable = self._reachable(agent, start)
            choices = [d for d in free if d in reachable]
            if not choices:
                agent.status = AgentStatus.STUCK
                self.events.append(f"{agent.agent_id}: no free dock is reachable from {start}; it stays there")
                self._hold(agent, start, now_s)
                return None
            agent.goal = choices[int(self.rng.integers(len(choices)))]
        dispatch = self._plan(agent, start, now_s + self.start_margin_s)
        if dispatch is None:
            agent.status = AgentStatus.WAITING
            if not self._holds_forever(agent, start):
                self._hold(agent, start, now_s)
            agent.failed_version = self.table.version
        return dispatch

    # -- serving tasks (issue 11) ---------------------------------------------------------------
    def _next_stop(self, agent: _Agent, now_s: float) -> Dispatch | None:
        """Serving: the agent's next goal is its task's next stop, else the nearest free dock
        (parked there it is idle). Waits when the stop is taken; clears it of an idle agent."""
        agent.aside = False
        on_dock = agent.segment in self._dock_set
        while agent.stops and agent.stops[0] == agent.segment and agent.status != AgentStatus.MOVING:
            agent.stops.pop(0)
            self.task_events.append(TaskProgress(kind="reached", agent_id=agent.agent_id, task_id=agent.task_id,
                                                 segment=agent.segment))  # fmt: skip
            if not agent.stops:
                agent.task_id = ""
                agent.idle_since_s = now_s
        start = agent.segment
        if agent.stops:
            goal = agent.stops[0]
            if goal not in self._free_docks(agent):
                sitter = next(
                    (a for a in self.agents.values()
                     if a is not agent and a.segment == goal and a.status == AgentStatus.PARKED and not a.stops),
                    None,
                )  # fmt: skip
                if sitter is not None:  # an idle agent parked on the stop: it makes way
                    moved = self._park_elsewhere(sitter, now_s)
                    if moved is not None:
                        self.pending.append(moved)
                elif on_dock and any(a is not agent and a.stops and a.stops[0] == start for a in self.agents.values()):
                    # it sits on a stop another agent waits for, and waits for a taken one itself:
                    # it waits on another free dock instead (no circle of agents waiting on each other's docks)
                    goal = self._parking_for(agent, start)
                    if goal is not None:
                        agent.goal = goal
                        dispatch = self._plan(agent, start, now_s + self.start_margin_s)
                        if dispatch is not None:
                            self.events.append(f"{agent.agent_id}: makes way at {start}, waits at {goal}")
                            return dispatch
                self._wait(agent, start, now_s)
                agent.failed_version = -1  # its stop may be free at any time (no table change): retried, cheaply
                return None
        elif on_dock:
            if agent.dismissed:
                agent.status = AgentStatus.DONE  # it keeps holding its dock
                self.task_events.append(TaskProgress(kind="retired", agent_id=agent.agent_id, task_id="",
                                                     segment=agent.segment))  # fmt: skip
                return None
            agent.status = AgentStatus.PARKED
            if not self._holds_forever(agent, start):
                self._hold(agent, start, now_s)
            return None
        else:
            goal = self._parking_for(agent, start)
            if goal is None:
                if not self._free_docks(agent):
                    return self._wait(agent, start, now_s)
                agent.status = AgentStatus.STUCK
                self.events.append(f"{agent.agent_id}: no free dock is reachable from {start}; it stays there")
                self._hold(agent, start, now_s)
                return None
        if goal not in self._reachable(agent, start):
            return self._wait(agent, start, now_s)  # the controller fails or re-queues the task
        agent.goal = goal
        dispatch = self._plan(agent, start, now_s + self.start_margin_s)
        if dispatch is None:
            return self._wait(agent, start, now_s)
        return dispatch

    def _wait(self, agent: _Agent, start: str, now_s: float) -> None:
        agent.status = AgentStatus.WAITING
        if not self._holds_forever(agent, start):
            self._hold(agent, start, now_s)
        agent.failed_version = self.table.version
        return None

    @property
    def _dock_set(self) -> set[str]:
        found = getattr(self, "_docks_cached", None)
        if found is None:
            found = self._docks_cached = set(self.docks)
        return found

    def _parking_for(self, agent: _Agent, start: str) -> str | None:
        """The free dock reachable from `start` nearest to it (straight line), or None."""
        reachable = self._reachable(agent, start)
        choices = [d for d in self._free_docks(agent) if d in reachable]
        if not choices:
            return None
        x, y = self.lanes.midpoint(start)
        return min(choices, key=lambda d: (math.dist((x, y), self.lanes.midpoint(d)), d))

    def _park_elsewhere(self, agent: _Agent, now_s: float) -> Dispatch | None:
        """Send an idle parked agent to another free dock (it makes way for a task's stop)."""
        goal = self._parking_for(agent, agent.segment)
        if goal is None:
            return None
        agent.goal = goal
        self._truncate_history(agent, now_s)
        dispatch = self._plan(agent, agent.segment, now_s + self.start_margin_s)
        if dispatch is None:
            agent.status = AgentStatus.PARKED
        else:
            self.events.append(f"{agent.agent_id}: makes way at {agent.segment}, parks at {goal}")
        return dispatch

    def idle_agents(self) -> list[_Agent]:
        """Agents without a task that can take one (parked or waiting, connected, in service)."""
        return [
            a for a in self.agents.values()
            if not a.task_id and not a.dismissed and a.agent_id not in self.disconnected
            and a.status in (AgentStatus.PARKED, AgentStatus.WAITING, AgentStatus.MOVING)
        ]  # fmt: skip

    def assign(self, agent_id: str, task_id: str, stops: Sequence[str], now_s: float) -> list[Dispatch]:
        """Give an idle agent a task: parked, it leaves now; waiting, on its next retry; moving (to a
        parking dock), once it is there."""
        agent = self.agents[agent_id]
        agent.task_id = task_id
        agent.stops = list(stops)
        if agent.status == AgentStatus.PARKED:
            self._truncate_history(agent, now_s)
            dispatch = self._next_mission(agent, now_s)
            return [] if dispatch is None else [dispatch]
        if agent.status == AgentStatus.WAITING:
            agent.failed_version = -1
        return []

    def unassign(self, agent_id: str) -> None:
        """Its task is gone (cancelled): it finishes the drive it is on, then is idle."""
        agent = self.agents[agent_id]
        agent.task_id = ""
        agent.stops = []
        if agent.status == AgentStatus.WAITING:
            agent.failed_version = -1

    def add_agent(self, agent_id: str, position: tuple[float, float], now_s: float) -> list[Dispatch]:
        """An agent that joins after the start: it holds the free lane segment nearest to it (the
        agents due there are re-planned around it), then goes to park like the others."""
        if agent_id in self.agents:
            return []
        agent = self.agents[agent_id] = _Agent(agent_id, idle_since_s=now_s)
        self.tracks[agent_id] = []
        held_forever = {str(r.segment_id) for r in self.table.held_forever()}
        lane_ids = [s for s, seg in self.lanes.segments.items() if seg.kind == "lane" and s not in held_forever]
        if not lane_ids:
            raise ValueError("no free lane segment to admit the agent on")
        x, y = position
        segment = min(lane_ids, key=lambda s: math.dist((x, y), self.lanes.midpoint(s)))
        self.events.append(f"{agent_id}: joined on {segment}")
        sent, _ = self._blocked(agent, segment, now_s)
        agent.status = AgentStatus.WAITING
        agent.ready_s = now_s
        agent.failed_version = -1
        return sent

    def dismiss(self, agent_id: str, now_s: float) -> None:
        """Out of service after its current task: parked without a task, it is done."""
        agent = self.agents[agent_id]
        agent.dismissed = True
        if agent.status == AgentStatus.PARKED and not agent.stops:
            self._next_mission(agent, now_s)
        elif agent.status == AgentStatus.WAITING:
            agent.failed_version = -1

    def _may_reach(self, agent: _Agent, start: str, t_start_s: float) -> bool:
        """A quick necessary condition for a plan: the goal is reachable from `start` avoiding the
        segments other agents hold to ∞ from `t_start_s` or earlier (and the zones in conflict
        with them), which nobody can pass any more. A failing SIPP search costs up to
        `max_expansions` states; this costs one graph search."""
        held = {
            str(r.segment_id)
            for r in self.table.held_forever()
            if r.t_in_s <= t_start_s and r.agent_id != agent.agent_id
        }
        blocked = held | {str(c) for segment in held for c in self.lanes.conflicting(segment)}
        if start in blocked:
            return False
        goal = agent.goal
        # best first by the time to the goal (the search's own heuristic, cached): a way that is
        # open is found along it, not after most of the map (measured in process, 100 agents on
        # the grid warehouse for 600 s: 2-3 % less wall time than a depth-first search)
        to_goal = self.heuristics.get(goal, self.params.speed_mps)
        if start not in to_goal:
            return False
        seen, frontier = {start}, [(to_goal[start], start)]
        successors = self.lanes.successor_ids
        while frontier:
            _, current = heapq.heappop(frontier)
            if current == goal:
                return True
            for nxt in successors(current):
                if nxt not in seen and nxt not in blocked:
                    seen.add(nxt)
                    left = to_goal.get(nxt)
                    if left is not None:  # (none: the goal cannot be reached from there at all)
                        heapq.heappush(frontier, (left, nxt))
        return False

    def _holds_forever(self, agent: _Agent, segment: str) -> bool:
        return any(
            str(r.segment_id) == segment and math.isinf(r.t_out_s)
            for r in self.table.reservations(agent_id=agent.agent_id)
        )

    # -- events ----------------------------------------------------------------------------------
    def start(self, positions: Mapping[str, tuple[float, float]], now_s: float) -> list[Dispatch]:
        """Hold every agent's nearest free lane segment, or the segment it stands on (a grid cell of
        any kind: a junction, a dock), then hand out the first missions. Its first plan begins
        on the segment it stands on: a robot placed on a segment other than its own would be sent
        from where it is not (measured: 300 robots on a one-cell-aisle grid, those on junction cells were given
        plans from the next lane cell and jumped 1 m onto it). One beside its segment's middle is
        still sent from the middle: a straight drive there from its start pose (`resume_xy`) cut
        wall corners on explored maps (measured: 0.02 m and 0.16 m into a true obstacle), and an
        approach planned in the AN is not built."""
        ids = list(self.lanes.segments)
        middles = np.array([self.lanes.midpoint(s) for s in ids], dtype=np.float64).reshape(-1, 2)
        lane = np.array([self.lanes.segments[s].kind == "lane" for s in ids], dtype=np.bool_)
        free = np.ones(len(ids), dtype=np.bool_)
        for agent_id, agent in self.agents.items():
            x, y = positions[agent_id]
            distance = np.where(free, np.hypot(middles[:, 0] - x, middles[:, 1] - y), np.inf)
            here = int(np.argmin(distance))
            if distance[here] > STANDS_ON_M:  # on no segment's middle: the nearest lane
                here = int(np.argmin(np.where(lane, distance, np.inf)))
            free[here] = False
            agent.segment = ids[here]
            self._hold(agent, ids[here], now_s)
        return self.retry(now_s)

    def expire(self, now_s: float) -> None:
        """Windows that ended before `now_s` leave the table. That frees nobody's way, so agents
        whose last attempt failed on the table before are not retried because of it."""
        before = self.table.version
        self.table.expire(now_s)
        if self.table.version != before:
            for agent in self.agents.values():
                if agent.failed_version == before:
                    agent.failed_version = self.table.version

    def retry(self, now_s: float) -> list[Dispatch]:
        """Give waiting agents a mission if their way is free now: at most
        `params.attempts_per_retry` planning attempts per call, round robin over the fleet (a
        large fleet's attempts are spread over calls instead of stalling one)."""
        sent = []
        order = list(self.agents.values())
        start = self._retry_cursor % max(len(order), 1)
        attempts = 0
        for agent in order[start:] + order[:start]:
            if attempts >= self.params.attempts_per_retry:
                break
            if (
                agent.status == AgentStatus.WAITING
                and agent.agent_id not in self.disconnected
                and now_s >= agent.ready_s
                and agent.failed_version != self.table.version
            ):
                attempts += 1
                self._retry_cursor = (order.index(agent) + 1) % len(order)
                if agent.dispatch is not None:  # a stop-before plan: it is on its way to the pivot
                    self._truncate_history(agent, now_s)
                dispatch = self._next_mission(agent, now_s)  # from where it stands (`_plan`)
                if dispatch is not None:
                    sent.append(dispatch)
        active = [a for a in self.agents.values() if a.status not in FINAL]
        waiting = [a for a in active if a.status == AgentStatus.WAITING]
        if (
            waiting  # (a fleet of idle parked agents is no deadlock)
            and not sent
            and not self.disconnected  # a disconnected agent may come back: not a deadlock yet
            and all(self._stands_still(a, now_s) for a in active)
        ):
            # nobody moves and nothing can change: every one of them waits for another (deadlock).
            # First try to break the circle: a waiting agent takes another free dock as its goal
            # (a detour when it serves a task: its stops stay), which moves it out of the others' way
            unjammed = self._unjam(waiting, now_s) or self._break_gridlock(waiting, now_s)
            if unjammed is not None:
                sent.append(unjammed)
                return sent
            for agent in waiting:
                agent.status = AgentStatus.STUCK
                self.events.append(f"{agent.agent_id}: deadlocked with {len(waiting) - 1} other waiting agent(s)")
        return sent

    def _stands_still(self, agent: _Agent, now_s: float) -> bool:
        """Waiting with nothing to wait for: its last plan failed on the table as it is, or (serving)
        its task's stop is taken, and no table change can come from an agent that moves."""
        if self.serve and agent.status == AgentStatus.PARKED and not agent.task_id:
            return True  # idle on its dock: it moves only when asked (to make way, or for a task)
        if agent.status != AgentStatus.WAITING or now_s < agent.ready_s:
            return False
        if agent.failed_version == self.table.version:
            return True
        # a stop taken by another agent: retried every call (failed_version -1), yet if every agent
        # waits, the one on (or bound for) that stop waits too, and nobody will free it
        return agent.failed_version == -1 and bool(agent.stops) and agent.stops[0] not in self._free_docks(agent)

    def _unjam(self, waiting: list[_Agent], now_s: float) -> Dispatch | None:
        """A deadlock of waiting agents (see `retry`): the first agent, in a rotating order, that
        can be planned to another free dock reachable from where it holds gets that dock as its
        goal (UNJAM_TRIES docks each, seeded). None when no agent can move: they are stuck."""
        if not waiting:
            return None
        start = self._unjam_cursor % len(waiting)
        self._unjam_cursor += 1
        for agent in waiting[start:] + waiting[:start]:
            reachable = self._reachable(agent, agent.segment)
            choices = [d for d in self._free_docks(agent) if d in reachable and d != agent.goal]
            if not choices:
                continue
            previous = agent.goal
            picks = self.rng.permutation(len(choices))[:UNJAM_TRIES]
            for k in picks:
                agent.goal = choices[int(k)]
                dispatch = self._plan(agent, agent.segment, now_s + self.start_margin_s)
                if dispatch is not None:
                    self.events.append(f"{agent.agent_id}: deadlock broken: goes to {agent.goal} instead of {previous}")
                    return dispatch
            agent.goal = previous
        return None

    # -- gridlocks (issue 9) ------------------------------------------------------------------
    def _holds(self) -> Holds:
        """Every hold to ∞ now in the table; those of waiting agents still have to move."""
        by_segment = {str(r.segment_id): r.agent_id for r in self.table.held_forever()}
        needs_move = frozenset(
            s for s, a in by_segment.items() if a in self.agents and self.agents[a].status == AgentStatus.WAITING
        )
        return Holds(by_segment=by_segment, needs_move=needs_move)

    def _break_gridlock(self, waiting: list[_Agent], now_s: float) -> Dispatch | None:
        """Nobody moves and no other dock helps (`_unjam`): the fleet stands still, so only the holds
        to ∞ are left and `traffic.gridlock` tells from the lane graph alone what is wrong.

        - Some holder is boxed in or some free dock walled off (badness > 0): the holder whose
          leaving would help most (ties: in a rotating order) steps aside to the nearest lane
          segment where its hold lowers the badness (a waiting one, or a done one on a lane).
        - Every way is open (badness 0): the fleet lacks docks (more agents than docks, all held).
          An agent on a dock vacates it to the nearest lane segment that keeps every way open: a
          done agent first (it needs no dock again), else the waiting one with the most missions
          done; the dock is then free for one that has none.

        The step is an ordinary plan (SIPP, reserved), marked `aside`: its arrival is no mission.
        None when nothing helps: the agents are stuck."""
        if self._gridlock_map is None:
            self._gridlock_map = GridlockMap(self.lanes, self.docks)
        gmap = self._gridlock_map
        holds = self._holds()
        bad = gmap.badness(holds)
        holders = {a.agent_id: s for s, a_id in holds.by_segment.items() if (a := self.agents.get(a_id)) is not None}
        order = sorted(holders)
        shift = self._unjam_cursor % max(len(order), 1)
        order = order[shift:] + order[:shift]
        movable = [
            self.agents[a] for a in order
            if self.agents[a].status in (AgentStatus.WAITING, AgentStatus.DONE, AgentStatus.PARKED)
            and a not in self.disconnected
        ]  # fmt: skip
        if bad > 0:
            gains: list[tuple[int, int, _Agent]] = []
            for k, agent in enumerate(movable):
                seg = holders[agent.agent_id]
                without = Holds(
                    by_segment={s: a for s, a in holds.by_segment.items() if s != seg},
                    needs_move=holds.needs_move - {seg},
                )
                left = gmap.badness(without)
                if left < bad:
                    gains.append((left, k, agent))
            for _, _, agent in sorted(gains, key=lambda g: (g[0], g[1]))[:ASIDE_TRIES]:
                dispatch = self._step_aside(agent, holds, holders[agent.agent_id], below=bad, now_s=now_s)
                if dispatch is not None:
                    return dispatch
        docks = self._dock_set
        on_docks = [a for a in movable if holders[a.agent_id] in docks]
        on_docks.sort(key=lambda a: (a.status != AgentStatus.DONE, a.status != AgentStatus.PARKED, -a.completed))
        for agent in on_docks[:ASIDE_TRIES]:
            dispatch = self._step_aside(agent, holds, holders[agent.agent_id], below=bad + 1, now_s=now_s)
            if dispatch is not None:
                return dispatch
        return None

    def _step_aside(self, agent: _Agent, holds: Holds, segment: str, *, below: int, now_s: float) -> Dispatch | None:
        """Plan `agent` from `segment` to the nearest waiting place whose badness is under `below`
        (the best ones first, `ASIDE_TRIES` plans at most). On success it is MOVING, `aside`."""
        gmap = self._gridlock_map
        assert gmap is not None
        refused: Callable[[str], bool] = self._dock_set.__contains__  # places it may not take
        if agent.status == AgentStatus.DONE:  # it stays there for good: it must wall no dock in, ever
            forever = {s: a for s, a in holds.by_segment.items() if s != segment and self.agents[a].status in FINAL}

            def refused(s: str) -> bool:
                return s in self._dock_set or gmap.badness(Holds(by_segment={**forever, s: agent.agent_id},
                                                                  needs_move=frozenset())) > 0  # fmt: skip

        places = []
        for rank, (place, badness) in enumerate(
            gmap.waiting_places(holds, segment, limit=ASIDE_PLACES, keep=lambda s: not refused(s))
        ):
            if badness < below:
                places.append((badness, rank, place))
                if badness == 0:
                    break
        if not places:
            return None
        before = (agent.status, agent.goal, agent.segment)
        for _, _, place in sorted(places)[:ASIDE_TRIES]:
            agent.goal = place
            agent.segment = segment
            previous = agent.dispatch
            dispatch = self._plan(agent, segment, now_s + self.start_margin_s)
            if dispatch is not None:
                agent.dispatch = previous  # what it drove of its previous plan is history
                self._truncate_history(agent, now_s)
                agent.dispatch = dispatch
                agent.aside = True
                self._unjam_cursor += 1
                self.replans += 1
                self.events.append(f"{agent.agent_id}: gridlock: steps aside from {segment} to {place} ({before[0]})")
                return dispatch
        agent.status, agent.goal, agent.segment = before
        return None

    def on_arrived(self, agent_id: str, plan_id: str, now_s: float) -> list[Dispatch]:
        """The agent reports it finished `plan_id` (parked at its goal)."""
        agent = self.agents[agent_id]
        if agent.status != AgentStatus.MOVING or agent.dispatch is None or agent.dispatch.plan_id != plan_id:
            return []
        if agent.aside:  # a waiting place (gridlock), no mission: it waits there or, done, stays
            agent.aside = False
            agent.segment = agent.goal
            agent.goal = ""
            if not self.serve and agent.completed >= self.params.missions_per_agent:
                agent.status = AgentStatus.DONE  # its last window holds the place to ∞
                return []
            agent.status = AgentStatus.WAITING
            agent.ready_s = now_s
            agent.failed_version = -1
            self._truncate_history(agent, now_s)
            self._hold(agent, agent.segment, now_s)
            dispatch = self._next_mission(agent, now_s)
            return [] if dispatch is None else [dispatch]
        agent.completed += 1
        agent.segment = agent.goal
        agent.status = AgentStatus.PARKED
        if self.serve:
            self._truncate_history(agent, now_s)
            dispatch = self._next_mission(agent, now_s)
            return [] if dispatch is None else [dispatch]
        self.events.append(f"{agent_id}: mission {agent.completed} complete at {agent.goal}")
        if agent.completed >= self.params.missions_per_agent:
            agent.status = AgentStatus.DONE  # its last window holds the dock to ∞
            return []
        self._truncate_history(agent, now_s)
        dispatch = self._next_mission(agent, now_s)
        return [] if dispatch is None else [dispatch]

    def lateness_s(self, agent_id: str, position: tuple[float, float], t_s: float) -> float:
        """How late the agent is on its plan at `t_s`, the mission time of its state report (not
        the time the host processes it: a backlog in the host is not the agent's lateness)."""
        match = self.match(agent_id, position, t_s)
        return 0.0 if match is None else match.lateness_s

    def match(self, agent_id: str, position: tuple[float, float], t_s: float) -> Lateness | None:
        """Where the agent's report at `t_s` lies on its plan (`execution.match_on_plan`: its
        lateness and its distance from the plan's path, monotone along the plan); None: it has
        no plan to be on."""
        agent = self.agents[agent_id]
        if agent.status not in (AgentStatus.MOVING, AgentStatus.WAITING) or agent.dispatch is None:
            return None  # (waiting with a plan: it drives to where it stops, and may be late on the way)
        d = agent.dispatch
        match = match_on_plan(d.times_s, d.points_m, position, t_s, from_index=agent.matched_index)
        agent.matched_index = match.index
        return match

    def on_off_plan(self, agent_id: str, xy: tuple[float, float], now_s: float) -> list[Dispatch]:
        """The agent reports it stands at `xy`, off its plan's path: the plan reached it where it
        could not join it (`execution.start_offset_s`: a stop plan that came after it had passed
        the stop), and it stopped there. It holds the segment it stands on (`LaneGraph.segment_at`)
        to ∞, the agents due in that zone are re-planned around it (`_blocked`), and it is planned
        again from where it stands (`resume_xy`) at the next retry. Returns the plans to send, its
        stand first (the plan it is on until then, so what is recorded of it is where it is)."""
        agent = self.agents[agent_id]
        if agent.status not in (AgentStatus.MOVING, AgentStatus.WAITING) or agent.dispatch is None:
            return []
        segment = self.lanes.segment_at(*xy)
        self.events.append(
            f"{agent_id}: stopped off its plan {agent.dispatch.plan_id} at ({xy[0]:.2f}, {xy[1]:.2f}), "
            f"on {segment}: held there and planned again from there"
        )
        self._truncate_history(agent, now_s)
        sent, _ = self._blocked(agent, segment, now_s)
        agent.status = AgentStatus.WAITING
        agent.ready_s = now_s
        agent.failed_version = -1
        agent.matched_index = 0
        self.resume_xy[agent_id] = xy
        self.replans += 1
        agent.dispatch = Dispatch(
            agent_id=agent_id, plan_id=f"{agent_id}.s{agent.plan_counter}", mission_index=agent.completed,
            goal=agent.goal, windows=((segment, now_s, math.inf),), times_s=np.array([now_s]),
            points_m=np.array([xy], dtype=np.float64),
        )  # fmt: skip
        return [agent.dispatch, *sent]

    def _current_segment(self, agent: _Agent, now_s: float) -> str:
        if agent.dispatch is None:
            return agent.segment
        scheduled_s = float(agent.dispatch.times_s[min(agent.matched_index, len(agent.dispatch.times_s) - 1)])
        windows = agent.dispatch.windows
        if scheduled_s < windows[0][1]:
            # before its first window: a plan re-made while it was late starts at "now", ahead of
            # the windows (they begin a start margin later): it is still where that plan begins
            return str(windows[0][0])
        for segment, t_in, t_out in windows:
            if t_in <= scheduled_s < t_out:
                return str(segment)
        return str(windows[-1][0])

    def _zone(self, segment: str) -> set[str]:
        """A segment and those it conflicts with: who holds one of them keeps the others clear."""
        return {segment, *(str(c) for c in self.lanes.conflicting(segment))}

    def _victims(
        self, segment: str, now_s: float, exclude: str, after_s: float = -math.inf, before_s: float = math.inf
    ) -> list[_Agent]:
        """The active agents due in `segment`'s zone after now (and within [after_s, before_s) give
        or take the table's headway: a window the blocker holds only then)."""
        h = self.table.headway_s
        since_s = max(now_s, after_s - h)
        found = {
            r.agent_id
            for zone_segment in self._zone(segment)
            for r in self.table.reservations(zone_segment)
            if r.agent_id != exclude and r.t_out_s > since_s and r.t_in_s < before_s + h
        }
        return [self.agents[a] for a in sorted(found) if self.agents[a].status in ACTIVE]

    def _cut(
        self,
        victim: _Agent,
        segment: str,
        now_s: float,
        windows: Sequence[Window] | None = None,
        not_before_s: float = -math.inf,
    ) -> tuple[list[Window], Window] | None:
        """Cut the victim's plan (its dispatch, or `windows` when it was cut already) before its
        first entry after now into `segment` or a segment in conflict with it: it keeps the prefix
        and its window on the segment before (the pivot, which it is on or has still to reach),
        reserved as they were. Returns (prefix, pivot window), or None when it cannot be cut (or
        when that entry comes before `not_before_s`: no plan made now reaches it in time)."""
        if windows is None:
            if victim.dispatch is None:
                return None
            windows = victim.dispatch.windows
        windows = list(windows)
        zone = self._zone(segment)
        # the first entry into the zone after now; one it is in already cannot be undone
        k = next((i for i, (s, t_in, _) in enumerate(windows) if str(s) in zone and t_in > now_s), None)
        if k is None or k == 0 or any(str(s) in zone and t_in <= now_s < t_out for s, t_in, t_out in windows):
            return None
        if windows[k][1] < not_before_s:
            return None
        prefix, pivot = windows[: k - 1], windows[k - 1]
        self._truncate_history(victim, now_s)
        self.table.release_agent(victim.agent_id)
        victim.plan_counter += 1
        self.table.reserve_plan(victim.agent_id, f"{victim.agent_id}.c{victim.plan_counter}", (*prefix, pivot))
        victim.dispatch = None
        victim.status = AgentStatus.WAITING
        victim.segment = str(pivot[0])
        return prefix, pivot

    def _stop_at_pivot(
        self,
        victim: _Agent,
        prefix: list[Window],
        pivot: Window,
        until_s: float = math.inf,
        followed: Dispatch | None = None,
        not_before_s: float = -math.inf,
    ) -> Dispatch:
        """The victim keeps its prefix and stays on the pivot until further notice (or `until_s`).
        Its motion is the plan it `followed` up to the pivot's waiting point, or further on the
        pivot when it will be past that point by `not_before_s` (`_stopped`)."""
        segment, t_in, _ = pivot
        self.table.release_agent(victim.agent_id)
        hold: tuple[Window, ...] = (*prefix, (segment, t_in, until_s))
        victim.plan_counter += 1
        plan_id = f"{victim.agent_id}.w{victim.plan_counter}"
        self.table.reserve_plan(victim.agent_id, plan_id, hold)
        if followed is None:
            times, points = trajectory_of(self.lanes, hold, self.params.speed_mps)
        else:
            scheduled_s = float(followed.times_s[min(victim.matched_index, len(followed.times_s) - 1)])
            here = followed.points_m[min(victim.matched_index, len(followed.times_s) - 1)]
            here_xy = (float(here[0]), float(here[1]))
            times, points = self._stopped(followed, hold, scheduled_s, here_xy, not_before_s=not_before_s)
        victim.dispatch = Dispatch(
            agent_id=victim.agent_id, plan_id=plan_id, mission_index=victim.completed, goal=victim.goal,
            windows=hold, times_s=times, points_m=points,
        )  # fmt: skip
        victim.status = AgentStatus.WAITING
        victim.matched_index = 0
        victim.ready_s = t_in + self.lanes.traversal_time_s(segment, self.params.speed_mps)
        return victim.dispatch

    def _next_holder_s(self, agent_id: str, segment: str, after_s: float) -> float:
        """When the next other agent enters `segment` or its zone after `after_s` (∞: nobody)."""
        starts = [
            r.t_in_s
            for zone_segment in self._zone(segment)
            for r in self.table.reservations(zone_segment)
            if r.agent_id != agent_id and r.t_in_s >= after_s
        ]
        return min(starts, default=math.inf)

    def _blocked(
        self, blocker: _Agent, segment: str, now_s: float, chain: Sequence[Window] = ()
    ) -> tuple[list[Dispatch], bool]:
        """`blocker` now physically holds `segment` (to ∞ for now), or the windows of `chain` (a
        late agent's way on, `on_late`). Every agent due to enter one of them is cut before it and
        re-planned from there; one that cannot be re-planned stops on its pivot,
        which in turn makes the agents due on the pivot victims (bounded cascade; an agent already
        cut is cut again further back). One that cannot even stop there (somebody is due on its
        pivot and cannot be cut) stops until that one comes and is retried before. Returns the
        plans to send and whether `chain` is held (`_hold`)."""
        cuts: dict[str, tuple[list[Window], Window]] = {}
        followed: dict[str, Dispatch] = {}  # the plan each victim follows (the one it was cut from)
        queue: list[_Agent] = []
        current: list[str] = []
        sent: dict[str, Dispatch] = {}

        def cut_all(
            on: str, exclude: str, after_s: float = -math.inf, before_s: float = math.inf, reached_s: float = -math.inf
        ) -> None:
            for victim in self._victims(on, now_s, exclude, after_s, before_s):
                if victim is blocker or victim.agent_id in current:
                    continue
                earlier = cuts.get(victim.agent_id)
                windows = None if victim.dispatch is not None or earlier is None else [*earlier[0], earlier[1]]
                was = victim.dispatch
                cut = self._cut(victim, on, now_s, windows, not_before_s=reached_s)
                own = sent.get(victim.agent_id) is was  # a re-plan of this cascade, not sent yet
                if cut is not None and was is not None and (victim.agent_id not in followed or own):
                    # the plan whose windows it is cut from: its first plan, or the re-plan this
                    # cascade made it and cuts again (measured in process: stopped on the re-plan's
                    # pivot along the first plan's samples, it drove that plan to its end and then
                    # straight across the map to the pivot)
                    followed[victim.agent_id] = was
                if cut is not None:
                    cuts[victim.agent_id] = cut
                    sent.pop(victim.agent_id, None)  # a plan of this cascade it no longer has
                    if victim not in queue:
                        queue.append(victim)

        reaches_s = now_s + self.start_margin_s  # no plan made now reaches its robot before
        cut_all(segment, blocker.agent_id)
        for on, t_in, t_out in chain[1:]:
            # a victim due there before a plan made now can reach it cannot be stopped in time: a
            # stop plan would reach it past its stop, off its path (measured in process: such
            # cuts on the way a late robot keeps, and robots that jumped back to their plans'
            # heads); it keeps its plan, and the chain then cannot be held (`on_late` falls back)
            cut_all(str(on), blocker.agent_id, t_in, t_out, reached_s=reaches_s)
        held = self._hold(blocker, segment, now_s, chain)
        rounds = 0
        while queue and rounds < 4 * len(self.agents):
            rounds += 1
            victim = queue.pop(0)
            current[:] = [victim.agent_id]
            prefix, pivot = cuts[victim.agent_id]
            # from its pivot, but not before now: planned from the pivot's entry, long past for one
            # that stood on it, SIPP sent it through windows the table had let go of (measured in
            # process: a crossing 14 s in the past, over another robot's window there)
            t_start_s = max(pivot[1], now_s + self.start_margin_s)
            dispatch = self._plan(victim, str(pivot[0]), t_start_s, prefix, on_start_since_s=pivot[1])
            if dispatch is None:  # its cut plan (prefix + pivot window) is still reserved
                cut_all(str(pivot[0]), victim.agent_id)
                try:
                    dispatch = self._stop_at_pivot(
                        victim, prefix, pivot, followed=followed.get(victim.agent_id), not_before_s=reaches_s
                    )
                except ReservationConflict as conflict:  # someone starts on the pivot: stop until then
                    until = self._next_holder_s(victim.agent_id, str(pivot[0]), pivot[1])
                    self.events.append(f"{victim.agent_id}: can hold {pivot[0]} only until {until:.1f} s: {conflict}")
                    try:
                        dispatch = self._stop_at_pivot(
                            victim,
                            prefix,
                            pivot,
                            until_s=until,
                            followed=followed.get(victim.agent_id),
                            not_before_s=reaches_s,
                        )
                    except (ReservationConflict, ValueError) as again:
                        self.events.append(f"{victim.agent_id}: cannot stop on {pivot[0]}: {again}")
                        continue
            self.replans += 1
            sent[victim.agent_id] = dispatch
        current.clear()
        return list(sent.values()), held

    def on_late(
        self, agent_id: str, position: tuple[float, float], now_s: float, lateness_s: float | None = None
    ) -> list[Dispatch]:
        """Re-plan a late agent and the agents its presence now blocks (module docstring). One that
        waits is late on the plan that takes it to where it stops (measured in process: 8.6 s late
        on its way to a pivot, unchecked, through the segment another stood on).

        A robot that drives on its plan `lateness_s` late (measured at its report, `position`)
        goes on so until the new plan reaches it, a start margin from now: it keeps the way it
        drives until then, as late as it is (`_late_course`), and the new plan sets off from the
        first segment it enters after that (measured with 300 robots at a start margin of 40-60 s:
        re-planned from where it was, the robot drove on over windows let go of, was then off the
        new plan's path and set off again from its head, a jump of several cells). Without a
        lateness (a plan held back, `withhold`: the robot stands still), or when that way is not
        free, it is re-planned from the segment it is on."""
        agent = self.agents[agent_id]
        if agent.status not in (AgentStatus.MOVING, AgentStatus.WAITING) or agent.dispatch is None:
            return []
        segment = self._current_segment(agent, now_s)
        self.events.append(f"{agent_id}: late on {segment}, re-planning")
        late = agent.dispatch
        self._truncate_history(agent, now_s)
        reaches_s = now_s + self.start_margin_s  # no plan made now reaches its robot before
        course = None if lateness_s is None else self._late_course(late, lateness_s, now_s, reaches_s)
        if course is not None:
            driven, chain = course
            segment = str(chain[0][0])  # where it is now (it may have driven on since its report)
            sent, held = self._blocked(agent, segment, now_s, chain)
            if held:
                self.replans += 1
                return self._on_course(agent, driven, chain, now_s, reaches_s) + sent
        else:
            sent, _ = self._blocked(agent, segment, now_s)
        dispatch = self._plan(agent, segment, reaches_s, held_from_s=now_s)
        self.replans += 1
        if dispatch is None:  # it keeps holding its segment (see _blocked) and is retried
            stop = self._stop_late(agent, late, segment, position, not_before_s=reaches_s)
            agent.status = AgentStatus.WAITING
            agent.ready_s = now_s
            agent.failed_version = self.table.version
            # its next plan sets off from where it will stand
            self.resume_xy[agent_id] = (float(stop.points_m[-1, 0]), float(stop.points_m[-1, 1]))
            return [stop, *sent]
        return [self._from_where_it_is(agent, dispatch, now_s, position), *sent]

    def _late_course(
        self, late: Dispatch, lateness_s: float, now_s: float, reaches_s: float
    ) -> tuple[Dispatch, tuple[Window, ...]] | None:
        """`late` as its robot drives it from now, every time `lateness_s` later (the windows from
        the one it is on, that one from now), and the chain it holds until a new plan can reach it:
        those windows up to the first one it enters after `reaches_s`, that one to ∞ (the plan
        ends there, or the robot stops there when it cannot be re-planned). None: the course has
        ended by now."""
        if not (math.isfinite(lateness_s) and lateness_s > 0.0):
            return None
        windows = [(s, t_in + lateness_s, t_out + lateness_s) for s, t_in, t_out in late.windows]
        c = next((i for i, (_, t_in, t_out) in enumerate(windows) if t_in <= now_s < t_out), None)
        if c is None:
            return None
        course = windows[c:]
        course[0] = (course[0][0], now_s, course[0][2])
        k = next((i for i in range(1, len(course)) if course[i][1] >= reaches_s), len(course) - 1)
        chain = (*course[:k], (course[k][0], course[k][1], math.inf))
        times = late.times_s + lateness_s
        here = [float(np.interp(now_s, times, late.points_m[:, i])) for i in (0, 1)]
        keep = times > now_s + MERGE_TOL_S
        driven = replace(
            late,
            windows=tuple(course),
            times_s=np.concatenate([[now_s], times[keep]]),
            points_m=np.vstack([np.array([here], dtype=np.float64), late.points_m[keep]]),
        )
        return driven, chain

    def _on_course(
        self, agent: _Agent, driven: Dispatch, chain: tuple[Window, ...], now_s: float, reaches_s: float
    ) -> list[Dispatch]:
        """The late agent holds `chain` (`_late_course`): its new plan is `driven` up to the chain's
        last segment, then a plan from there to its goal (SIPP from the entry); one whose chain ends
        where `driven` ends goes on to that end; one that cannot be planned stops on the chain's
        last segment (`_stopped`) and is retried once it stands there."""
        agent_id = agent.agent_id
        last, entry_s, _ = chain[-1]
        if len(chain) == len(driven.windows):  # the late plan's end: it goes on to it as it is
            agent.plan_counter += 1
            agent.dispatch = replace(driven, plan_id=f"{agent_id}.l{agent.plan_counter}", windows=chain)
            agent.matched_index = 0
            agent.segment = str(last)  # where it ends (a waiting agent is held and retried there)
            if agent.status == AgentStatus.WAITING:
                agent.ready_s = float(driven.times_s[-1])
            return [agent.dispatch]
        dispatch = self._plan(agent, str(last), entry_s, prefix=chain[:-1], on_start_since_s=entry_s)
        if dispatch is not None:  # driven up to the entry, the new plan from there
            before = driven.times_s <= entry_s + MERGE_TOL_S
            after = dispatch.times_s > entry_s + MERGE_TOL_S
            agent.dispatch = replace(
                dispatch,
                times_s=np.concatenate([driven.times_s[before], dispatch.times_s[after]]),
                points_m=np.vstack([driven.points_m[before], dispatch.points_m[after]]),
            )
            return [agent.dispatch]
        here = (float(driven.points_m[0, 0]), float(driven.points_m[0, 1]))
        times, points = self._stopped(driven, chain, now_s, here, not_before_s=reaches_s)
        agent.plan_counter += 1
        agent.dispatch = Dispatch(
            agent_id=agent_id, plan_id=f"{agent_id}.w{agent.plan_counter}", mission_index=agent.completed,
            goal=agent.goal, windows=chain, times_s=times, points_m=points,
        )  # fmt: skip
        agent.matched_index = 0
        agent.status = AgentStatus.WAITING
        agent.segment = str(last)
        agent.ready_s = float(times[-1])  # it stands there then
        agent.failed_version = self.table.version
        self.resume_xy[agent_id] = (float(points[-1, 0]), float(points[-1, 1]))
        return [agent.dispatch]

    def _stop_late(
        self, agent: _Agent, late: Dispatch, segment: str, position: tuple[float, float], *, not_before_s: float
    ) -> Dispatch:
        """The plan that stops a late agent which could not be re-planned on `segment`, the one it
        holds now (`_blocked`). Without it, the robot drove on along the late plan, whose windows
        were released, while the host took it for standing on `segment` (measured in process: a
        robot parked on the late plan's dock while another one was sent into that dock's gate,
        0.35 m from it). It follows the late plan to the segment's waiting point
        (`traffic.motion`, where a plan ending there stops), or stops where it is when it is past
        that point or has not set off yet."""
        index = min(agent.matched_index, len(late.times_s) - 1)
        scheduled_s = float(late.times_s[index])
        on = (i for i, (s, t_in, t_out) in enumerate(late.windows) if str(s) == segment and t_in <= scheduled_s < t_out)
        k = next(on, None)
        if k is None or scheduled_s <= motion_start_s(late.times_s, late.points_m):
            times, points = late.times_s[:1], np.array([position], dtype=np.float64)
            windows: tuple[Window, ...] = ((segment, scheduled_s, math.inf),)
        else:
            windows = (*late.windows[:k], (segment, late.windows[k][1], math.inf))
            times, points = self._stopped(late, windows, scheduled_s, position, not_before_s=not_before_s)
        agent.plan_counter += 1
        agent.dispatch = Dispatch(
            agent_id=agent.agent_id, plan_id=f"{agent.agent_id}.w{agent.plan_counter}", mission_index=agent.completed,
            goal=agent.goal, windows=windows, times_s=times, points_m=points,
        )  # fmt: skip
        agent.matched_index = 0
        return agent.dispatch

    def _stopped(
        self,
        followed: Dispatch,
        hold: Sequence[Window],
        scheduled_s: float,
        here: tuple[float, float],
        *,
        not_before_s: float = -math.inf,
    ) -> tuple[Points, Points]:
        """The motion of a robot on `followed` (at its time `scheduled_s`, at `here`) that stops at
        the waiting point of `hold`'s last window: `followed`'s own samples up to there, so it goes
        on as it was without a jump (a plan of its own, made from `hold`, leaves out the lane change
        it may be making at the end of that segment: measured in process, a robot half-way through
        the sideways step was off the new path and set off again from its head).

        The plan reaches the robot at `not_before_s` at the earliest (now + the start margin), and
        the robot drives on along `followed` until then. A stop point it has passed by then is off
        its path: it set off again from the plan's head (measured in process: a stop 0.8 s ahead,
        delivered 1 s later; the robot went back to the dock it had left, where another had just
        parked). So the stop is where `followed` is at that time when that is past the waiting
        point (or past where the robot is), half-way from there to the segment's exit at the latest
        (the waiting point is held back from the exit for the robot on the next segment: the
        half keeps most of that clearance)."""
        hold_t, hold_xy = trajectory_of(self.lanes, hold, self.params.speed_mps)
        stop_s, stop_xy = float(hold_t[-1]), hold_xy[-1]
        segment, t_in, _ = hold[-1]
        same = len(followed.windows) >= len(hold) and tuple(followed.windows[: len(hold) - 1]) == tuple(hold[:-1])
        if not same or followed.windows[len(hold) - 1][:2] != (segment, t_in):
            return hold_t, hold_xy  # not a prefix of `followed`: its samples say nothing about it
        leaves_s = followed.windows[len(hold) - 1][2]  # when `followed` leaves the last window's segment
        if scheduled_s >= stop_s:  # past the waiting point: here
            stop_s, stop_xy = scheduled_s, np.array(here, dtype=np.float64)
        if not_before_s > stop_s:
            later_s = min(not_before_s, stop_s + 0.5 * (leaves_s - stop_s), float(followed.times_s[-1]))
            if later_s > stop_s:
                stop_s = later_s
                stop_xy = np.array([np.interp(later_s, followed.times_s, followed.points_m[:, i]) for i in (0, 1)])
        keep = followed.times_s < stop_s - MERGE_TOL_S
        times = np.concatenate([followed.times_s[keep], [stop_s]])
        points = np.vstack([followed.points_m[keep], stop_xy[None, :]])
        return times, points

    def _from_where_it_is(
        self, agent: _Agent, dispatch: Dispatch, now_s: float, position: tuple[float, float]
    ) -> Dispatch:
        """The plan started from where the agent really is, not from its segment's entry: it waits
        there from now until the plan sets off (the start margin: the time the plan needs to reach
        it; an agent that gets it late cuts the wait short and never jumps ahead), then goes on to
        the plan's second sample."""
        keep = dispatch.times_s > now_s + MERGE_TOL_S
        if keep.sum() < 2:
            return dispatch
        times = np.concatenate([[now_s], dispatch.times_s[keep]])
        points = np.vstack([np.array([position], dtype=np.float64), dispatch.points_m[keep]])
        points[1] = position
        agent.dispatch = replace(dispatch, times_s=times, points_m=points)
        return agent.dispatch

    def on_disconnected(self, agent_id: str, now_s: float) -> list[Dispatch]:
        """Issue 10: the agent went silent; it holds its current segment (to ∞ for now, like a
        wreck, but it stays MOVING): every agent due to enter the zone is re-planned around it.
        Back within the grace period it is re-planned (`on_late`); past it, `on_lost`."""
        agent = self.agents[agent_id]
        if agent.status != AgentStatus.MOVING or agent.dispatch is None:
            return []
        segment = self._current_segment(agent, now_s)
        self._truncate_history(agent, now_s)
        self.events.append(f"{agent_id}: disconnected on {segment}; held until it is back")
        sent, _ = self._blocked(agent, segment, now_s)  # holds `segment` to ∞, drops its plan
        agent.status = AgentStatus.WAITING  # planned again (from `segment`) once it is back
        agent.ready_s = now_s
        agent.failed_version = -1
        self.disconnected.add(agent_id)
        return sent

    def on_reconnected(self, agent_id: str, now_s: float) -> list[Dispatch]:
        """Back within the grace period: it gets a plan from its held segment on the next retry."""
        if agent_id not in self.disconnected:
            return []
        self.disconnected.discard(agent_id)
        self.events.append(f"{agent_id}: back; re-planned from its segment")
        return self.retry(now_s)

    def withhold(self, agent_id: str, plan_id: str, now_s: float) -> list[Dispatch] | None:
        """The shell did not send `plan_id`: it would have reached the agent after its motion began
        (the host's turn took longer than the start margin). The agent still stands where that plan
        begins (`Dispatch.from_rest`): exactly a late agent, which has not left yet. It keeps its
        segment, the agents due there after now are re-planned around it, and it is planned again
        from where it stands with the margin the late plan raised (`on_late`; a plan that cannot be
        made now is retried). Returns the plans to send (None: not that plan, or not one from rest:
        it must be sent as it is)."""
        if not self.can_withhold(agent_id, plan_id):
            return None
        agent = self.agents[agent_id]
        d = agent.dispatch
        assert d is not None
        head = (float(d.points_m[0, 0]), float(d.points_m[0, 1]))
        self.events.append(f"{agent_id}: {plan_id} held back (it would have reached it late)")
        sent = self.on_late(agent_id, head, now_s)
        if agent.dispatch is not None and agent.dispatch is not d:  # its new plan: still from rest
            agent.dispatch = replace(agent.dispatch, from_rest=True)
            sent = [agent.dispatch if s.agent_id == agent_id else s for s in sent]
        return sent

    def can_withhold(self, agent_id: str, plan_id: str) -> bool:
        """Whether `plan_id` is the agent's plan, from rest, not followed yet (`withhold`)."""
        agent = self.agents.get(agent_id)
        if agent is None or agent.status != AgentStatus.MOVING or agent.dispatch is None:
            return False
        return agent.dispatch.plan_id == plan_id and agent.dispatch.from_rest

    def stand_back(self, withheld: Sequence[tuple[str, str]]) -> None:
        """Plans the shell did not send (`withhold`, all of one turn's at once): their windows are
        let go of, all of them first, and each agent holds the segment it stands on from its plan's
        first window on, to ∞ where that is free (its plan's first window, free as it was, where it
        is not). Its plan is then that stand: what it does until it is planned again, and what is
        recorded of it (not the way it did not drive)."""
        standing = [self.agents[a] for a, p in withheld if self.can_withhold(a, p)]
        for agent in standing:
            self.table.release_agent(agent.agent_id)
        for agent in standing:
            d = agent.dispatch
            assert d is not None
            segment, t_in, t_out = d.windows[0]
            first: tuple[Window, ...] = ((segment, t_in, t_out),)
            stand = self._reserve_first(agent.agent_id, d.plan_id, (((segment, t_in, math.inf),), first))
            if stand is None:
                self.events.append(f"{agent.agent_id}: cannot hold {segment} where it stands")
            agent.dispatch = replace(d, windows=stand or first, times_s=d.times_s[:1], points_m=d.points_m[:1])
            agent.matched_index = 0

    def _reserve_first(
        self, agent_id: str, plan_id: str, candidates: Sequence[tuple[Window, ...]]
    ) -> tuple[Window, ...] | None:
        """Reserve the first of `candidates` (the windows of one plan each) that is free; None: none is."""
        for windows in candidates:
            try:
                self.table.reserve_plan(agent_id, plan_id, windows)
            except ReservationConflict:
                continue
            return windows
        return None

    def hold_where_it_is(self, agent_id: str, xy: tuple[float, float], now_s: float) -> Dispatch | None:
        """After a host restart (issue 10): the agent stands at `xy` somewhere on the plan it had
        (it held position while no host was alive). Every such agent is first held on the segment
        it stands on, then all are planned again one by one against each other's holds (`retry`),
        from where they stand: none is re-planned against plans the others no longer follow.
        Returns the plan that keeps it where it is until then (None: it had no plan)."""
        agent = self.agents[agent_id]
        if agent.dispatch is None or agent.status in FINAL:
            return None
        d = agent.dispatch
        agent.matched_index = match_on_plan(d.times_s, d.points_m, xy, now_s, from_index=0).index
        segment = self._current_segment(agent, now_s)
        self._truncate_history(agent, now_s)
        self._hold(agent, segment, now_s)
        agent.status = AgentStatus.WAITING
        agent.ready_s = now_s
        agent.failed_version = -1
        self.resume_xy[agent_id] = xy
        agent.plan_counter += 1
        self.events.append(f"{agent_id}: held on {segment} where it stands after the host restart")
        return Dispatch(
            agent_id=agent_id, plan_id=f"{agent_id}.r{agent.plan_counter}", mission_index=agent.completed,
            goal=agent.goal, windows=((segment, now_s, math.inf),), times_s=np.array([now_s]),
            points_m=np.array([xy], dtype=np.float64),
        )  # fmt: skip

    def on_lost(self, agent_id: str, now_s: float) -> list[Dispatch]:
        """A lost agent is an obstacle on its current segment forever; re-plan around it."""
        agent = self.agents[agent_id]
        if agent.status == AgentStatus.LOST:
            return []
        self.disconnected.discard(agent_id)
        segment = self._current_segment(agent, now_s)
        self._truncate_history(agent, now_s)
        self.events.append(f"{agent_id}: lost on {segment}; held as an obstacle")
        sent, _ = self._blocked(agent, segment, now_s)
        agent.status = AgentStatus.LOST
        return sent

    def executed_tracks(self, now_s: float) -> dict[str, tuple[Points, Points]]:
        """Every agent's planned motion as executed so far: (t_s, xy_m), times increasing."""
        found: dict[str, tuple[Points, Points]] = {}
        for agent_id, agent in self.agents.items():
            parts = list(self.tracks.get(agent_id, []))
            if agent.dispatch is not None:
                d = agent.dispatch
                parts.append((d.times_s[d.times_s < now_s], d.points_m[d.times_s < now_s]))
            times_kept: list[Points] = []
            points_kept: list[Points] = []
            last = -math.inf
            for t, p in parts:  # a re-planned plan repeats its kept prefix: take only what is new
                new = t > last
                if new.any():
                    times_kept.append(t[new])
                    points_kept.append(p[new])
                    last = float(t[new][-1])
            if times_kept:
                found[agent_id] = (np.concatenate(times_kept), np.vstack(points_kept))
        return found

    def executed_windows(self, now_s: float) -> list[Reservation]:
        """Every window held so far: the history plus the current plans up to now."""
        rows = list(self.history)
        for agent in self.agents.values():
            if agent.dispatch is not None:
                for segment, t_in, t_out in agent.dispatch.windows:
                    if t_in < now_s:
                        rows.append(
                            Reservation(
                                segment_id=segment, agent_id=agent.agent_id, plan_id=agent.dispatch.plan_id,
                                t_in_s=t_in, t_out_s=min(t_out, now_s),
                            )
                        )  # fmt: skip
        return rows

    # -- persistence -----------------------------------------------------------------------------
    def export(self, *, with_history: bool = True) -> dict[str, Any]:
        """The dispatcher's state as JSON-able values; `with_history=False` leaves out the executed
        history and tracks (a shell that appends them elsewhere: the snapshot stays bounded)."""

        def dispatch_doc(d: Dispatch | None) -> dict[str, Any] | None:
            if d is None:
                return None
            cached = self._exported.get(d.agent_id)
            if cached is not None and cached[0] is d:  # a snapshot a turn: most plans did not change
                return cached[1]
            doc = {
                "plan_id": d.plan_id, "mission_index": d.mission_index, "goal": d.goal,
                "windows": [[s, a, None if math.isinf(b) else b] for s, a, b in d.windows],
                "times_s": d.times_s.tolist(), "points_m": d.points_m.tolist(),
            }  # fmt: skip
            self._exported[d.agent_id] = (d, doc)
            return doc

        for gone in set(self._exported) - set(self.agents):  # retired agents
            del self._exported[gone]

        return {
            "agents": {
                a.agent_id: {
                    "status": str(a.status), "segment": a.segment, "completed": a.completed, "goal": a.goal,
                    "plan_counter": a.plan_counter, "dispatch": dispatch_doc(a.dispatch),
                    "task_id": a.task_id, "stops": list(a.stops), "dismissed": a.dismissed,
                    "idle_since_s": a.idle_since_s, "aside": a.aside,
                }
                for a in self.agents.values()
            },
            "history": [[r.segment_id, r.agent_id, r.plan_id, r.t_in_s, r.t_out_s] for r in self.history]
            if with_history
            else [],
            "tracks": {a: [[t.tolist(), p.tolist()] for t, p in parts] for a, parts in self.tracks.items()}
            if with_history
            else {},
            "replans": self.replans,
            "rng": json.dumps(self.rng.bit_generator.state),  # its 128-bit integers as text (msgpack has 64)
            "start_margin": {"turnaround_s": list(self._turnaround), "needed_s": list(self._start_needed)},
        }  # fmt: skip

    def restore(self, document: Mapping[str, Any]) -> None:
        """Load the state written by `export` (the table is restored separately)."""
        for agent_id, doc in document["agents"].items():
            agent = self.agents.setdefault(agent_id, _Agent(agent_id))
            agent.status, agent.segment = AgentStatus(doc["status"]), doc["segment"]
            agent.completed = int(doc["completed"])
            agent.goal, agent.plan_counter = doc["goal"], int(doc["plan_counter"])
            agent.task_id, agent.stops = str(doc.get("task_id", "")), list(doc.get("stops", []))
            agent.dismissed, agent.idle_since_s = bool(doc.get("dismissed", False)), float(doc.get("idle_since_s", 0.0))
            agent.aside = bool(doc.get("aside", False))
            self.tracks.setdefault(agent_id, [])
            d = doc["dispatch"]
            agent.dispatch = (
                None
                if d is None
                else Dispatch(
                    agent_id=agent_id, plan_id=d["plan_id"], mission_index=int(d["mission_index"]), goal=d["goal"],
                    windows=tuple((s, float(a), math.inf if b is None else float(b)) for s, a, b in d["windows"]),
                    times_s=np.array(d["times_s"], dtype=np.float64),
                    points_m=np.array(d["points_m"], dtype=np.float64).reshape(-1, 2),
                )
            )  # fmt: skip
        self.history = [
            Reservation(segment_id=s, agent_id=a, plan_id=p, t_in_s=float(t0), t_out_s=float(t1))
            for s, a, p, t0, t1 in document["history"]
        ]
        self.tracks = {
            a: [(np.array(t, dtype=np.float64), np.array(p, dtype=np.float64).reshape(-1, 2)) for t, p in parts]
            for a, parts in document.get("tracks", {}).items()
        }
        self.replans = int(document["replans"])
        rng = document["rng"]
        self.rng.bit_generator.state = json.loads(rng) if isinstance(rng, str) else rng
        margin = document.get("start_margin", {})  # a restarted host starts with what it measured
        self._turnaround.extend(float(x) for x in margin.get("turnaround_s", ()))
        self._start_needed.extend(float(x) for x in margin.get("needed_s", ()))
