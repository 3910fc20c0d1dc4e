"""Missions of a multi-type fleet executed in-process by perfect agents (no processes, no Zenoh).

The same `missions.Dispatcher` the host runs, on a `fleet_types.TypedLayout`: agents start on the
lane segment nearest their position, every agent drives its dispatched trajectory exactly and
reports "parked" when its plan ends. Afterwards the independent validator checks the executed
windows and trajectories (with each agent's own radius), `execution.min_separation` gives the
separation margin and `obstacle_margin` the margin every executed pose keeps from the TRUE
obstacles (when a ground truth is given).

**Where agents start.** Every agent starts on the free lane segment nearest to where it stands (in
agent-id order, as `Dispatcher.start` picks), if the part of the lane graph that segment lies in
(`LaneGraph.parts`: its strongly connected parts) has a dock to spare for it: a part with k docks
carries k − 1 agents (each needs a dock of its own to park at and a free one to drive to). On an
explored map the area of navigation can fall into parts (rooms whose doors the map knows too
poorly), and the lanes with it; an agent whose own part has no dock to spare starts on the nearest
free segment of a part that has one instead, and `FleetRun.moved_m` says how far that is from
where it stood; an agent for which no part has room is not placed at all (`FleetRun.unplaced`),
its missions stay undone and the run fails, naming it.

This is what `corridor bench navigation` runs per row, and the check that a layout built on an
explored map is safe on the real one; the fleet over Zenoh (`corridor up --mix`) reports the same
figures from the agents' own state messages.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.execution import min_separation
from corridor.traffic.fleet_types import TypedLayout
from corridor.traffic.lanes import LaneGraph
from corridor.traffic.missions import Dispatch, Dispatcher, MissionParams
from corridor.traffic.obstacle_margin import ObstacleMarginReport, obstacle_margins
from corridor.traffic.occupancy import OccupancyTable
from corridor.traffic.validate import Trajectory, validate
from corridor.traffic.world import Workspace


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class FleetRun:
    missions: int
    missions_completed: int
    conflicts: int
    min_separation_margin_m: float
    obstacle: ObstacleMarginReport | None
    replans: int
    agents_stuck: tuple[str, ...]
    sim_time_s: float
    moved_m: dict[str, float] = field(default_factory=dict)  # agents started in another part: how far
    unplaced: tuple[str, ...] = ()  # agents no part of the lanes had room for (module docstring)

    @property
    def failure(self) -> str | None:
        if self.conflicts:
            return f"{self.conflicts} conflict(s)"
        if self.obstacle is not None and not self.obstacle.ok:
            worst = min(self.obstacle.agents, key=lambda a: a.margin_m)
            return f"{worst.agent_id} ({worst.type_name}) came {-worst.margin_m:.3f} m into a true obstacle"
        if self.agents_stuck:
            return f"agents stuck: {', '.join(self.agents_stuck)}"
        if self.unplaced:
            return (
                f"agents not placed: {', '.join(self.unplaced)} (no part of the lanes has a dock to spare for them;"
                f" {self.missions - self.missions_completed} mission(s) left undone)"
            )
        if self.missions_completed < self.missions:
            return f"{self.missions - self.missions_completed} mission(s) left undone"
        return None


@dataclass(frozen=True, slots=True, kw_only=True)
class Placement:
    """Where the agents start (module docstring)."""

    segments: dict[str, str]  # agent → the lane segment it starts on
    moved_m: dict[str, float]  # agents started in another part than the one they stand in: how far
    unplaced: tuple[str, ...]


def place_agents(lanes: LaneGraph, docks: Sequence[str], positions: Mapping[str, tuple[float, float]]) -> Placement:
    """Each agent's start segment (module docstring). First every agent whose nearest free
    segment lies in a part with a dock to spare, in agent-id order; then the others, each in the
    nearest part where it has two docks to itself (crowded parts deadlock: four agents in a part
    of five docks on a dead-end corridor waited for each other), else in the nearest with a dock
    to spare; past the room of every part, in the nearest part with docks at all (a fleet larger
    than the docks waits, and the dispatcher breaks its gridlocks). Unplaced: no part has a dock."""
    part_of = lanes.parts()
    docks_in = Counter(part_of[d] for d in docks)
    carried: Counter[int] = Counter()
    lane_ids = [s for s, seg in lanes.segments.items() if seg.kind == "lane"]
    parts = np.array([part_of[s] for s in lane_ids], dtype=np.int64)
    middles = np.array([lanes.midpoint(s) for s in lane_ids], dtype=np.float64).reshape(-1, 2)
    free = np.ones(len(lane_ids), dtype=np.bool_)
    segments: dict[str, str] = {}
    moved: dict[str, float] = {}

    def take(agent_id: str, index: int) -> None:
        free[index] = False
        carried[int(parts[index])] += 1
        segments[agent_id] = lane_ids[index]

    def distances(agent_id: str) -> NDArray[np.float64]:
        x, y = positions[agent_id]
        return np.where(free, np.hypot(middles[:, 0] - x, middles[:, 1] - y), np.inf)

    away: list[str] = []
    for agent_id in sorted(positions):
        distance = distances(agent_id)
        nearest = int(np.argmin(distance)) if np.isfinite(distance).any() else -1
        if nearest >= 0 and carried[int(parts[nearest])] < docks_in[int(parts[nearest])] - 1:
            take(agent_id, nearest)
        else:
            away.append(agent_id)
    unplaced: list[str] = []
    for agent_id in away:
        distance = distances(agent_id)
        for two_to_itself in (True, False):
            room = {p: n // 2 if two_to_itself else n - 1 for p, n in docks_in.items()}
            roomy = np.array([carried[p] < room.get(p, 0) for p in parts.tolist()], dtype=np.bool_)
            elsewhere = np.where(roomy, distance, np.inf)
            if np.isfinite(elsewhere).any():
                nearest = int(np.argmin(elsewhere))
                moved[agent_id] = float(distance[nearest])
                take(agent_id, nearest)
                break
        else:  # no part has room: more agents than docks; they wait where docks are (gridlocks are broken)
            with_docks = np.array([docks_in.get(p, 0) > 0 for p in parts.tolist()], dtype=np.bool_)
            anywhere = np.where(with_docks, distance, np.inf)
            if np.isfinite(anywhere).any():
                nearest = int(np.argmin(anywhere))
                if distance[nearest] > float(np.min(distance)) + 1e-9:
                    moved[agent_id] = float(distance[nearest])
                take(agent_id, nearest)
            else:
                unplaced.append(agent_id)
    return Placement(segments=segments, moved_m=moved, unplaced=tuple(unplaced))


def run_fleet(
    layout: TypedLayout,
    *,
    type_of: Mapping[str, str],
    positions: Mapping[str, tuple[float, float]],
    missions_per_agent: int,
    seed: int = 0,
    speed_mps: float | None = None,
    until_s: float = 5000.0,
    step_s: float = 0.5,
    truth: Workspace | None = None,
) -> FleetRun:
    """Run every agent's missions to the end (or `until_s`); see the module docstring.

    `speed_mps` defaults to the slowest type's v_max (the Dispatcher plans one speed for all).
    Error handling: raises KeyError naming an agent whose type the layout does not know.
    """
    for agent_id, name in type_of.items():
        if name not in layout.specs:
            raise KeyError(f"agent {agent_id!r} has type {name!r}, the layout knows {sorted(layout.specs)}")
    speed = min(layout.specs[name].motion.v_max_mps for name in type_of.values()) if speed_mps is None else speed_mps
    placement = place_agents(layout.lanes, layout.docks, {a: positions[a] for a in type_of})
    dispatcher = Dispatcher(
        lanes=layout.lanes, table=OccupancyTable(), docks=layout.docks, agent_ids=list(placement.segments),
        params=MissionParams(missions_per_agent=missions_per_agent, speed_mps=speed, seed=seed),
    )  # fmt: skip
    # each agent at the middle of its start segment: the dispatcher takes that segment (it is free)
    starts = {a: layout.lanes.midpoint(s) for a, s in placement.segments.items()}
    plans: dict[str, Dispatch] = {d.agent_id: d for d in dispatcher.start(starts, 0.0)}
    now = 0.0
    while not dispatcher.finished and now < until_s:
        now += step_s
        for agent_id, d in list(plans.items()):
            parked = math.isinf(d.windows[-1][2]) and str(d.windows[-1][0]) == d.goal
            if parked and now >= d.times_s[-1]:
                for new in dispatcher.on_arrived(agent_id, d.plan_id, now):
                    plans[new.agent_id] = new
        for new in dispatcher.retry(now):
            plans[new.agent_id] = new
    radii = {agent_id: layout.specs[name].radius_m for agent_id, name in type_of.items()}
    tracks = dispatcher.executed_tracks(now)
    trajectories = {a: Trajectory(t_s=t, xy_m=p) for a, (t, p) in tracks.items()}
    conflicts = validate(
        dispatcher.executed_windows(now), conflicting=layout.lanes.conflicting, trajectories=trajectories,
        radii_m={a: radii[a] for a in tracks},
    )  # fmt: skip
    separation = min_separation({a: (t, p[:, 0], p[:, 1]) for a, (t, p) in tracks.items()}, radii)
    obstacle = None
    if truth is not None:
        obstacle = obstacle_margins(
            truth, {a: np.asarray(p) for a, (_, p) in tracks.items()}, radius_of=radii, type_of=dict(type_of)
        )
    return FleetRun(
        missions=missions_per_agent * len(type_of),
        missions_completed=dispatcher.missions_completed,
        conflicts=len(conflicts),
        min_separation_margin_m=separation.margin_m,
        obstacle=obstacle,
        replans=dispatcher.replans,
        agents_stuck=tuple(dispatcher.stuck),
        sim_time_s=now,
        moved_m=placement.moved_m,
        unplaced=placement.unplaced,
    )
