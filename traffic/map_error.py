"""The map's own error in the free space, and the area of navigation of every agent type on it.

The AN of §3.1 is the free space reduced by r + e(x); but the free space itself comes from the PF
map (§3 "the unavoidable error of the potential field creation"), and a cell the map knows poorly
is not surely free. What the host knows about each cell of its PF map (traffic.pfmap.PFSnapshot,
also what the state directory keeps):

    views(x)        the association weight of the scans that reached x, counted by scan position:
                    Σ over visited cells v within the association radius of exp(−η |x − v|²)
                    (eq 4's weight, distances in cells). A scan reaching x at the edge of the radius
                    weighs 0.9; views < `min_views` means x was seen from fewer than ~2 places.
    disagreement(x) the share of association weight that put x in a sensed obstacle's shadow
                    (condition 5 failed) although the projection calls it free: scans disagree.

A projected-free cell with views < `min_views` or disagreement ≥ `disagreement_limit` is
*uncertain*: the AN treats it as unknown (never free), so the AN keeps r + e(x) from it as from any
unknown cell. The eq-18 error |u − ū| needs the true PF, so only a simulation can estimate it:
`bench navigation` reports it on the uncertain and the surely-free cells, and counts the truly
occupied cells the projection called free ("false free") and how many the model caught.

Measured (`corridor explore`-equivalent runs, 6 agents, seed 0, after 12 / 20 / 40 steps; hall,
rooms, warehouse and `mapgen.floor_plan(seed=1)`): false-free cells are thin walls and obstacle
edges, 0-1 on hall and rooms, 2-3 on the warehouse, 14-30 on the floor plan; 51 of the 54 had
disagreement ≥ 0.5 while their views were 0.98-8.6 (views alone catch almost none). Cells with
disagreement ≥ 0.5 had a mean |u − ū| of 0.84-1.10 against 0.26-0.43 for the rest. Hence the
defaults: disagreement ≥ 0.5 anywhere (a thin wall projected free can lie in the middle of free
space), views < 1 (seen from less than one full-weight scan position), anywhere in the free space
(`boundary_cells=None`; `k` restricts the rule to cells within k cells of a non-free cell). On the
explored floor plan (300-step budget, 250 rounds, coverage 0.73) the rule catches 30/30 false-free
cells at a cost of 774 m² of 2232 m² AN and splits the AN into 34 parts (6 without it); within 1
cell of the boundary it catches 23/30 for 537 m² and 28 parts, so the boundary restriction buys
little and misses walls projected free in the open. On hall and warehouse it costs 99-174 m² and
keeps the AN in one or two parts.

Shrink report per type (areas from the AN masks, cells × res²), in this order:

    free space (projected)  → AN of the bare disc (e = 0)     the footprint
                            → AN with e(x) (sensing)          shrink due to sensing
                            → the same on surely-free cells   shrink due to map error
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, signal

from corridor.traffic.navarea import (
    FREE,
    UNKNOWN,
    AgentType,
    AreaOfNavigation,
    FreeSpaceField,
    NavigationAreaError,
    area_of_navigation,
    free_space_field,
)

FloatGrid = NDArray[np.float64]


#: How the AN keeps off uncertain cells: "error" treats them as unknown (r + e(x) from them, and
#: they are no landmarks), "footprint" only keeps the agent's disc off them (r). Measured with
#: `corridor bench navigation` (seed 0): "footprint" keeps more AN (hall full: 1078 against 989 m²
#: for `sim`) and fits the two-type warehouse after 20 steps, but one `sim` agent on the fully
#: explored hall came 0.061 m into a true obstacle; with "error" every hall, rooms and warehouse
#: row kept its margin. Hence "error" by default.
MARGINS = ("error", "footprint")


@dataclass(frozen=True, slots=True, kw_only=True)
class MapErrorModel:
    """When a projected-free cell counts as surely free (module docstring)."""

    min_views: float = 1.0
    disagreement_limit: float = 0.5
    boundary_cells: int | None = None
    margin: str = "error"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_views) and self.min_views >= 0):
            raise ValueError(f"min_views must be finite and >= 0, got {self.min_views}")
        if not 0.0 < self.disagreement_limit <= 1.0:
            raise ValueError(f"disagreement_limit must lie in (0, 1], got {self.disagreement_limit}")
        if self.margin not in MARGINS:
            raise ValueError(f"margin must be one of {MARGINS}, got {self.margin!r}")
        if self.boundary_cells is not None and self.boundary_cells < 1:
            raise ValueError(f"boundary_cells must be >= 1 or None, got {self.boundary_cells}")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class MapQuality:
    """Per cell: views and disagreement (module docstring); grids (rows, cols), row 0 at the bottom."""

    views: FloatGrid
    disagreement: FloatGrid

    def uncertain(self, grid: NDArray[np.int8], model: MapErrorModel) -> NDArray[np.bool_]:
        """Projected-free cells the map knows poorly."""
        poor = (self.views < model.min_views) | (self.disagreement >= model.disagreement_limit)
        free = grid == FREE
        if model.boundary_cells is not None:
            near = ndimage.binary_dilation(
                ~free, structure=np.ones((3, 3), dtype=np.bool_), iterations=model.boundary_cells
            )
            poor &= near
        return np.asarray(free & poor, dtype=np.bool_)


def map_quality(
    *, visited: NDArray[np.bool_], obstacle_evidence: NDArray[np.floating], eta: float, radius_cells: float
) -> MapQuality:
    """Views and disagreement from the PF snapshot's `visited` and `obstacle_evidence` grids."""
    visited = np.asarray(visited, dtype=np.bool_)
    if visited.ndim != 2 or visited.shape != np.shape(obstacle_evidence):
        raise ValueError(f"visited {visited.shape} and obstacle_evidence {np.shape(obstacle_evidence)} must match")
    reach = int(math.ceil(radius_cells + 1))
    dc, dr = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1))
    distance_sq = (dc * dc + dr * dr).astype(np.float64)
    kernel = np.where(np.sqrt(distance_sq) <= radius_cells + math.sqrt(0.5), np.exp(-eta * distance_sq), 0.0)
    views = signal.fftconvolve(visited.astype(np.float64), kernel, mode="same")
    views = np.where(views < 1e-9, 0.0, views)
    return MapQuality(views=np.asarray(views), disagreement=np.asarray(obstacle_evidence, dtype=np.float64))


