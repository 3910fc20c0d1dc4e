"""The layout of a fleet of several agent types on one map (paper §3.1 and §3.3).

    grid (+ map quality) ──► one AN per type (traffic.map_error.navigation_areas)
                         ──► one planner per type (both roadmaps, the type's motion limits)
                         ──► the shared AN of the envelope type (biggest radius, largest errors)
                         ──► lanes on its safe roadmap, width = biggest diameter + 2·e_lane
                         ──► docks beside the outermost lanes (or single two-way lanes), inside the shared AN

e_lane is the navigation error e(x) of the envelope type along its safe roadmap, where the lanes
run: its `LANE_ERROR_QUANTILE` quantile over the roadmap's points (the paper's static lane width,
with the error determined, not assumed). The quantile, not the maximum: e grows with the distance
to the nearest wall, so the largest values lie in the widest open spaces, and a width sized for
them leaves no room for docks on the built-in `rooms` map (measured: 2 docks for 6 agents with
the maximum, 14 with the 0.9 quantile). Agents keep r + e(x) from the walls whatever the lane
width: lane centres lie in the shared AN. Every type can drive every
lane and use every dock: the envelope's AN lies inside every type's AN. Each type's own AN and
planner answer single-agent queries (`host/plan` per type); the shared lanes and one occupancy
table carry the missions of all types. Each type's AN is checked for accessibility (§3.2:
`navarea.accessibility`, its parts and the narrow gaps where free space continues but the AN
does not), reported beside it.

Lanes or grid (issue 11, `layout_kind`): "lanes" is the layout above; "grid" the cell layout of
`traffic.grid_layout` on the shared AN (cells as segments, dock cells; for sites whose aisles are
one robot wide, where lanes leave no room for docks); "auto" (default) takes
`grid_layout.layout_choice` of the envelope type on the shared AN and its safe roadmap (grid when
a one-cell aisle holds the robot and at least half of the roadmap's length has room for fewer than
two lanes), and falls back to grid when the lane layout has too few docks for the fleet and the
cells carry the robot. `TypedLayout.layout_kind` says which one was built.

Error handling: `build_typed_layout` raises NavigationAreaError (no AN for a type, or none
shared) or ValueError (too few docks for the fleet), naming what is missing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.agent_types import AgentSpec
from corridor.traffic.controller import Layout
from corridor.traffic.docks import way_keeps_margin
from corridor.traffic.grid_layout import LayoutChoice, grid_lanes, grid_planner, layout_choice
from corridor.traffic.lanes import LaneGraph, build_lanes
from corridor.traffic.map_error import MapErrorModel, MapQuality, ShrinkReport, envelope_type, navigation_areas
from corridor.traffic.missions import add_docks
from corridor.traffic.navarea import Accessibility, AreaOfNavigation, accessibility
from corridor.traffic.roadmap import Weights, build_fast_roadmap, build_safe_roadmap
from corridor.traffic.single_agent import Planner, build_planner
from corridor.traffic.spline import MotionLimits

#: The quantile of e(x) along the safe roadmap that sizes the lanes (module docstring).
LANE_ERROR_QUANTILE = 0.9


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TypedLayout:
    """Everything a multi-type fleet runs on, built from one projection grid (deterministic)."""

    specs: dict[str, AgentSpec]
    areas: dict[str, AreaOfNavigation]
    shrink: dict[str, ShrinkReport]
    planners: dict[str, Planner]
    shared_an: AreaOfNavigation
    shared_planner: Planner
    lanes: LaneGraph
    lane_error_m: float
    docks: tuple[str, ...]
    grid: NDArray[np.int8]  # the surely-free grid
    accessibility: dict[str, Accessibility]  # per type: the AN's parts and the narrow gaps between them
    layout_kind: str = "lanes"  # "lanes" or "grid" (module docstring)
    choice: LayoutChoice | None = None  # the figures of the rule, when layout_kind was "auto"

    @property
    def max_radius_m(self) -> float:
        return max(spec.radius_m for spec in self.specs.values())

    def docks_for(self, type_name: str) -> tuple[str, ...]:
        """Docks whose position lies in this type's own AN (all of them, by construction)."""
        an = self.areas[type_name]
        out = []
        for dock in self.docks:
            ((x, y),) = self.lanes.segments[dock].polyline_m
            if an.contains(float(x), float(y)):
                out.append(dock)
        return tuple(out)


#: Outermost lanes run on the AN's boundary: the clearance check allows this much (as the core's).
LANE_TOLERANCE_M = 1e-3


def lane_keeps_margin(an: AreaOfNavigation, points: NDArray[np.float64], radius_m: float) -> bool:
    """Whether a lane line (or a crossing leg) keeps r + e(x) from the AN's non-free cells, exactly
    (`AreaOfNavigation.keeps_margin`: the distance to the cells' squares every 0.05 m, within
    1 mm: outermost lanes run on the AN's boundary). Was: the clearance field interpolated between
    cell centres every 0.25 m, which passed lanes 0.002 m from a wall on 1 m cells."""
    return an.keeps_margin(np.asarray(points, dtype=np.float64), radius_m)


