"""Rerun logging of single-agent planning (DESIGN §4): AN, roadmaps, routes, splines, clearance.

Each function takes a `rr.RecordingStream` (or the recorder's `record_sinks.RecordingSinks`) and
the result objects of `traffic.navarea`, `traffic.roadmap` and `traffic.spline`. Geometry is in
the grid frame, metres, as 3D primitives just above z = 0 (like `host.recorder`, which places
`world/` in the map frame), grids as `rr.GridMap` (`host.recorder.grid_map`).

Entities:
    world/an/<type>              AN boundary rings (static); world/an/<type>/mask the AN cells
    world/roadmap/safe           centreline edges; world/roadmap/safe/nodes junctions and ends
    world/roadmap/fast           visibility-graph edges; world/roadmap/fast/nodes its vertices
    world/plan/<mode>/route      the graph-like route; .../nodes its configuration points
    world/plan/<mode>/spline     the timed C² spline; .../agent a point moving on `sim_time`
    world/clearance              distance to the nearest obstacle per cell (static; hidden in the
                                 default blueprint, scale 0 .. its maximum)
    metrics/plan/<mode>/clearance_m, metrics/plan/<mode>/speed_mps   along the spline on `sim_time`
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import networkx as nx
import numpy as np
import rerun as rr
from numpy.typing import NDArray

from corridor.traffic.navarea import AreaOfNavigation
from corridor.traffic.roadmap import FastRoadmap, Route
from corridor.traffic.spline import TimedPath
from corridor.traffic.world import Workspace

if TYPE_CHECKING:
    from corridor.host.record_sinks import LogTarget

MODE_COLOURS = {"safe": (40, 170, 60), "fast": (30, 110, 230)}
AN_COLOUR = (120, 120, 120)
SAFE_ROADMAP_COLOUR = (60, 180, 75)
FAST_ROADMAP_COLOUR = (150, 170, 255)


def _xyz(points_m: NDArray[np.float64], z_m: float = 0.0) -> NDArray[np.float64]:
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([points, np.full(len(points), z_m)])


def _grid(values_u8: NDArray[np.uint8], resolution_m: float, colormap: str, *, z_m: float) -> rr.GridMap:
    from corridor.host.recorder import grid_map

    return grid_map(values_u8, resolution_m, colormap=colormap, z_m=z_m)


def _rings(an: AreaOfNavigation) -> Iterable[NDArray[np.float64]]:
    for part in an.components:
        yield np.asarray(part.exterior.coords)
        for hole in part.interiors:
            yield np.asarray(hole.coords)


def log_area_of_navigation(rec: LogTarget, an: AreaOfNavigation) -> None:
    """world/an/<type>: the boundary rings of the AN, and its cells as a grid."""
    entity = f"world/an/{an.agent_type.name}"
    strips = [_xyz(ring, 0.01) for ring in _rings(an)]
    rec.log(entity, rr.LineStrips3D(strips, colors=[AN_COLOUR], radii=[0.03]), static=True)
    mask = np.where(an.mask, 0, 100).astype(np.uint8)
    rec.log(f"{entity}/mask", _grid(mask, an.resolution_m, "RvizMap", z_m=-0.012), static=True)


def log_safe_roadmap(rec: LogTarget, roadmap: nx.Graph, *, entity: str = "world/roadmap/safe") -> None:
    """The centreline graph: edge polylines and nodes (junctions dark, ends light)."""
    strips = [_xyz(data["polyline"], 0.02) for _, _, data in roadmap.edges(data=True)]
    labels = [f"{u}-{v} {data['length_m']:.1f} m" for u, v, data in roadmap.edges(data=True)]
    rec.log(
        entity,
        rr.LineStrips3D(strips, colors=[SAFE_ROADMAP_COLOUR], radii=[0.05], labels=labels, show_labels=False),
        static=True,
    )
    nodes = list(roadmap.nodes(data=True))
    if nodes:
        positions = _xyz(np.array([data["xy"] for _, data in nodes]), 0.02)
        colours = [(20, 90, 30) if data["kind"] == "junction" else (150, 220, 150) for _, data in nodes]
        rec.log(
            f"{entity}/nodes",
            rr.Points3D(
                positions, colors=colours, radii=[0.15], labels=[str(node) for node, _ in nodes], show_labels=False
            ),
            static=True,
        )


def log_fast_roadmap(rec: LogTarget, fast: FastRoadmap, *, entity: str = "world/roadmap/fast") -> None:
    """The visibility graph: edges and vertices."""
    vertices = fast.vertices_m
    strips = [_xyz(vertices[[u, v]], 0.015) for u, v in fast.graph.edges]
    rec.log(entity, rr.LineStrips3D(strips, colors=[FAST_ROADMAP_COLOUR], radii=[0.01]), static=True)
    if len(vertices):
        rec.log(
            f"{entity}/nodes",
            rr.Points3D(_xyz(vertices, 0.015), colors=[FAST_ROADMAP_COLOUR], radii=[0.08]),
            static=True,
        )


def log_route(rec: LogTarget, route: Route, *, prefix: str = "world/plan") -> None:
    """world/plan/<mode>/route: the graph-like route and its configuration points."""
    colour = MODE_COLOURS.get(route.mode, (200, 200, 200))
    entity = f"{prefix}/{route.mode}/route"
    label = f"{route.mode}: {route.length_m:.1f} m, Cf {route.complexity:.1f}"
    rec.log(
        entity,
        rr.LineStrips3D([_xyz(route.polyline_m, 0.03)], colors=[colour], radii=[0.04], labels=[label]),
        static=True,
    )
    rec.log(
        f"{entity}/nodes",
        rr.Points3D(_xyz(route.waypoints_m, 0.03), colors=[colour], radii=[0.12]),
        static=True,
    )


def log_timed_path(rec: LogTarget, path: TimedPath, *, prefix: str = "world/plan", step_s: float = 0.5) -> None:
    """world/plan/<mode>/spline (static) and a point moving along it on the `sim_time` timeline."""
    colour = MODE_COLOURS.get(path.mode, (200, 200, 200))
    entity = f"{prefix}/{path.mode}/spline"
    report = path.report
    label = f"{path.mode}: {report.nodes} nodes, {report.length_m:.1f} m, {report.execution_time_s:.1f} s"
    rec.log(
        entity,
        rr.LineStrips3D([_xyz(path.points_m, 0.04)], colors=[colour], radii=[0.06], labels=[label]),
        static=True,
    )
    rec.log(f"{entity}/knots", rr.Points3D(_xyz(path.knots_m, 0.04), colors=[colour], radii=[0.14]), static=True)
    times = np.arange(0.0, path.duration_s + step_s, step_s)
    sample = path.sample(times)
    speeds = np.hypot(*sample.velocities_mps.T)
    for t, position, speed in zip(times.tolist(), sample.positions_m, speeds.tolist(), strict=True):
        rec.set_time("sim_time", duration=t)
        rec.log(f"{prefix}/{path.mode}/agent", rr.Points3D(_xyz(position, 0.05), colors=[colour], radii=[0.3]))
        rec.log(f"metrics/plan/{path.mode}/speed_mps", rr.Scalars(speed))


def log_clearance(
    rec: LogTarget,
    an: AreaOfNavigation,
    *,
    entity: str = "world/clearance",
    paths: Iterable[TimedPath] = (),
) -> None:
    """The clearance field (distance to the nearest obstacle, scaled to its maximum) and, per path,
    the clearance along the spline on `sim_time`."""
    field = an.clearance_grid_m
    top = float(field.max()) or 1.0
    scaled = np.clip(field / top * 255.0, 0, 255).astype(np.uint8)
    rec.log(entity, _grid(scaled, an.resolution_m, "Viridis", z_m=-0.015), static=True)
    for path in paths:
        times = np.arange(0.0, path.duration_s + 0.5, 0.5)
        clearance = an.clearance_points(path.sample(times).positions_m)
        for t, value in zip(times.tolist(), clearance.tolist(), strict=True):
            rec.set_time("sim_time", duration=t)
            rec.log(f"metrics/plan/{path.mode}/clearance_m", rr.Scalars(value))


def log_planning(
    rec: LogTarget,
    an: AreaOfNavigation,
    *,
    safe_roadmap: nx.Graph | None = None,
    fast_roadmap: FastRoadmap | None = None,
    routes: Iterable[Route] = (),
    paths: Iterable[TimedPath] = (),
) -> None:
    """Everything of one planning run: AN, roadmaps, routes, splines and clearance."""
    log_area_of_navigation(rec, an)
    if safe_roadmap is not None:
        log_safe_roadmap(rec, safe_roadmap)
    if fast_roadmap is not None:
        log_fast_roadmap(rec, fast_roadmap)
    for route in routes:
        log_route(rec, route)
    path_list = list(paths)
    for path in path_list:
        log_timed_path(rec, path)
    log_clearance(rec, an, paths=path_list)


def save_planning(
    path: Path,
    an: AreaOfNavigation,
    *,
    safe_roadmap: nx.Graph | None,
    fast_roadmap: FastRoadmap | None,
    routes: list[Route],
    paths: list[TimedPath],
    workspace: Workspace | None = None,
) -> str:
    """A recording of one planning run (`corridor plan --record`) written to `path`, with the map
    (`world/truth`, when the workspace is given) and the default blueprint; returns the path."""
    from corridor.host.recorder import Recorder

    with Recorder(path, timeline="sim_time", layout="plan") as recorder:
        if workspace is not None:
            recorder.log_truth(workspace)
        else:
            recorder.send_blueprint(an.resolution_m * an.mask.shape[1], an.resolution_m * an.mask.shape[0])
        log_planning(recorder.rec, an, safe_roadmap=safe_roadmap, fast_roadmap=fast_roadmap, routes=routes, paths=paths)
    return str(path)