def surely_free(grid: NDArray[np.int8], quality: MapQuality | None, model: MapErrorModel) -> NDArray[np.int8]:
    """The tri-state grid with the uncertain free cells made unknown (unknown is never free)."""
    out = np.array(grid, dtype=np.int8, copy=True)
    if quality is not None:
        out[quality.uncertain(out, model)] = UNKNOWN
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class ShrinkReport:
    """Areas (m²) of one type's AN along the chain free → disc → sensing → map error."""

    type_name: str
    free_m2: float
    disc_m2: float
    sensing_m2: float
    an_m2: float
    uncertain_free_m2: float
    max_error_m: float

    @property
    def shrink_m2(self) -> float:
        """What the errors cost beyond the footprint: disc AN − final AN."""
        return self.disc_m2 - self.an_m2

    @property
    def shrink_sensing_m2(self) -> float:
        return self.disc_m2 - self.sensing_m2

    @property
    def shrink_map_m2(self) -> float:
        return self.sensing_m2 - self.an_m2

    @property
    def sensing_share(self) -> float:
        """Share of the shrink due to sensing (the rest is map error); NaN when nothing shrank."""
        total = self.shrink_m2
        return self.shrink_sensing_m2 / total if total > 0 else math.nan

    def as_dict(self) -> dict[str, float]:
        return {
            "free_m2": round(self.free_m2, 2),
            "disc_an_m2": round(self.disc_m2, 2),
            "sensing_an_m2": round(self.sensing_m2, 2),
            "an_m2": round(self.an_m2, 2),
            "shrink_m2": round(self.shrink_m2, 2),
            "shrink_sensing_m2": round(self.shrink_sensing_m2, 2),
            "shrink_map_m2": round(self.shrink_map_m2, 2),
            "sensing_share": round(self.sensing_share, 3) if math.isfinite(self.sensing_share) else math.nan,
            "uncertain_free_m2": round(self.uncertain_free_m2, 2),
            "max_error_m": round(self.max_error_m, 3),
        }


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TypedAreas:
    """One AN per agent type on the surely-free map, with its shrink report."""

    areas: dict[str, AreaOfNavigation]
    reports: dict[str, ShrinkReport]
    grid: NDArray[np.int8]  # the surely-free grid the ANs were built on