def roadmap_points(planner: Planner) -> NDArray[np.float64]:
    """The safe roadmap's node positions and edge polylines, as one (N, 2) array."""
    graph = planner.safe_roadmap
    parts = [np.asarray([graph.nodes[n]["xy"] for n in graph.nodes], dtype=np.float64).reshape(-1, 2)]
    for _, _, data in graph.edges(data=True):
        polyline = data.get("polyline")
        if polyline is not None:
            parts.append(np.asarray(polyline, dtype=np.float64).reshape(-1, 2))
    return np.concatenate(parts)


def build_typed_layout(
    grid: NDArray[np.int8] | NDArray[np.bool_],
    *,
    resolution_m: float,
    specs: Sequence[AgentSpec],
    n_agents: int,
    segment_length_m: float = 1.0,
    quality: MapQuality | None = None,
    model: MapErrorModel | None = None,
    planners: bool = True,
    docks_required: bool = True,
    layout_kind: Literal["auto", "lanes", "grid"] = "auto",
) -> TypedLayout:
    """The multi-type layout (module docstring); `planners=False` skips the per-type roadmaps (and,
    on a grid layout, the shared fast roadmap's narrow-passage pass, `grid_layout.grid_planner`);
    `docks_required=False` accepts fewer docks than agents + 1 (at least one); `layout_kind`
    "lanes", "grid" or "auto" (module docstring)."""
    if layout_kind not in ("auto", "lanes", "grid"):
        raise ValueError(f"layout_kind must be 'auto', 'lanes' or 'grid', got {layout_kind!r}")
    by_name = {spec.name: spec for spec in specs}
    kinds = [spec.navigation_type() for spec in by_name.values()]
    envelope = envelope_type(kinds)
    with_envelope = kinds if len(kinds) == 1 else [*kinds, envelope]
    typed = navigation_areas(grid, resolution_m=resolution_m, agent_types=with_envelope, quality=quality, model=model)
    shared = typed.areas[envelope.name]
    areas = {kind.name: typed.areas[kind.name] for kind in kinds}
    shrink = {kind.name: typed.reports[kind.name] for kind in kinds}
    radius = max(spec.radius_m for spec in by_name.values())
    choice: LayoutChoice | None = None
    lanes: LaneGraph | None = None
    docks: tuple[str, ...] = ()
    kind = layout_kind
    safe_roadmap = None
    if kind == "auto":
        safe_roadmap = build_safe_roadmap(shared)
        choice = layout_choice(grid, resolution_m=resolution_m, spec=envelope, an=shared, roadmap=safe_roadmap)
        kind = choice.kind
    if kind == "lanes":
        if safe_roadmap is None:
            shared_planner = build_planner(shared)
        else:  # build_planner, with the safe roadmap the rule built already
            fast = build_fast_roadmap(shared, safe_roadmap=safe_roadmap)
            shared_planner = Planner(
                an=shared, safe_roadmap=safe_roadmap, fast_roadmap=fast, weights=Weights(), limits=MotionLimits()
            )
        lane_error = float(np.quantile(shared.error_points(roadmap_points(shared_planner)), LANE_ERROR_QUANTILE))
        lanes = build_lanes(
            shared_planner.safe_roadmap,
            agent_diameter_m=2.0 * radius,
            navigation_error_m=lane_error,
            segment_length_m=segment_length_m,
            lane_fits=lambda points: lane_keeps_margin(shared, points, radius),
        )
        ways = way_keeps_margin(shared, radius)
        docks = tuple(add_docks(lanes, count=2 * n_agents + 2, inside=shared.contains, way_fits=ways))
        if len(docks) < (n_agents + 1 if docks_required else 1):
            message = f"the map has room for {len(docks)} docks, a fleet of {n_agents} needs {n_agents + 1}"
            if layout_kind == "lanes" or choice is None or not choice.grid_fits:
                raise ValueError(message)
            kind = "grid"  # auto: the lanes have no room for the fleet's docks, the cells carry the robot
    if kind == "grid":
        lanes, docks = grid_lanes(shared, radius_m=radius, n_agents=n_agents, docks_required=docks_required)
        shared_planner = grid_planner(shared, full=planners)
        cells = np.array([lanes.midpoint(s) for s in lanes.segments], dtype=np.float64).reshape(-1, 2)
        lane_error = float(np.quantile(shared.error_points(cells), LANE_ERROR_QUANTILE))
    assert lanes is not None
    per_type: dict[str, Planner] = {}
    if planners:
        for name, an in areas.items():
            per_type[name] = shared_planner if an is shared else build_planner(an, limits=by_name[name].motion)
    return TypedLayout(
        specs=by_name,
        areas=areas,
        shrink=shrink,
        planners=per_type,
        shared_an=shared,
        shared_planner=shared_planner,
        lanes=lanes,
        lane_error_m=lane_error,
        docks=docks,
        grid=typed.grid,
        accessibility={name: accessibility(an) for name, an in areas.items()},
        layout_kind=kind,
        choice=choice,
    )


def radii_of(type_of: Mapping[str, str], specs: Mapping[str, AgentSpec]) -> dict[str, float]:
    """agent id → radius from agent id → type name."""
    return {agent_id: specs[name].radius_m for agent_id, name in type_of.items()}


def controller_layout(typed: TypedLayout) -> Layout:
    """The traffic core's `Layout` of a multi-type layout: the shared AN, its planner, the lanes and
    docks every type uses (the per-type ANs and planners stay on the TypedLayout)."""
    return Layout(an=typed.shared_an, planner=typed.shared_planner, lanes=typed.lanes, docks=typed.docks)
