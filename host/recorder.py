"""The Rerun recording of a run (DESIGN §4): the host's entry point to rerun.

One recording per run, saved to a `.rrd` file and/or streamed live (`serve_port`: a gRPC server on
loopback a viewer connects to, with rerun's web viewer beside it on `web_port`; `connect_url`: a
running viewer). A long run rotates its file (`rotation`: `<stem>.0001.rrd`, ... each viewable on
its own; `host.record_sinks`). Every recording carries a default
blueprint (`blueprint()`), so it opens readable: a top-down map of `world/` with the layers a user
toggles in the blueprint panel, the reservations space-time chart, the metrics and the events log.

The map view is a 3D view with its camera straight above the map (`top_down_eye`), not a 2D
view: in rerun 0.41 a `GridMap` is drawn in 3D views only, and 2D views put y downwards.

Frame: `world/` is the map frame (ROS map_server convention): the entity `world` carries a static
transform by the map's origin (`Workspace.origin_m`, the map frame position of the grid's
lower-left corner), and everything below it is logged in grid coordinates, metres, x right, y up,
z up (`rr.ViewCoordinates.RIGHT_HAND_Z_UP`). Grids are `rr.GridMap`s at their own heights so the
layers stack: truth below, the explored map above it, then lanes, segments, agents.

Timelines: `step` (exploration round) carries the exploration, `sim_time` (mission seconds) the
missions; no entity is logged on both at once except the map layers, which are logged on `step`
per round and once more at `sim_time` 0 when the missions start, so scrubbing either timeline shows
the map. The default blueprint opens on `sim_time` when the run has missions, else on `step`.

Entities (hidden by default: world/pf, world/clearance, world/an/*/mask, world/roadmap/fast):
    world/truth                 ground-truth occupancy (static)
    world/pf                    the PF map u_j (eqs 9-10) on a fixed scale 0 .. 2 × the free threshold
    world/free                  the 2D projection: free / unknown / obstacle
    world/agents/<id>           pose (point, the agent's colour), .../rays (16 sonar rays), .../path
    world/an/<type>, world/roadmap/{safe,fast}, world/plan/..., world/clearance   (host.record_planning)
    world/lanes, world/segments(/junctions), world/docks                          (host.record_traffic)
    world/agents/<id>/plan      the plan an agent was sent (sim_time)
    reservations/<id>, reservations/now   space-time chart of the reserved windows (sim_time)
    metrics/coverage, metrics/pf_rms_error, metrics/free_space_iou, metrics/scans   per round (step)
    metrics/reservations, metrics/occupied_segments                                 (sim_time)
    events                      text log of plans, faults, losses, re-plans
    legend                      what the colours mean (markdown), with the annotation contexts of
                                world/segments and world/lanes

Durability: data is flushed to the file at least every `flush_every_s` seconds of logging (after
each round and mission tick), so a process killed with SIGKILL leaves a file that `RrdReader`
streams and the viewer opens; only its footer (the chunk index) is missing, and
`rerun rrd optimize killed.rrd -o fixed.rrd` adds it. A clean close compacts the file (fewer,
larger chunks) with `rerun rrd optimize`; so does every rotation, on a worker thread.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections.abc import Mapping, Sequence
from datetime import timedelta
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

if TYPE_CHECKING:
    from corridor.host.fleet import Layout

from corridor.host.record_sinks import DEFAULT_SERVE_MEMORY, RecorderError, RecordingSinks, Rotation, WebViewer
from corridor.host.record_traffic import DIRECTION_COLOURS, DIRECTION_LABELS, SEGMENT_CLASSES, agent_colour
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

__all__ = ["Recorder", "RecorderError", "Rotation", "agent_colour", "blueprint", "grid_map", "record_exploration"]

log = logging.getLogger(__name__)

# Heights of the layers in the map view (metres): later ones are drawn over earlier ones.
Z_TRUTH, Z_PF, Z_FREE = -0.03, -0.02, -0.01
DOCK_COLOUR = (255, 200, 0)
MAP_QUALITY = ("metrics/coverage", "metrics/pf_rms_error", "metrics/free_space_iou")
HIDDEN = ("world/pf", "world/clearance", "world/an/sim/mask", "world/an/default/mask", "world/roadmap/fast")
# A recording flushed to disk at least this often while logging, so a killed process loses little.
FLUSH_EVERY_S = 2.0


def grid_map(
    values_u8: NDArray[np.uint8], resolution_m: float, *, colormap: str = "RvizMap", z_m: float = 0.0,
    opacity: float | None = None,
) -> rr.GridMap:  # fmt: skip
    """A grid stored row 0 at the bottom (corridor's layout) as a GridMap whose lower-left corner
    is the origin of its entity. GridMap's image rows run top first, hence the flip."""
    height, width = values_u8.shape
    return rr.GridMap(
        data=np.ascontiguousarray(values_u8[::-1]).tobytes(),
        format=rr.components.ImageFormat(width=width, height=height, color_model="L", channel_datatype="U8"),
        cell_size=resolution_m,
        translation=[0.0, 0.0, z_m],
        colormap=getattr(rr.components.Colormap, colormap),
        opacity=opacity,
    )


def top_down_eye(origin_m: tuple[float, float], width_m: float, height_m: float) -> rrb.EyeControls3D:
    """A camera straight above the map centre, far enough for the map to fit a view of aspect 1.1."""
    cx, cy = origin_m[0] + width_m / 2, origin_m[1] + height_m / 2
    # Rerun's 3D view has a vertical field of view of about 56° (measured on screenshots).
    altitude = 1.1 * max(height_m, width_m / 1.1) / (2.0 * math.tan(math.radians(28.0)))
    return rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital, position=[cx, cy, altitude], look_target=[cx, cy, 0.0], eye_up=[0.0, 1.0, 0.0]
    )