def _bare(agent_type: AgentType) -> AgentType:
    return replace(agent_type, absolute_error_m=0.0, relative_error=0.0, corner_error_m=0.0, corner_relative_error=0.0)


def navigation_areas(
    grid: NDArray[np.int8] | NDArray[np.bool_],
    *,
    resolution_m: float,
    agent_types: Sequence[AgentType],
    quality: MapQuality | None = None,
    model: MapErrorModel | None = None,
) -> TypedAreas:
    """The AN of every type on the surely-free part of `grid`, and how much each error cost.

    A bool grid is a known map (free mask, no map error). Error handling: raises
    NavigationAreaError (traffic.navarea) when a type has no AN or two types share a name.
    """
    names = [kind.name for kind in agent_types]
    if not names or len(set(names)) != len(names):
        raise NavigationAreaError(f"agent types must be one or more with unique names, got {names}")
    given = np.asarray(grid)
    tri: NDArray[np.int8] = (
        np.where(given, FREE, -1).astype(np.int8) if given.dtype == np.bool_ else given.astype(np.int8)
    )
    model = MapErrorModel() if model is None else model
    sure = surely_free(tri, quality, model)
    cell_m2 = resolution_m * resolution_m
    uncertain_m2 = float(((tri == FREE) & (sure != FREE)).sum()) * cell_m2
    areas: dict[str, AreaOfNavigation] = {}
    reports: dict[str, ShrinkReport] = {}
    fields: dict[tuple[bool, float], FreeSpaceField] = {}
    for kind in agent_types:
        key_all, key_sure = (False, kind.corner_angle_deg), (True, kind.corner_angle_deg)
        if key_all not in fields:
            fields[key_all] = free_space_field(tri, resolution_m=resolution_m, corner_angle_deg=kind.corner_angle_deg)
            fields[key_sure] = free_space_field(sure, resolution_m=resolution_m, corner_angle_deg=kind.corner_angle_deg)
        field_all, field_sure = fields[key_all], fields[key_sure]
        disc, _, _ = field_all.navigation_mask(_bare(kind))
        sensing, _, _ = field_all.navigation_mask(kind)
        if model.margin == "error":
            an = area_of_navigation(sure, resolution_m=resolution_m, agent_type=kind, field=field_sure)
        else:
            an = area_of_navigation(
                tri,
                resolution_m=resolution_m,
                agent_type=kind,
                field=field_all,
                keep_clear=(tri == FREE) & (sure != FREE),
            )
        areas[kind.name] = an
        reports[kind.name] = ShrinkReport(
            type_name=kind.name,
            free_m2=float((tri == FREE).sum()) * cell_m2,
            disc_m2=float(disc.sum()) * cell_m2,
            sensing_m2=float(sensing.sum()) * cell_m2,
            an_m2=float(an.mask.sum()) * cell_m2,
            uncertain_free_m2=uncertain_m2,
            max_error_m=an.max_error_m,
        )
    return TypedAreas(areas=areas, reports=reports, grid=sure)


def envelope_type(agent_types: Sequence[AgentType]) -> AgentType:
    """The type whose AN lies inside every given type's AN: the biggest radius and, parameter by
    parameter, the largest error (e(x) grows with each of them); named `shared`. Lanes and docks that every type
    uses are laid out on its AN (paper §3.3: the lane width is the biggest agent's). One type: itself."""
    kinds = list(agent_types)
    if len(kinds) == 1:
        return kinds[0]
    names = {kind.name for kind in kinds}
    name = "shared"
    while name in names:
        name += "_"
    return AgentType(
        name=name,
        radius_m=max(kind.radius_m for kind in kinds),
        absolute_error_m=max(kind.absolute_error_m for kind in kinds),
        relative_error=max(kind.relative_error for kind in kinds),
        corner_error_m=max(kind.corner_error_m for kind in kinds),
        corner_relative_error=max(kind.corner_relative_error for kind in kinds),
        corner_zone_m=max(kind.corner_zone_m for kind in kinds),
        corner_angle_deg=min(kind.corner_angle_deg for kind in kinds),
    )


def lane_error_m(an: AreaOfNavigation, points_m: NDArray[np.float64]) -> float:
    """The largest e(x) along a set of lane centre-line points (0 when there are none)."""
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    if not len(pts):
        return 0.0
    return float(an.error_points(pts).max())
