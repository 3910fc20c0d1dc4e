"""Missions of a multi-type fleet executed in-process by perfect agents (no processes, no Zenoh).

The same `missions.Dispatcher` the host runs, on a `fleet_types.TypedLayout`: agents start on the
lane segment nearest their position, every agent drives its dispatched trajectory exactly and
reports "parked" when its plan ends. Afterwards the independent validator checks the executed
windows and trajectories (with each agent's own radius), `execution.min_separation` gives the
separation margin and `obstacle_margin` the margin every executed pose keeps from the TRUE
obstacles (when a ground truth is given).

This is what `corridor bench navigation` runs per row, and the check that a layout built on an
explored map is safe on the real one; the fleet over Zenoh (`corridor up --mix`) reports the same
figures from the agents' own state messages.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from corridor.traffic.execution import min_separation
from corridor.traffic.fleet_types import TypedLayout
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

    @property
    def failure(self) -> str | None:
        if self.conflicts:
            return f"{self.conflicts} conflict(s)"
        if self.obstacle is not None and not self.obstacle.ok:
            worst = min(self.obstacle.agents, key=lambda a: a.margin_m)
            return f"{worst.agent_id} ({worst.type_name}) came {-worst.margin_m:.3f} m into a true obstacle"
        if self.agents_stuck:
            return f"agents stuck: {', '.join(self.agents_stuck)}"
        if self.missions_completed < self.missions:
            return f"{self.missions - self.missions_completed} mission(s) left undone"
        return None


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
    dispatcher = Dispatcher(
        lanes=layout.lanes, table=OccupancyTable(), docks=layout.docks, agent_ids=list(type_of),
        params=MissionParams(missions_per_agent=missions_per_agent, speed_mps=speed, seed=seed),
    )  # fmt: skip
    plans: dict[str, Dispatch] = {d.agent_id: d for d in dispatcher.start(positions, 0.0)}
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
    )
