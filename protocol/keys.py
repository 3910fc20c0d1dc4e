"""Every Zenoh key expression corridor uses (DESIGN §2). Nothing else in the tree spells a key.

corridor/<fleet>/agent/<agent_id>/scan     agent → host   Scan
corridor/<fleet>/agent/<agent_id>/state    agent → host   AgentState
corridor/<fleet>/agent/<agent_id>/cmd      host → agent   MoveCommand, MissionPlan, ...
corridor/<fleet>/host/status               host → all     HostStatus
corridor/<fleet>/host/plan                 queryable      single-agent planning
corridor/<fleet>/host/reservations         queryable      occupancy-table queries
corridor/<fleet>/host/task/submit          queryable      operator → host: TaskSubmit → TaskReply
corridor/<fleet>/host/task/cancel          queryable      operator → host: TaskCancel → TaskReply
corridor/<fleet>/host/task/query           queryable      operator → host: TaskQuery → TaskList
corridor/<fleet>/host/task/events          host → all     TaskEvent (a stream: every task transition)
corridor/<fleet>/host/fleet/command        queryable      operator → host: FleetCommand → TaskReply
corridor/<fleet>/alive/agent/<agent_id>    liveliness token of an agent
corridor/<fleet>/alive/host                liveliness token of the host
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "corridor"
DEFAULT_FLEET = "default"
HOST_ID = "host"  # the sender id of every message the host publishes
# Ids are single key chunks: no '/', no wildcards or other Zenoh-special characters.
ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class KeyError_(ValueError):
    """An id or key expression that corridor does not accept."""


def check_id(kind: str, value: str) -> str:
    if not ID_PATTERN.fullmatch(value):
        raise KeyError_(f"invalid {kind} {value!r}: use 1-64 of A-Z a-z 0-9 _ . -")
    return value


@dataclass(frozen=True, slots=True)
class Keys:
    """The key expressions of one fleet."""

    fleet: str = DEFAULT_FLEET

    def __post_init__(self) -> None:
        check_id("fleet", self.fleet)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.fleet}"

    def agent_scan(self, agent_id: str) -> str:
        return f"{self.prefix}/agent/{check_id('agent id', agent_id)}/scan"

    def agent_state(self, agent_id: str) -> str:
        return f"{self.prefix}/agent/{check_id('agent id', agent_id)}/state"

    def agent_cmd(self, agent_id: str) -> str:
        return f"{self.prefix}/agent/{check_id('agent id', agent_id)}/cmd"

    def agent_space(self, agent_id: str) -> str:
        """Everything under one agent's key space (for access control)."""
        return f"{self.prefix}/agent/{check_id('agent id', agent_id)}/**"

    @property
    def all_scans(self) -> str:
        return f"{self.prefix}/agent/*/scan"

    @property
    def all_states(self) -> str:
        return f"{self.prefix}/agent/*/state"

    @property
    def all_cmds(self) -> str:
        return f"{self.prefix}/agent/*/cmd"

    @property
    def host_status(self) -> str:
        return f"{self.prefix}/host/status"

    @property
    def host_plan(self) -> str:
        return f"{self.prefix}/host/plan"

    @property
    def host_reservations(self) -> str:
        return f"{self.prefix}/host/reservations"

    @property
    def task_submit(self) -> str:
        return f"{self.prefix}/host/task/submit"

    @property
    def task_cancel(self) -> str:
        return f"{self.prefix}/host/task/cancel"

    @property
    def task_query(self) -> str:
        return f"{self.prefix}/host/task/query"

    @property
    def task_events(self) -> str:
        return f"{self.prefix}/host/task/events"

    @property
    def fleet_command(self) -> str:
        return f"{self.prefix}/host/fleet/command"

    def alive_agent(self, agent_id: str) -> str:
        return f"{self.prefix}/alive/agent/{check_id('agent id', agent_id)}"

    @property
    def alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    @property
    def alive_host(self) -> str:
        return f"{self.prefix}/alive/host"

    def agent_id_of(self, key: str) -> str:
        """The agent id in `corridor/<fleet>/agent/<id>/...` or `.../alive/agent/<id>`.

        Error handling: raises KeyError_ if the key is not under this fleet's agent spaces.
        """
        parts = key.split("/")
        if len(parts) >= 4 and parts[0] == ROOT and parts[1] == self.fleet:
            if parts[2] == "agent":
                return check_id("agent id", parts[3])
            if parts[2] == "alive" and len(parts) == 5 and parts[3] == "agent":
                return check_id("agent id", parts[4])
        raise KeyError_(f"key {key!r} is not an agent key of fleet {self.fleet!r}")