def blueprint(
    *, origin_m: tuple[float, float], width_m: float, height_m: float, timeline: str = "step", layout: str = "fleet"
) -> rrb.Blueprint:
    """The default blueprint: the map view (left, two thirds), and on the right the reservations
    chart, the metrics and the events log with the legend (`layout="fleet"`), or the speed and
    clearance along the planned paths (`layout="plan"`)."""
    # The fleet layout hides the sample planned paths (their labels cover the lanes); `plan` shows them.
    hidden_paths = HIDDEN + (("world/plan",) if layout == "fleet" else ())
    hidden = {path: rrb.EntityBehavior(visible=False) for path in hidden_paths}
    map_view = rrb.Spatial3DView(
        name="map (top-down; toggle layers in the blueprint panel)", origin="/", contents=["+ world/**"],
        eye_controls=top_down_eye(origin_m, width_m, height_m), line_grid=rrb.LineGrid3D(visible=False),
        overrides=hidden,  # type: ignore[arg-type]
    )  # fmt: skip
    if layout == "plan":
        side: rrb.Container = rrb.Vertical(
            rrb.TimeSeriesView(
                name="speed along the paths (m/s)", origin="metrics/plan", contents=["+ metrics/plan/*/speed_mps"]
            ),
            rrb.TimeSeriesView(
                name="clearance along the paths (m)", origin="metrics/plan", contents=["+ metrics/plan/*/clearance_m"]
            ),
            rrb.TextDocumentView(name="legend", origin="legend"),
        )
    else:
        side = rrb.Vertical(
            rrb.Spatial2DView(name="reservations (x: mission s; y: segment row)", origin="reservations"),
            rrb.Tabs(
                rrb.TimeSeriesView(name="map quality", origin="metrics", contents=[f"+ {m}" for m in MAP_QUALITY]),
                rrb.TimeSeriesView(
                    name="counts", origin="metrics", contents=["+ metrics/**", *(f"- {m}" for m in MAP_QUALITY)]
                ),
                active_tab="counts" if timeline == "sim_time" else "map quality",
            ),
            rrb.Tabs(
                rrb.TextLogView(name="events", origin="events"), rrb.TextDocumentView(name="legend", origin="legend")
            ),
            row_shares=[2.0, 2.0, 1.5],
        )
    return rrb.Blueprint(
        rrb.Horizontal(map_view, side, column_shares=[3.0, 2.0]),
        rrb.BlueprintPanel(state="expanded"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded", timeline=timeline),
        auto_views=False,
    )


def legend_markdown(agent_ids: Sequence[str] = ()) -> str:
    def hex_of(colour: tuple[int, int, int]) -> str:
        return "#{:02x}{:02x}{:02x}".format(*colour)

    lines = [
        "# Legend",
        "",
        "**Map layers** (toggle them in the blueprint panel): `world/truth` ground truth (black obstacles),",
        "`world/free` explored map (white free, dark obstacle, grey unknown), `world/pf` PF map on a fixed",
        "scale (hidden), `world/an` area of navigation (grey outline), `world/roadmap/safe` centre-line",
        "roadmap (green), `world/docks` docks (gold), `world/clearance` distance to obstacles (hidden).",
        "",
        "**Segments** (`world/segments`, junction zones as circles):",
    ]
    lines += [f"- {label}: {hex_of(colour)}" for label, colour in SEGMENT_CLASSES.values()]
    lines += ["", "**Lanes** (`world/lanes`):"]
    lines += [f"- {DIRECTION_LABELS[d]}: {hex_of(c)}" for d, c in DIRECTION_COLOURS.items()]
    if agent_ids:
        lines += ["", "**Agents** (pose, rays, path, plan and reservations in one colour):"]
        lines += [f"- {a}: {hex_of(agent_colour(a))}" for a in agent_ids]
    lines += ["", "**Reservations**: one bar per reserved window, x = mission seconds, y = segment row / 4;",
              "the black line is the current mission time."]  # fmt: skip
    return "\n".join(lines)


class Recorder:
    """Writes one recording: to `path` (a `.rrd` file, rotated by `rotation`) and/or live
    (`serve_port`: a gRPC server on 127.0.0.1:port keeping up to `serve_memory` of history, with the
    web viewer on 127.0.0.1:`web_port` when given; `connect_url`: a viewer's
    `rerun+http://host:port/proxy`). Use as a context manager or call `close()`. `timeline` is the
    one the viewer opens on. Raises RecorderError when a live sink cannot start."""

    def __init__(
        self,
        path: str | Path | None,
        *,
        pf: PFParams | None = None,
        application_id: str = "corridor",
        timeline: str = "step",
        layout: str = "fleet",
        serve_port: int | None = None,
        serve_memory: str = DEFAULT_SERVE_MEMORY,
        web_port: int | None = None,
        connect_url: str | None = None,
        compact: bool = True,
        rotation: Rotation | None = None,
    ) -> None:
        self.path = str(path) if path is not None else None
        self.pf = pf if pf is not None else PFParams()
        self.timeline = timeline
        self.layout = layout
        self.compact = compact
        if web_port is not None and serve_port is None:
            raise RecorderError("the web viewer needs the live gRPC server (serve_port)")
        self.rec = RecordingSinks(
            application_id, str(uuid.uuid4()), path=path, rotation=rotation, serve_port=serve_port,
            serve_memory=serve_memory, connect_url=connect_url, compact=compact,
            batcher_config=lambda: rr.ChunkBatcherConfig(
                flush_tick=timedelta(seconds=1.0), flush_num_bytes=4 << 20, flush_num_rows=1 << 16
            ),
        )  # fmt: skip
        self.serve_uri = self.rec.serve_uri
        self.web: WebViewer | None = None
        if web_port is not None:
            assert self.serve_uri is not None
            try:
                self.web = WebViewer(self.serve_uri, web_port)
            except RecorderError:
                self.rec.disconnect()
                raise
        self._resolution_m = 1.0
        self._origin_m = (0.0, 0.0)
        self._agents: set[str] = set()
        self._last_pf: NDArray[np.uint8] | None = None
        self._last_free: NDArray[np.uint8] | None = None
        self._last_flush = time.monotonic()
        self._closed = False

    @property
    def web_url(self) -> str | None:
        """The page to open in a browser for the live recording (None without a web viewer)."""
        return self.web.url if self.web is not None else None

    @property
    def files(self) -> list[str]:
        """Every file this recording wrote, in order (rotation: `<stem>.rrd`, `<stem>.0001.rrd`, ...)."""
        return [str(p) for p in self.rec.files]

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.disconnect()
        finally:
            if self.web is not None:
                self.web.close()

    def flush_if_due(self) -> None:
        """Push the buffered data to the sinks when the last flush is FLUSH_EVERY_S old, and start the
        next file when the current one is due (`rotation`)."""
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_EVERY_S:
            self.rec.flush()
            self._last_flush = now
            started = self.rec.maybe_rotate()
            if started is not None:
                log.info("rerun: the recording goes on in %s", started)

    def _on_step(self, step: int) -> None:
        self.rec.reset_time()
        self.rec.set_time("step", sequence=step)

    def _on_sim_time(self, t_s: float) -> None:
        self.rec.reset_time()
        self.rec.set_time("sim_time", duration=max(t_s, 0.0))

    # -- frame, blueprint, legend ---------------------------------------------------------------
    def send_blueprint(self, width_m: float, height_m: float) -> None:
        """The default blueprint for a map of this size (at the current origin), the frame and the legend."""
        self.rec.send_blueprint(
            blueprint(origin_m=self._origin_m, width_m=width_m, height_m=height_m, timeline=self.timeline,
                      layout=self.layout),
            make_active=True, make_default=True,
        )  # fmt: skip
        ox, oy = self._origin_m
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("world", rr.Transform3D(translation=[ox, oy, 0.0]), static=True)
        from corridor.host.record_traffic import log_legends

        log_legends(self.rec)
        self._log_legend()

    def _log_legend(self) -> None:
        self.rec.log("legend", rr.TextDocument(legend_markdown(sorted(self._agents)), media_type="text/markdown"),
                     static=True)  # fmt: skip

    # -- exploration -------------------------------------------------------------------------
    def log_truth(self, workspace: Workspace) -> None:
        """The ground truth (static), and with it the frame, the blueprint and the legend."""
        self._resolution_m = workspace.resolution_m
        self._origin_m = workspace.origin_m
        self.send_blueprint(workspace.width_m, workspace.height_m)
        occupied = np.where(workspace.occupied, 100, 0).astype(np.uint8)
        self.rec.log("world/truth", grid_map(occupied, workspace.resolution_m, z_m=Z_TRUTH), static=True)
        self.rec.flush()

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
        self._on_step(step)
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
        self.flush_if_due()

    @property
    def pf_scale_max(self) -> float:
        """The top of the PF colour scale: fixed for the run (2 × the projection's free threshold)."""
        return 2.0 * self.pf.free_threshold

    def log_pf(self, u: NDArray[np.float32]) -> None:
        values = np.nan_to_num(np.asarray(u, dtype=np.float64), nan=0.0)
        scaled = (np.clip(values / self.pf_scale_max, 0.0, 1.0) * 254).astype(np.uint8)
        self._last_pf = scaled
        self.rec.log("world/pf", grid_map(scaled, self._resolution_m, colormap="Viridis", z_m=Z_PF))

    def log_free(self, snapshot: PFSnapshot) -> None:
        tri = project_free(snapshot, threshold=self.pf.free_threshold, obstacle_share_max=self.pf.obstacle_share_max)
        # RvizMap: 0 free (white), 100 occupied (black), 255 unknown
        free_u8 = np.full(tri.shape, 255, dtype=np.uint8)
        free_u8[tri > 0] = 0
        free_u8[tri < 0] = 100
        self._last_free = free_u8
        self.rec.log("world/free", grid_map(free_u8, self._resolution_m, z_m=Z_FREE, opacity=0.6))

    def log_paths(self, trajectories: Mapping[str, Sequence[Pose]]) -> None:
        for agent_id, poses in trajectories.items():
            if len(poses) >= 2:
                strip = [[p.x_m, p.y_m, 0.05] for p in poses]
                self.rec.log(
                    f"world/agents/{agent_id}/path",
                    rr.LineStrips3D([strip], colors=[agent_colour(agent_id)], radii=0.04),
                )

    def log_metrics(self, values: Mapping[str, float]) -> None:
        for name, value in values.items():
            if math.isfinite(value):
                self.rec.log(f"metrics/{name}", rr.Scalars(float(value)))

    def _log_scan(self, scan: ScanRecord) -> None:
        if scan.agent_id not in self._agents:
            self._agents.add(scan.agent_id)
            self._log_legend()
        pose = scan.pose
        colour = agent_colour(scan.agent_id)
        entity = f"world/agents/{scan.agent_id}"
        self.rec.log(
            entity, rr.Points3D([[pose.x_m, pose.y_m, 0.1]], colors=[colour], radii=[0.35], labels=[scan.agent_id])
        )
        directions = sensor_directions_rad(pose.heading_rad, len(scan.ranges_m))
        ranges = np.asarray(scan.ranges_m, dtype=np.float64)
        ends_x = pose.x_m + ranges * np.cos(directions)
        ends_y = pose.y_m + ranges * np.sin(directions)
        strips = [[[pose.x_m, pose.y_m, 0.06], [float(x), float(y), 0.06]] for x, y in zip(ends_x, ends_y, strict=True)]
        self.rec.log(f"{entity}/rays", rr.LineStrips3D(strips, colors=[colour], radii=[0.02]))

    # -- mission phase -----------------------------------------------------------------------
    def log_type_areas(self, areas: Mapping[str, AreaOfNavigation]) -> None:
        """world/an/<type>: the area of navigation of every agent type of the fleet (static)."""
        from corridor.host.record_planning import log_area_of_navigation

        for an in areas.values():
            log_area_of_navigation(self.rec, an)

    def log_layout(self, layout: Layout) -> None:
        """The AN, both roadmaps, a sample safe and fast path, lanes, segments and docks (static),
        and the explored map once more at `sim_time` 0 so the mission timeline shows it."""
        from corridor.host.record_planning import log_planning
        from corridor.host.record_traffic import log_lanes

        self._on_sim_time(0.0)
        if self._last_pf is not None:
            self.rec.log("world/pf", grid_map(self._last_pf, self._resolution_m, colormap="Viridis", z_m=Z_PF))
        if self._last_free is not None:
            self.rec.log("world/free", grid_map(self._last_free, self._resolution_m, z_m=Z_FREE, opacity=0.6))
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
            rr.Points3D([[float(x), float(y), 0.08] for x, y in docks], radii=0.2, colors=[DOCK_COLOUR],
                        labels=list(layout.docks), show_labels=False),
            static=True,
        )  # fmt: skip
        self.rec.flush()

    def log_dispatch(self, dispatch: Dispatch, *, now_s: float) -> None:
        """A plan sent to an agent: its trajectory (planned) on `sim_time`."""
        self._on_sim_time(now_s)
        if dispatch.agent_id not in self._agents:
            self._agents.add(dispatch.agent_id)
            self._log_legend()
        strip = [[float(x), float(y), 0.07] for x, y in dispatch.points_m]
        self.rec.log(
            f"world/agents/{dispatch.agent_id}/plan",
            rr.LineStrips3D([strip], colors=[agent_colour(dispatch.agent_id)], radii=0.06, labels=[dispatch.plan_id],
                            show_labels=False),
        )  # fmt: skip
        self.rec.log("events", rr.TextLog(f"{dispatch.agent_id}: plan {dispatch.plan_id} to {dispatch.goal}"))

    def log_reservations(
        self, lanes: LaneGraph, table: OccupancyTable, agent_id: str, *, horizon_s: float, now_s: float = 0.0
    ) -> None:
        """The agent's reserved windows (reservations/<agent_id>) as of the plan sent at `now_s`."""
        from corridor.host.record_traffic import log_reserved_windows

        self._on_sim_time(now_s)
        log_reserved_windows(self.rec, lanes, table.reservations(agent_id=agent_id), horizon_s=horizon_s, t_s=now_s)

    def log_agent_state(self, state: AgentState) -> None:
        self._on_sim_time(state.sim_time_s)
        self.rec.log(
            f"world/agents/{state.agent_id}",
            rr.Points3D([[state.x_m, state.y_m, 0.1]], colors=[agent_colour(state.agent_id)], radii=[0.3],
                        labels=[state.agent_id]),
        )  # fmt: skip

    def log_occupancy(self, lanes: LaneGraph, table: OccupancyTable, *, now_s: float) -> None:
        from corridor.host.record_traffic import log_occupancy

        self._on_sim_time(now_s)
        log_occupancy(self.rec, lanes, table, t_s=max(now_s, 0.0))
        self.flush_if_due()

    # -- events --------------------------------------------------------------------------------
    def log_event(
        self, text: str, *, level: str = "INFO", sim_time_s: float | None = None, step: int | None = None
    ) -> None:
        if sim_time_s is not None:
            self._on_sim_time(sim_time_s)
        elif step is not None:
            self._on_step(step)
        self.rec.log("events", rr.TextLog(text, level=level))


def record_exploration(path: str | Path, workspace: Workspace, result: ExplorationResult) -> str:
    """Re-log an in-process exploration (`corridor explore --record`) with the entities,
    timelines and blueprint of a `corridor up` recording."""
    with Recorder(path, pf=result.config.pf, timeline="step") as recorder:
        recorder.log_truth(workspace)
        paths: dict[str, list[Pose]] = {}
        for round_record, report in zip(result.rounds, result.reports, strict=True):
            recorder._on_step(round_record.step)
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
        assert recorder.path is not None
        return recorder.path
