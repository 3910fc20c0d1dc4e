"""Inputs and outputs of the traffic core (`traffic.controller.TrafficController`), as values.

In the style of h11's `_events.py`: every input the core can be fed and every output it hands back
is a frozen dataclass here; the core never touches a socket, a clock, a thread or a file. Times
are mission seconds (`now_s`, the host's mission clock; `t_s`, the time a state was taken).

Inputs                                   Outputs
    MissionStarted(positions, now_s)         PlanToSend(dispatch)
    StateArrived(agent_id, t_s, ...)         Note(text, level, t_s, progress)
    AgentLost(agent_id, now_s)               HistoryAppended(rows)      (persist: append only)
    AgentDisconnected(agent_id, now_s)       (its segment held, the agents due there re-planned)
    AgentReconnected(agent_id, now_s)        (re-planned from where it last reported)
    Tick(now_s, turnaround_s)                StateChanged()             (persist: a snapshot is due)
    RollingVerdict(now_s)                    (serving: the validator on the recent past, when due)
    PlanWithheld(agent_id, plan_id, late_s)  (a plan from rest not sent: it would arrive late)
    PlansWithheld(plans)                     (every plan a turn held back, at once)
    ReservationsQuery(t_from_s, agent_id)    ReservationsAnswer(version, rows)
                                             MissionFinished(now_s)
  serving tasks (issue 11):
    TaskSubmitted(stops, ..., now_s)         TaskAnswer(task_id, error)   (submit, cancel, dismiss)
    TaskCancelled(task_id, now_s)            TaskChanged(task)            (the event stream; persist)
    TaskQuery(task_id, state, agent, limit)  TaskRows(tasks, counts)
    AgentJoined(agent_id, x_m, y_m, ...)     AgentRetired(agent_id, reason)  (send it a stop)
    AgentDismissed(agent_id, now_s)          TasksArchived(tasks)         (persist: append only)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from corridor.traffic.dispatcher import Dispatch
from corridor.traffic.occupancy import Reservation
from corridor.traffic.tasks import Task

Level = Literal["INFO", "WARN", "ERROR"]


# -- inputs -----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class MissionStarted:
    """Exploration is over: every agent holds the segment nearest to it and gets its first mission."""

    positions: Mapping[str, tuple[float, float]]
    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class StateArrived:
    """An agent's state report, already decoded and checked (sender = agent_id, seq newer).
    `t_s` is the mission time at which the agent took it; `now_s` when the host got it."""

    agent_id: str
    t_s: float
    now_s: float
    x_m: float
    y_m: float
    mode: str
    plan_id: str


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentLost:
    agent_id: str
    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentDisconnected:
    """The agent's liveliness token went (issue 10): not yet lost (grace period)."""

    agent_id: str
    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentReconnected:
    """The agent's token is back within the grace period."""

    agent_id: str
    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class Tick:
    """Time passes: waiting agents are retried, past windows expire. `turnaround_s`: the longest
    the shell took since the last tick (mission s), from taking an input to sending the plans it
    made (its thread's backlog, the core, the store): new plans start at least that much later."""

    now_s: float
    turnaround_s: float = 0.0


@dataclass(frozen=True, slots=True, kw_only=True)
class PlanWithheld:
    """The shell did not send a plan from rest: at its turn's end it would reach its agent `late_s`
    after its motion began. The core holds the agent where it stands and plans it again."""

    agent_id: str
    plan_id: str
    late_s: float
    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class PlansWithheld:
    """Every plan one turn of the shell held back (`PlanWithheld`), handed over at once: none of
    them was sent, so every such agent stands where it was before any of them is planned again
    (one by one, an agent could not hold the segment it stands on: another withheld plan of the
    same turn had it, and was dropped only after)."""

    plans: tuple[PlanWithheld, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class RollingVerdict:
    """Serving: run the validator on the recent past if it is due (every `VERDICT_EVERY_S`). Its
    own input, fed after the tick's plans are out: it is the core's longest computation, and
    plans that wait behind it reach their robots late."""

    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class ReservationsQuery:
    t_from_s: float
    agent_id: str | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class Resumed:
    """A restarted host has restored the core: where each agent stands (its first reports)."""

    positions: Mapping[str, tuple[float, float]]
    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskSubmitted:
    """An operator submits a task (stops as written: dock:<n>, place:<name>, xy:<x>,<y>)."""

    stops: tuple[str, ...]
    now_s: float
    assign_to: str = ""
    agent_type: str = ""
    priority: int = 0
    earliest_start_s: float = 0.0
    request_key: str = ""  # the requester and its request id: sent again, it makes no second task


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskCancelled:
    task_id: str
    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskQuery:
    task_id: str = ""
    state: str = ""
    agent: str = ""
    limit: int = 100


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentJoined:
    """An agent the core does not know reports from (x_m, y_m): admitted if it stands in the AN."""

    agent_id: str
    x_m: float
    y_m: float
    agent_type: str
    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentDismissed:
    """Out of service after its current task."""

    agent_id: str
    now_s: float


Input = (
    MissionStarted | StateArrived | AgentLost | AgentDisconnected | AgentReconnected | Tick | RollingVerdict
    | PlanWithheld | PlansWithheld | ReservationsQuery | TaskSubmitted | TaskCancelled | TaskQuery | AgentJoined
    | AgentDismissed | Resumed
)  # fmt: skip


# -- outputs ----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class PlanToSend:
    dispatch: Dispatch
    as_is: bool = False  # send it even if it arrives late (the core refused to hold it back)


@dataclass(frozen=True, slots=True, kw_only=True)
class Note:
    """Something to log and record; `progress` ones are also shown to the person running it."""

    text: str
    level: Level
    t_s: float
    progress: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class HistoryAppended:
    """Windows that are over (executed history): append them, never rewrite them."""

    rows: tuple[Reservation, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class HistoryTrimmed:
    """A service that runs for days keeps a bounded history: rows ending before `before_s` were
    validated (rolling verdict) and may be deleted."""

    before_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class StateChanged:
    """The dispatcher or the table changed: the shell persists a snapshot before sending plans."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ReservationsAnswer:
    version: int
    rows: tuple[Reservation, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class MissionFinished:
    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskAnswer:
    """The reply to a submit, cancel or dismiss: `error` empty on success."""

    task_id: str = ""
    error: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskChanged:
    task: Task
    t_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskRows:
    tasks: tuple[Task, ...]
    counts: Mapping[str, int]
    error: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentRetired:
    """Send the agent a stop: dismissed and parked, or refused when it joined."""

    agent_id: str
    reason: str


@dataclass(frozen=True, slots=True, kw_only=True)
class TasksArchived:
    tasks: tuple[Task, ...]


Output = (
    PlanToSend | Note | HistoryAppended | StateChanged | ReservationsAnswer | MissionFinished | TaskAnswer
    | TaskChanged | TaskRows | AgentRetired | TasksArchived | HistoryTrimmed
)  # fmt: skip
