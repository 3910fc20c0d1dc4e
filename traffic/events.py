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
    Tick(now_s)                              StateChanged()             (persist: a snapshot is due)
    ReservationsQuery(t_from_s, agent_id)    ReservationsAnswer(version, rows)
                                             MissionFinished(now_s)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from corridor.traffic.dispatcher import Dispatch
from corridor.traffic.occupancy import Reservation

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
    """Time passes: waiting agents are retried, past windows expire."""

    now_s: float


@dataclass(frozen=True, slots=True, kw_only=True)
class ReservationsQuery:
    t_from_s: float
    agent_id: str | None = None


Input = MissionStarted | StateArrived | AgentLost | AgentDisconnected | AgentReconnected | Tick | ReservationsQuery


# -- outputs ----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True, kw_only=True)
class PlanToSend:
    dispatch: Dispatch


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
class StateChanged:
    """The dispatcher or the table changed: the shell persists a snapshot before sending plans."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ReservationsAnswer:
    version: int
    rows: tuple[Reservation, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class MissionFinished:
    now_s: float


Output = PlanToSend | Note | HistoryAppended | StateChanged | ReservationsAnswer | MissionFinished
