"""A host's recording without the host: the map, the layout and per tick what `host.fleet` logs
(agent states, a metric, the occupancy), on small sites of every seeded map family."""

from __future__ import annotations

import time
from functools import cache

import numpy as np

from corridor.host.recorder import Recorder
from corridor.protocol.messages import AgentState
from corridor.traffic import mapgen
from corridor.traffic.controller import Layout, build_layout
from corridor.traffic.occupancy import OccupancyTable
from corridor.traffic.world import Workspace

# Small sites of every family (seeds whose maps have room for the docks of 2 agents).
SITES = {
    "floor_plan": (0, {"width_cells": 60, "height_cells": 40, "room_cells": 14, "corridor_cells": 5}),
    "aisle_warehouse": (1, {"shelf_columns": 3, "shelf_rows": 3, "shelf_length": 6, "aisle_cells": 4,
                            "margin_cells": 4}),
    "cave": (2, {"width_cells": 48, "height_cells": 32}),
    "random_grid": (2, {"width_cells": 32, "height_cells": 32, "density": 0.04}),
}  # fmt: skip
LAYOUT_ENTITIES = {"world/truth", "world/an/sim", "world/roadmap/safe", "world/lanes", "world/docks", "legend"}


@cache
def site(family: str) -> tuple[Workspace, Layout]:
    seed, options = SITES[family]
    workspace = mapgen.as_workspace(mapgen.generate(family, seed=seed, **options), name=f"{family}-{seed}")
    grid = np.where(workspace.free, 1, -1).astype(np.int8)
    layout = build_layout(
        grid, resolution_m=workspace.resolution_m, robot_radius_m=0.25, navigation_error_m=0.1, segment_length_m=1.0,
        n_agents=2,
    )  # fmt: skip
    return workspace, layout


def state(agent_id: str, k: int, t_s: float) -> AgentState:
    return AgentState(
        agent_id=agent_id, seq=k, stamp_ns=time.time_ns(), mode="executing", x_m=2.0 + 0.1 * k, y_m=2.0,
        heading_rad=0.0, speed_mps=0.2, sim_time_s=t_s, plan_id="p1", progress=0.0, note="",
    )  # fmt: skip


def start_service(recorder: Recorder, family: str) -> Layout:
    """The map (truth and an explored map on step 0) and the layout, as the host logs them."""
    workspace, layout = site(family)
    recorder.log_truth(workspace)
    recorder._on_step(0)
    recorder.log_pf(np.where(workspace.free, 5.0, 0.0).astype(np.float32))
    recorder.log_layout(layout)
    return layout


def ticks(recorder: Recorder, layout: Layout, first: int, count: int, *, pause_s: float = 0.0) -> None:
    """Ticks first .. first + count - 1 (sim time 0.5 s apart): an agent state, `metrics/tick` = k,
    the occupancy (whose flush is where the recorder rotates)."""
    table = OccupancyTable()
    for k in range(first, first + count):
        t_s = 0.5 * k
        recorder.log_agent_state(state("r1", k, t_s))
        recorder._on_sim_time(t_s)
        recorder.log_metrics({"tick": float(k)})
        recorder.log_occupancy(layout.lanes, table, now_s=t_s)
        if pause_s:
            time.sleep(pause_s)


def run_service(recorder: Recorder, family: str, count: int, *, pause_s: float = 0.0) -> None:
    ticks(recorder, start_service(recorder, family), 0, count, pause_s=pause_s)
