"""The Rerun recording of a run (DESIGN §4): the only module of the host that imports rerun.

One recording per run, saved to a `.rrd` file. Everything lives in the world frame in metres:
grids are `rr.GridMap`s (row 0 at the origin, like a ROS OccupancyGrid, which is our layout), the
rest are 3D primitives at z = 0, so one 3D view shows the map, agents, rays and paths together.

Timelines: `step` (exploration round) and `sim_time` (mission seconds).

Entities:
    world/truth                 ground-truth occupancy (static)
    world/pf                    the PF map u_j (eqs 9-10), per round
    world/free                  the 2D projection: free / unknown / obstacle, per round
    world/agents/<id>           pose (point), world/agents/<id>/rays (16 sonar rays), .../path
    metrics/coverage, metrics/pf_rms_error, metrics/free_space_iou, metrics/scans   per round
    world/an/<type>, world/roadmap/{safe,fast}, world/plan/...   area of navigation, roadmaps, sample paths
    world/lanes, world/segments, world/docks                     lanes; segments coloured by occupancy on sim_time
    world/agents/<id>/plan      the plan an agent was sent (sim_time)
    events                      text log of plans, faults, losses, re-plans
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr
from numpy.typing import NDArray

if TYPE_CHECKING:
    from corridor.host.fleet import Layout

from corridor.protocol.messages import AgentState
from corridor.traffic.exploration import ExplorationResult, ScanRecord
from corridor.traffic.lanes import LaneGraph
from corridor.traffic.missions import Dispatch
from corridor.traffic.navarea import AreaOfNavigation
from corridor.traffic.occupancy import OccupancyTable
from corridor.traffic.pfmap import MapMetrics, PFParams, PFSnapshot, project_free
from corridor.traffic.robot import Pose
from corridor.traffic.sonar import sensor_directions_rad
from corridor.traffic.world import Workspace

PALETTE = [
    (230, 25, 75),
    (60, 180, 75),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
    (210, 245, 60),
    (250, 190, 190),
    (0, 128, 128),
]


def agent_colour(agent_id: str) -> tuple[int, int, int]:
    return PALETTE[sum(agent_id.encode()) % len(PALETTE)]


def grid_map(values_u8: NDArray[np.uint8], resolution_m: float, *, colormap: str = "RvizMap") -> rr.GridMap:
    height, width = values_u8.shape
    return rr.GridMap(
        data=np.ascontiguousarray(values_u8).tobytes(),
        format=rr.components.ImageFormat(width=width, height=height, color_model="L", channel_datatype="U8"),
        cell_size=resolution_m,
        translation=[0.0, 0.0, 0.0],
        colormap=getattr(rr.components.Colormap, colormap),
    )


class Recorder:
    """Writes one `.rrd` file. Use as a context manager or call `close()`."""

    def __init__(self, path: str | Path, *, pf: PFParams, application_id: str = "corridor") -> None:
        self.path = str(path)
        Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self.pf = pf
        self.rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()))
        self.rec.save(self.path)
        self._resolution_m = 1.0

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()

    # -- exploration -------------------------------------------------------------------------
    def log_truth(self, workspace: Workspace) -> None:
        self._resolution_m = workspace.resolution_m
        occupied = np.where(workspace.occupied, 100, 0).astype(np.uint8)
        self.rec.log("world/truth", grid_map(occupied, workspace.resolution_m), static=True)

    def log_round(
        self,
        *,
        step: int,
        snapshot: PFSnapshot,
        scans: Sequence[ScanRecord],
        metrics: MapMetrics,
        trajectories: Mapping[str, Sequence[Pose]],
    ) -> None:
        """One exploration round: PF map, its 2D projection, scans, paths and metrics."""
        self.rec.set_time("step", sequence=step)
        self.log_pf(snapshot.u)
        self.log_free(snapshot)
        for scan in scans:
            self._log_scan(scan)
        self.log_paths(trajectories)
        self.log_metrics(
            {
                "coverage": metrics.coverage,
                "pf_rms_error": metrics.pf_rms_error,
                "free_space_iou": metrics.free_space_iou,
                "scans": float(snapshot.n_scans),
            }
        )

    def log_pf(self, u: NDArray[np.float32]) -> None:
        values = np.nan_to_num(np.asarray(u, dtype=np.float64), nan=0.0)
        top = float(values.max()) if values.size and values.max() > 0 else 1.0
        scaled = (np.clip(values / top, 0.0, 1.0) * 254).astype(np.uint8)
        self.rec.log("world/pf", grid_map(scaled, self._resolution_m, colormap="Viridis"))

    def log_free(self, snapshot: PFSnapshot) -> None:
        tri = project_free(snapshot, threshold=self.pf.free_threshold, obstacle_share_max=self.pf.obstacle_share_max)
        # RvizMap: 0 free (white), 100 occupied (black), 255 unknown
        free_u8 = np.full(tri.shape, 255, dtype=np.uint8)
        free_u8[tri > 0] = 0
        free_u8[tri < 0] = 100
        self.rec.log("world/free", grid_map(free_u8, self._resolution_m))

    def log_paths(self, trajectories: Mapping[str, Sequence[Pose]]) -> None:
        for agent_id, poses in trajectories.items():
            if len(poses) >= 2:
                strip = [[p.x_m, p.y_m, 0.0] for p in poses]
                self.rec.log(f"world/agents/{agent_id}/path", rr.LineStrips3D([strip], colors=[agent_colour(agent_id)]))

    def log_metrics(self, values: Mapping[str, float]) -> None:
        for name, value in values.items():
            if math.isfinite(value):
                self.rec.log(f"metrics/{name}", rr.Scalars(float(value)))

    def _log_scan(self, scan: ScanRecord) -> None:
        pose = scan.pose
        colour = agent_colour(scan.agent_id)
        entity = f"world/agents/{scan.agent_id}"
        self.rec.log(
            entity, rr.Points3D([[pose.x_m, pose.y_m, 0.0]], colors=[colour], radii=[0.3], labels=[scan.agent_id])
        )
        directions = sensor_directions_rad(pose.heading_rad, len(scan.ranges_m))
        ranges = np.asarray(scan.ranges_m, dtype=np.float64)
        ends_x = pose.x_m + ranges * np.cos(directions)
        ends_y = pose.y_m + ranges * np.sin(directions)
        strips = [[[pose.x_m, pose.y_m, 0.0], [float(x), float(y), 0.0]] for x, y in zip(ends_x, ends_y, strict=True)]
        self.rec.log(f"{entity}/rays", rr.LineStrips3D(strips, colors=[colour], radii=[0.02]))

    # -- mission phase -----------------------------------------------------------------------
    def log_type_areas(self, areas: Mapping[str, AreaOfNavigation]) -> None:
        """world/an/<type>: the area of navigation of every agent type of the fleet (static)."""
        from corridor.host.record_planning import log_area_of_navigation

        for an in areas.values():
            log_area_of_navigation(self.rec, an)

    def log_layout(self, layout: Layout) -> None:
        """The AN, both roadmaps, a sample safe and fast path, lanes, segments and docks (static)."""
        from corridor.host.record_planning import log_planning
        from corridor.host.record_traffic import log_lanes

        routes, paths = [], []
        for start, goal in layout.planner.sample_endpoints(1, seed=0):
            for mode in ("safe", "fast"):
                try:
                    planned = layout.planner.plan(start, goal, mode=mode)
                except ValueError:
                    continue
                routes.append(planned.route)
                paths.append(planned.path)
        log_planning(
            self.rec, layout.an, safe_roadmap=layout.planner.safe_roadmap, fast_roadmap=layout.planner.fast_roadmap,
            routes=routes, paths=paths,
        )  # fmt: skip
        log_lanes(self.rec, layout.lanes)
        docks = [layout.lanes.segments[d].polyline_m[0] for d in layout.docks]
        self.rec.log(
            "world/docks",
            rr.Points3D([[float(x), float(y), 0.0] for x, y in docks], radii=0.2, colors=[(255, 215, 0)],
                        labels=list(layout.docks)),
            static=True,
        )  # fmt: skip

    def log_dispatch(self, dispatch: Dispatch, *, now_s: float) -> None:
        """A plan sent to an agent: its trajectory (planned) on `sim_time`."""
        self.rec.set_time("sim_time", duration=max(now_s, 0.0))
        strip = [[float(x), float(y), 0.0] for x, y in dispatch.points_m]
        self.rec.log(
            f"world/agents/{dispatch.agent_id}/plan",
            rr.LineStrips3D([strip], colors=[agent_colour(dispatch.agent_id)], radii=0.05, labels=[dispatch.plan_id]),
        )
        self.rec.log("events", rr.TextLog(f"{dispatch.agent_id}: plan {dispatch.plan_id} to {dispatch.goal}"))

    def log_reservations(self, lanes: LaneGraph, table: OccupancyTable, agent_id: str, *, horizon_s: float) -> None:
        """The agent's reserved windows as a space-time chart (reservations/<agent_id>)."""
        from corridor.host.record_traffic import log_reserved_windows

        log_reserved_windows(self.rec, lanes, table.reservations(agent_id=agent_id), horizon_s=horizon_s)

    def log_agent_state(self, state: AgentState) -> None:
        self.rec.set_time("sim_time", duration=state.sim_time_s)
        self.rec.log(
            f"world/agents/{state.agent_id}",
            rr.Points3D([[state.x_m, state.y_m, 0.0]], colors=[agent_colour(state.agent_id)], radii=[0.25],
                        labels=[state.agent_id]),
        )  # fmt: skip

    def log_occupancy(self, lanes: LaneGraph, table: OccupancyTable, *, now_s: float) -> None:
        from corridor.host.record_traffic import log_occupancy

        log_occupancy(self.rec, lanes, table, t_s=max(now_s, 0.0))

    # -- events --------------------------------------------------------------------------------
    def log_event(
        self, text: str, *, level: str = "INFO", sim_time_s: float | None = None, step: int | None = None
    ) -> None:
        if sim_time_s is not None:
            self.rec.set_time("sim_time", duration=sim_time_s)
        if step is not None:
            self.rec.set_time("step", sequence=step)
        self.rec.log("events", rr.TextLog(text, level=level))


def record_exploration(path: str | Path, workspace: Workspace, result: ExplorationResult) -> str:
    """Re-log an in-process exploration (`corridor explore --record`) with the entities and
    timelines of a `corridor up` recording."""
    with Recorder(path, pf=result.config.pf) as recorder:
        recorder.log_truth(workspace)
        paths: dict[str, list[Pose]] = {}
        for round_record, report in zip(result.rounds, result.reports, strict=True):
            recorder.rec.set_time("step", sequence=round_record.step)
            recorder.log_pf(round_record.u)
            for scan in round_record.scans:
                recorder._log_scan(scan)
                paths.setdefault(scan.agent_id, []).append(scan.pose)
            recorder.log_paths(paths)
            recorder.log_metrics(
                {
                    "coverage": report.coverage,
                    "pf_rms_error": report.pf_rms_error,
                    "free_space_iou": report.free_space_iou,
                    "scans": float(report.n_scans),
                }
            )
        recorder.log_free(result.snapshot)
        return recorder.path
