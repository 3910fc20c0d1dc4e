"""Admission of agent reports by meaning, with the host's map, clock and limits (pure).

`protocol.messages` bounds every field by what it can mean anywhere (|x| ≤ 100 km, times ≤ 10^7 s,
speeds ≤ 100 m/s); this module adds what only the host knows:

- a pose lies inside the map's extent plus `margin_m` (0 for scans: they are folded into the map's
  grid; 1 m for states: a robot may drift a little, never to another building): `outside_map`;
- a mission time lies within `[now − past_s, now + future_s]` of the host's mission clock (an
  agent's clock skewed by a day would otherwise stretch every track to a day): `time_window`;
- a mission time does not go backwards on an agent's track: `time_backwards`;
- a reported speed is within the agent type's limit (with a tolerance for numeric noise):
  `speed_limit`; a reported jump between two consecutive reports is not faster than the limit
  allows either: `teleport`;
- a scan's sensor count is the host's: `sensor_count`; its ranges are within its max range
  (the codec's rule) and that max range is the host's sonar's: `sensor_range`.

Every check returns None (admitted) or the reason (a short snake_case word, counted by the host
per reason and per agent). Nothing here allocates more than O(1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

OUTSIDE_MAP = "outside_map"
TIME_WINDOW = "time_window"
TIME_BACKWARDS = "time_backwards"
SPEED_LIMIT = "speed_limit"
TELEPORT = "teleport"
SENSOR_COUNT = "sensor_count"
SENSOR_RANGE = "sensor_range"


@dataclass(frozen=True, slots=True, kw_only=True)
class MapExtent:
    """The world frame's rectangle: [0, width_m] × [0, height_m] (origin at the lower-left corner)."""

    width_m: float
    height_m: float
    margin_m: float = 1.0

    def contains(self, x_m: float, y_m: float) -> bool:
        m = self.margin_m
        return -m <= x_m < self.width_m + m and -m <= y_m < self.height_m + m


@dataclass(frozen=True, slots=True, kw_only=True)
class Limits:
    max_speed_mps: float = 5.0  # the agent type's top speed (the host's agents drive 1-3 m/s)
    speed_tolerance: float = 1.5  # reported speeds up to limit × tolerance pass (numeric noise)
    past_s: float = 600.0  # a report may be this far behind the mission clock (sim s) ...
    future_s: float = 60.0  # ... and this far ahead of it (clock skew, sim s)
    jump_slack_m: float = 2.0  # a jump between two reports may exceed speed × dt by this much


def check_pose(extent: MapExtent, x_m: float, y_m: float) -> str | None:
    if not (math.isfinite(x_m) and math.isfinite(y_m)) or not extent.contains(x_m, y_m):
        return OUTSIDE_MAP
    return None


def check_scan(
    extent: MapExtent,
    *,
    x_m: float,
    y_m: float,
    n_sensors: int,
    max_range_m: float,
    expected_sensors: int,
    expected_max_range_m: float,
) -> str | None:
    if n_sensors != expected_sensors:
        return SENSOR_COUNT
    if not math.isclose(max_range_m, expected_max_range_m, rel_tol=1e-6, abs_tol=1e-9):
        return SENSOR_RANGE
    return check_pose(extent, x_m, y_m)


@dataclass(frozen=True, slots=True, kw_only=True)
class Report:
    """The previous admitted report of one agent (mission time and position)."""

    t_s: float
    x_m: float
    y_m: float


def check_state(
    extent: MapExtent,
    limits: Limits,
    *,
    now_s: float,
    t_s: float,
    x_m: float,
    y_m: float,
    speed_mps: float,
    previous: Report | None,
) -> str | None:
    """A state at mission time `t_s` at (x, y), compared with the mission clock `now_s` and the
    agent's previous admitted report."""
    pose = check_pose(extent, x_m, y_m)
    if pose is not None:
        return pose
    if not (now_s - limits.past_s <= t_s <= now_s + limits.future_s):
        return TIME_WINDOW
    if speed_mps > limits.max_speed_mps * limits.speed_tolerance:
        return SPEED_LIMIT
    if previous is not None:
        dt = t_s - previous.t_s
        if dt < 0:
            return TIME_BACKWARDS
        reach = limits.max_speed_mps * limits.speed_tolerance * dt + limits.jump_slack_m
        if math.hypot(x_m - previous.x_m, y_m - previous.y_m) > reach:
            return TELEPORT
    return None


class DropLedger:
    """Every message the host dropped, counted per reason and per agent ("?" when the sender is
    unknown, e.g. a payload on a key that names no agent). Bounded: at most `max_agents` distinct
    agents are named, the rest are counted under "*" (a flood of invented ids cannot grow it)."""

    def __init__(self, *, max_agents: int = 4096) -> None:
        self.max_agents = max_agents
        self._counts: dict[tuple[str, str], int] = {}
        self._agents: set[str] = set()

    def count(self, reason: str, agent_id: str, n: int = 1) -> bool:
        """Count; True when this drop is worth a log line (the first 3 per reason and agent, then
        each power of two)."""
        if agent_id not in self._agents:
            if len(self._agents) >= self.max_agents:
                agent_id = "*"
            else:
                self._agents.add(agent_id)
        key = (reason, agent_id)
        total = self._counts[key] = self._counts.get(key, 0) + n
        return total <= 3 or (n == 1 and total & (total - 1) == 0)

    def rows(self) -> list[tuple[str, str, int]]:
        """(reason, agent, count), sorted."""
        counts = dict(self._counts)  # one C-level copy: safe while another thread counts
        return sorted((reason, agent, n) for (reason, agent), n in counts.items())

    def by_reason(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for (reason, _), n in dict(self._counts).items():
            out[reason] = out.get(reason, 0) + n
        return dict(sorted(out.items()))

    def by_agent(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for (reason, agent), n in sorted(dict(self._counts).items()):
            out.setdefault(agent, {})[reason] = n
        return out

    def total(self) -> int:
        return sum(dict(self._counts).values())


ARRIVAL_OFF_PLAN = "arrival_off_plan"
ARRIVAL_EARLY = "arrival_early"
ARRIVAL_UNSEEN = "arrival_unseen"
ARRIVAL_JUMP = "arrival_jump"


def check_arrival(
    limits: Limits,
    *,
    plan_end_s: float,
    plan_end_xy: tuple[float, float],
    t_s: float,
    x_m: float,
    y_m: float,
    previous: Report | None,
    position_tol_m: float = 0.5,
    time_tol_s: float = 1.0,
) -> str | None:
    """Whether a "parked" report may credit the mission of its plan: the agent is where the plan
    ends (within `position_tol_m`), not before the plan's end time (agents follow the plan's clock
    and can only be late), and its track leads there (an earlier report, from which the parked
    position is within reach at the speed limit). None: credit it; else the reason not to."""
    if math.hypot(x_m - plan_end_xy[0], y_m - plan_end_xy[1]) > position_tol_m:
        return ARRIVAL_OFF_PLAN
    if t_s < plan_end_s - time_tol_s:
        return ARRIVAL_EARLY
    if previous is None:
        return ARRIVAL_UNSEEN
    reach = limits.max_speed_mps * limits.speed_tolerance * max(t_s - previous.t_s, 0.0) + limits.jump_slack_m
    if math.hypot(x_m - previous.x_m, y_m - previous.y_m) > reach:
        return ARRIVAL_JUMP
    return None
