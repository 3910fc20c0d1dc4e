"""Area of navigation (AN): where an agent of a given type can move safely (paper §3.1, DESIGN §3.4).

Input is a 2-D map in corridor's grid layout (`[row, col]`, row 0 at the bottom, y up, square
cells of `resolution_m`): either a boolean free mask, or the host's tri-state projection of the
PF map (`1` free, `0` unknown, `-1` obstacle). **Unknown is never free**: the AN keeps away from
unknown cells exactly as from obstacles, and the outside of the map counts as an obstacle.

Navigation-error model (one `AgentType` per kind of robot; a fleet of one type has one AN):

    c(x)   clearance: distance from x to the nearest non-free cell (obstacle or unknown, metres)
    L(x)   landmark distance: distance from x to the nearest *obstacle* (a known obstacle cell or
           the map's border) — what a range sensor can range on; unknown cells return no echo
    z(x)   corner weight: clip(1 − (d_corner(x) − L(x)) / corner_zone_m, 0, 1). The nearest range
           hits at least d_corner − L from a corner (triangle inequality), so z > 0 where it may
           hit within `corner_zone_m` of one (the corner error zone), 1 at the corner itself, and
           tapering to 0 at the zone's edge (the share of the zone's echoes still near the corner)
    e(x) = absolute_error_m + relative_error · L(x)
           + z(x) · (corner_error_m + corner_relative_error · L(x))
    x ∈ AN  ⇔  c(x) ≥ r + e(x)                                   (robot disc plus error disc free)

e(x) is the positioning error of a range-based localiser (sonar): an absolute part plus a part
proportional to the measured range (`relative_error`: metres of error per metre of range), widened
where the ranges come from near a corner, where sonar is worst (false echoes, non-perpendicular
incidence, §3.1): "the original WS reduced by the error zones at the corners". On a plain free
mask L = c. `traffic.agent_types` derives these parameters from a sensor model (for the simulated
agents: the sonar's own range noise and corner-echo parameters, `SonarConfig`). `keep_clear`
cells (poorly known free cells, `traffic.map_error`) are kept r away from, without the error.

Algorithm (all per cell, vectorised): Euclidean distance transforms of the free mask and of the
obstacle mask (padded with a blocked border) give c and L at every cell centre (minus half a cell,
so they measure to the blocked cell's edge); corners are the vertices of the simplified free-space
boundary whose turning angle exceeds `corner_angle_deg`, and a third distance transform from those
points gives d_corner. e(x) is kept per cell (`error_grid_m`). The AN mask is the set of cells
meeting the condition. Its polygon (`geometry`, world metres) is the
marching-squares contour of the mask at 0.5 (cell centres of the mask lie ≥ 0.35 cells inside),
simplified by 0.3 cells so every mask cell centre stays inside it. `contains` uses the polygon.

Between cell centres, what an agent driving a line needs is checked exactly: `clearance_points`
is the distance to the nearest non-free cell's square (`CellDistance`), `keeps_margin` whether a
polyline keeps r + e(x) from them. The polygon alone does not say so on coarse cells: beside a wall
whose neighbouring cells are in the mask it reaches the wall's face (1 m cells, r = 0.25 m: a line
0.002 m from a wall lies inside it), and the clearance grid interpolated between cell centres read
0.479 m there.

Accessibility (§3.2 definition): the AN's connected components; free-space regions whose AN falls
apart into several components are joined only through gaps narrower than 2(r + e) — the places
where d(NA_i, NA_i+1) > 2r fails — and are reported as `NarrowGap`s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy import ndimage
from shapely.geometry import MultiPolygon, Point, Polygon

from corridor.traffic.geometry import polygon_parts
from corridor.traffic.world import GridExtent, Workspace

BoolGrid = NDArray[np.bool_]
FloatGrid = NDArray[np.float64]

FREE = 1
UNKNOWN = 0
OBSTACLE = -1

#: Simplification tolerance of the AN polygon, in cells (< 0.35 keeps mask cell centres inside).
POLYGON_TOLERANCE_CELLS = 0.3
#: Tolerance (cells) of the free-space boundary simplification used to find corners.
CORNER_TOLERANCE_CELLS = 1.0
#: `keeps_margin`: lines are checked at points this far apart, and may come this much closer
#: (outermost lanes run on the AN's boundary).
MARGIN_STEP_M = 0.05
MARGIN_TOLERANCE_M = 1e-3


class NavigationAreaError(ValueError):
    """The map or the agent type cannot give an area of navigation (the message says why)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentType:
    """An agent type: its size and the error model of its navigation (see the module docstring).

    `relative_error` is metres of positioning error per metre of distance to the nearest wall or
    landmark (the range the localiser measures); in a corner error zone (the nearest range may hit
    within `corner_zone_m` of a corner) the error grows by `corner_error_m` plus
    `corner_relative_error` per metre of range; `corner_angle_deg` is the turning angle that makes
    a corner.
    """

    name: str = "default"
    radius_m: float = 0.4
    absolute_error_m: float = 0.1
    relative_error: float = 0.02
    corner_error_m: float = 0.2
    corner_relative_error: float = 0.0
    corner_zone_m: float = 0.5
    corner_angle_deg: float = 40.0

    def __post_init__(self) -> None:
        for label, value in (
            ("radius_m", self.radius_m),
            ("absolute_error_m", self.absolute_error_m),
            ("relative_error", self.relative_error),
            ("corner_error_m", self.corner_error_m),
            ("corner_relative_error", self.corner_relative_error),
            ("corner_zone_m", self.corner_zone_m),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise NavigationAreaError(f"agent type {self.name!r}: {label} must be finite and >= 0, got {value}")
        if self.radius_m <= 0:
            raise NavigationAreaError(f"agent type {self.name!r}: radius_m must be positive, got {self.radius_m}")
        if self.relative_error + self.corner_relative_error >= 1:
            raise NavigationAreaError(
                f"agent type {self.name!r}: relative_error (+ corner_relative_error) must be < 1, "
                f"got {self.relative_error} + {self.corner_relative_error}"
            )
        if not (0 < self.corner_angle_deg < 180):
            raise NavigationAreaError(f"agent type {self.name!r}: corner_angle_deg must be in (0, 180)")

    @property
    def wall_margin_m(self) -> float:
        """The clearance the AN keeps from walls: (r + absolute) / (1 − relative)."""
        return (self.radius_m + self.absolute_error_m) / (1.0 - self.relative_error)

    @property
    def corner_margin_m(self) -> float:
        """The clearance the AN keeps from walls inside a corner error zone."""
        relative = self.relative_error + self.corner_relative_error
        return (self.radius_m + self.absolute_error_m + self.corner_error_m) / (1.0 - relative)

    def navigation_error_m(self, landmark_m: float, *, corner_weight: float = 0.0) -> float:
        """e(x) at a point whose nearest landmark is `landmark_m` away, with corner weight z(x)."""
        error = self.absolute_error_m + self.relative_error * landmark_m
        return error + corner_weight * (self.corner_error_m + self.corner_relative_error * landmark_m)

    def corner_weight_grid(self, corner_distance_m: FloatGrid, landmark_m: FloatGrid) -> FloatGrid:
        """z(x) per cell: 1 at a corner, tapering to 0 where the nearest range hits `corner_zone_m` from it."""
        excess = corner_distance_m - landmark_m
        if self.corner_zone_m <= 0:
            return np.asarray(excess <= 0, dtype=np.float64)
        return np.asarray(np.clip(1.0 - excess / self.corner_zone_m, 0.0, 1.0), dtype=np.float64)

    def navigation_error_grid(self, landmark_m: FloatGrid, corner_weight: FloatGrid) -> FloatGrid:
        """e(x) per cell from the landmark-distance grid and the corner weights."""
        error = self.absolute_error_m + self.relative_error * landmark_m
        corner = self.corner_error_m + self.corner_relative_error * landmark_m
        return np.asarray(error + corner_weight * corner, dtype=np.float64)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class AreaOfNavigation(GridExtent):
    """The AN of one agent type on one map.

    `mask[row, col]` is True on cells whose centre is in the AN (row 0 at the bottom);
    `geometry` the same region as a shapely (Multi)Polygon in world metres; `components` its parts,
    largest first; `clearance_grid_m` the distance of each cell centre to the nearest non-free
    cell (what the mask is decided on); `inner_distance_grid_m` the distance of each AN cell to
    the nearest non-AN cell. `clearance_points` is exact anywhere (module docstring).
    """

    agent_type: AgentType
    resolution_m: float
    free: BoolGrid
    mask: BoolGrid
    geometry: Polygon | MultiPolygon
    components: tuple[Polygon, ...]
    clearance_grid_m: FloatGrid
    landmark_grid_m: FloatGrid
    error_grid_m: FloatGrid
    corner_weight_grid: FloatGrid
    inner_distance_grid_m: FloatGrid
    corners_m: NDArray[np.float64]
    # the exact distance to the non-free cells (`CellDistance`), built on first use
    derived: dict[str, Any] = field(default_factory=dict, init=False, repr=False)

    @property
    def grid_shape(self) -> tuple[int, int]:
        return int(self.mask.shape[0]), int(self.mask.shape[1])

    @property
    def area_m2(self) -> float:
        return float(self.geometry.area)

    def contains(self, x_m: float, y_m: float) -> bool:
        """True when the world point lies inside the AN polygon."""
        return bool(shapely.contains_xy(self.geometry, x_m, y_m))

    def contains_points(self, points_m: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Vectorised `contains` for an (N, 2) array of world points."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
        result: NDArray[np.bool_] = shapely.contains_xy(self.geometry, pts[:, 0], pts[:, 1])
        return result

    def covers_line(self, points_m: NDArray[np.float64]) -> bool:
        """True when the polyline through `points_m` lies inside the AN (boundary included)."""
        return bool(shapely.covers(self.geometry, shapely.linestrings(np.asarray(points_m, dtype=np.float64))))

    def clearance_m(self, x_m: float, y_m: float) -> float:
        """Distance (metres) from the point to the nearest obstacle or unknown cell; 0 outside the map."""
        return float(self.clearance_points(np.array([[x_m, y_m]]))[0])

    def clearance_points(self, points_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Vectorised `clearance_m`: the exact distance to the nearest non-free cell's square, or
        to the map's edge (0 inside a non-free cell and outside the map), as
        `traffic.obstacle_margin.distance_to_obstacles` measures the truth. Not the grid
        interpolated between cell centres: beside an obstacle's side on 1 m cells that read up to
        half a cell too much (0.479 m at a point 0.002 m from a wall)."""
        found = self.derived.get("cell-distance")
        if not isinstance(found, CellDistance):
            found = self.derived["cell-distance"] = CellDistance(np.logical_not(self.free), self.resolution_m)
        return found(points_m)

    def margin_points(self, points_m: NDArray[np.float64], radius_m: float | None = None) -> NDArray[np.float64]:
        """Exact clearance minus what the AN keeps there, r + e(x) (`radius_m`: r, default the
        type's): negative where an agent centred on the point would reach into the error disc."""
        radius = self.agent_type.radius_m if radius_m is None else radius_m
        return self.clearance_points(points_m) - radius - self.error_points(points_m)

    def segment_margins(
        self, a_m: NDArray[np.float64], b_m: NDArray[np.float64], radius_m: float | None = None
    ) -> NDArray[np.float64]:
        """The least `margin_points` along each straight segment a[i] → b[i] ((N, 2) each),
        checked every MARGIN_STEP_M: vectorised `keeps_margin` for many lines at once."""
        starts = np.asarray(a_m, dtype=np.float64).reshape(-1, 2)
        ends = np.asarray(b_m, dtype=np.float64).reshape(-1, 2)
        least = np.full(len(starts), np.inf)
        if not len(starts):
            return least
        owner, dense = _sample_segments(starts, ends, MARGIN_STEP_M)
        np.minimum.at(least, owner, self.margin_points(dense, radius_m))
        return least

    def segments_keep_margin(
        self, a_m: NDArray[np.float64], b_m: NDArray[np.float64], radius_m: float | None = None
    ) -> NDArray[np.bool_]:
        """Which segments a[i] → b[i] keep r + e(x) (`segment_margins` ≥ −MARGIN_TOLERANCE_M).
        Screened first every half cell h: the distance changes by at most h/2 between a sample
        and the points around it, and e(x) is at most its largest value over the sample's cell and
        the 8 around it, so a segment that keeps h/2 more than that at every sample keeps the
        margin everywhere; only the others are checked every MARGIN_STEP_M."""
        starts = np.asarray(a_m, dtype=np.float64).reshape(-1, 2)
        ends = np.asarray(b_m, dtype=np.float64).reshape(-1, 2)
        result = np.zeros(len(starts), dtype=np.bool_)
        if not len(starts):
            return result
        radius = self.agent_type.radius_m if radius_m is None else radius_m
        step = 0.5 * self.resolution_m
        owner, dense = _sample_segments(starts, ends, step)
        cols = np.clip(np.floor(dense[:, 0] / self.resolution_m).astype(np.int64), 0, self.width_cells - 1)
        rows = np.clip(np.floor(dense[:, 1] / self.resolution_m).astype(np.int64), 0, self.height_cells - 1)
        need = radius + self._error_around()[rows, cols] + 0.5 * step
        spare = np.full(len(starts), np.inf)
        np.minimum.at(spare, owner, self.clearance_points(dense) - need)
        result[spare >= 0.0] = True
        unsure = np.nonzero(~result)[0]
        if len(unsure):
            result[unsure] = self.segment_margins(starts[unsure], ends[unsure], radius_m) >= -MARGIN_TOLERANCE_M
        return result

    def _error_around(self) -> FloatGrid:
        """e(x)'s largest value over each cell and its 8 neighbours (memoised)."""
        found = self.derived.get("error-around")
        if not isinstance(found, np.ndarray):
            found = self.derived["error-around"] = ndimage.maximum_filter(self.error_grid_m, size=3, mode="nearest")
        return found

    def keeps_margin(self, points_m: NDArray[np.float64], radius_m: float | None = None) -> bool:
        """Whether the polyline through `points_m` (checked every MARGIN_STEP_M) keeps r + e(x)
        from every non-free cell, within MARGIN_TOLERANCE_M: what an agent driving along it needs."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
        if len(pts) < 2:
            return bool(np.all(self.margin_points(pts, radius_m) >= -MARGIN_TOLERANCE_M))
        return bool(np.all(self.segments_keep_margin(pts[:-1], pts[1:], radius_m)))

    def error_points(self, points_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """e(x) at world points (the value of the cell holding each point; outside: the map's max)."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
        cols = np.floor(pts[:, 0] / self.resolution_m).astype(np.int64)
        rows = np.floor(pts[:, 1] / self.resolution_m).astype(np.int64)
        inside = (cols >= 0) & (rows >= 0) & (cols < self.width_cells) & (rows < self.height_cells)
        values = np.full(pts.shape[0], float(self.error_grid_m.max()), dtype=np.float64)
        values[inside] = self.error_grid_m[rows[inside], cols[inside]]
        return values

    @property
    def max_error_m(self) -> float:
        """The largest e(x) over the AN's cells."""
        return float(self.error_grid_m[self.mask].max())

    def component_of(self, x_m: float, y_m: float) -> int | None:
        """Index into `components` of the part holding the point, or None outside the AN."""
        for index, part in enumerate(self.components):
            if shapely.contains_xy(part, x_m, y_m):
                return index
        return None

    def cell_centre(self, col: int, row: int) -> tuple[float, float]:
        return (col + 0.5) * self.resolution_m, (row + 0.5) * self.resolution_m


def _sample_segments(
    starts: NDArray[np.float64], ends: NDArray[np.float64], step_m: float
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Points along each segment, both ends included, at most `step_m` apart: (owner, points)."""
    counts = np.maximum(1, np.ceil(np.hypot(*(ends - starts).T) / step_m).astype(np.int64)) + 1
    owner = np.repeat(np.arange(len(starts)), counts)
    offsets = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    t = offsets / np.repeat(counts - 1, counts)
    return owner, starts[owner] + t[:, None] * (ends - starts)[owner]


class CellDistance:
    """Exact distance (metres) from points to the union of a grid's blocked cells, each a closed
    square, and the grid's outside (0 inside either).

    The blocked cells that border free space (and a ring of cells around the grid, for its
    outside) go into a KD-tree of their centres. A square lies within half a diagonal of its
    centre, so once the nearest of a point's k nearest squares is d away, a square whose centre is
    further than d + √½ cells cannot be nearer: the k nearest centres are enough where the k-th is
    further than that (for the other points, k grows fourfold until it is)."""

    NEAREST = 8

    def __init__(self, blocked: BoolGrid, resolution_m: float) -> None:
        from scipy.spatial import cKDTree

        padded = np.pad(np.asarray(blocked, dtype=np.bool_), 1, constant_values=True)
        border = padded & ndimage.binary_dilation(~padded, structure=np.ones((3, 3), dtype=np.bool_))
        rows, cols = np.nonzero(border)
        self._centres = np.stack([cols - 0.5, rows - 0.5], axis=1).astype(np.float64)  # cells, unpadded
        self._tree = cKDTree(self._centres)
        self._blocked = np.asarray(blocked, dtype=np.bool_)
        self._resolution = float(resolution_m)

    def __call__(self, points_m: NDArray[np.float64]) -> NDArray[np.float64]:
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2) / self._resolution
        out = np.zeros(len(pts))
        if not len(pts):
            return out
        cols, rows = np.floor(pts[:, 0]).astype(np.int64), np.floor(pts[:, 1]).astype(np.int64)
        height, width = self._blocked.shape
        inside = (cols >= 0) & (rows >= 0) & (cols < width) & (rows < height)
        inside[inside] = ~self._blocked[rows[inside], cols[inside]]
        query = pts[inside]
        if not len(query):
            return out
        best = np.full(len(query), np.inf)
        todo = np.arange(len(query))
        k = self.NEAREST
        while len(todo):
            k = min(k, len(self._centres))
            centre_distance, index = self._tree.query(query[todo], k=k)
            index = np.asarray(index).reshape(len(todo), k)
            best[todo] = self._square_distance(query[todo, None, :], self._centres[index]).min(axis=1)
            if k == len(self._centres):
                break
            farthest = np.asarray(centre_distance).reshape(len(todo), k)[:, -1]
            todo = todo[farthest < best[todo] + math.sqrt(0.5)]  # a square further down may be nearer
            k *= 4
        out[inside] = best * self._resolution
        return out

    @staticmethod
    def _square_distance(points: NDArray[np.float64], centres: NDArray[np.float64]) -> NDArray[np.float64]:
        gap = np.maximum(np.abs(points - centres) - 0.5, 0.0)
        return np.asarray(np.hypot(gap[..., 0], gap[..., 1]), dtype=np.float64)


@dataclass(frozen=True, slots=True, kw_only=True)
class NarrowGap:
    """A place where free space continues but the AN does not: two AN components closer than the
    agent's diameter plus its navigation error. `width_m` is the free width there (≈ 2·clearance)."""

    between: tuple[int, int]
    location_m: tuple[float, float]
    width_m: float
    required_m: float


@dataclass(frozen=True, slots=True, kw_only=True)
class Accessibility:
    """Connected components of the AN (largest first) and the narrow gaps between them."""

    components: tuple[Polygon, ...]
    areas_m2: tuple[float, ...]
    narrow_gaps: tuple[NarrowGap, ...]

    @property
    def largest(self) -> Polygon:
        return self.components[0]

    @property
    def is_accessible(self) -> bool:
        """True when the AN is one connected region (the paper's accessibility definition)."""
        return len(self.components) == 1


# ---------------------------------------------------------------------------------------------
# Building the AN


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class FreeSpaceField:
    """The type-independent part of the AN computation on one grid: free and obstacle masks,
    clearance c, landmark distance L, the free space's corners and the distance to them."""

    resolution_m: float
    free: BoolGrid
    clearance_grid_m: FloatGrid
    landmark_grid_m: FloatGrid
    corners_m: NDArray[np.float64]
    corner_distance_grid_m: FloatGrid
    corner_angle_deg: float

    def navigation_mask(self, agent_type: AgentType) -> tuple[BoolGrid, FloatGrid, FloatGrid]:
        """(AN mask, e(x), z(x)) of one agent type: cells with c(x) ≥ r + e(x)."""
        if len(self.corners_m):
            weight = np.where(
                self.free, agent_type.corner_weight_grid(self.corner_distance_grid_m, self.landmark_grid_m), 0.0
            )
        else:
            weight = np.zeros(self.free.shape, dtype=np.float64)
        error = agent_type.navigation_error_grid(self.landmark_grid_m, weight)
        mask = self.free & (self.clearance_grid_m >= agent_type.radius_m + error)
        return np.asarray(mask, dtype=np.bool_), error, np.asarray(weight, dtype=np.float64)


def free_space_field(
    grid: NDArray[np.bool_] | NDArray[np.int8], *, resolution_m: float, corner_angle_deg: float = 40.0
) -> FreeSpaceField:
    """c, L and the corners of a free mask (bool) or tri-state grid; see the module docstring."""
    free = _free_mask(grid)
    obstacle = _obstacle_mask(grid)
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise NavigationAreaError(f"resolution must be positive, got {resolution_m}")
    res = float(resolution_m)
    clearance = np.where(free, _distance_to_blocked(free, res), 0.0)
    landmark = np.where(free, _distance_to_blocked(~obstacle, res), 0.0)
    corners = free_space_corners(free, resolution_m=res, corner_angle_deg=corner_angle_deg)
    corner_distance = np.full(free.shape, np.inf)
    if len(corners):
        corner_cells = np.ones(free.shape, dtype=np.bool_)
        cols = np.clip((corners[:, 0] / res).astype(np.int64), 0, free.shape[1] - 1)
        rows = np.clip((corners[:, 1] / res).astype(np.int64), 0, free.shape[0] - 1)
        corner_cells[rows, cols] = False
        corner_distance = ndimage.distance_transform_edt(corner_cells) * res
    for array in (free, clearance, landmark, corners, corner_distance):
        array.flags.writeable = False
    return FreeSpaceField(
        resolution_m=res, free=free, clearance_grid_m=clearance, landmark_grid_m=landmark, corners_m=corners,
        corner_distance_grid_m=corner_distance, corner_angle_deg=corner_angle_deg,
    )  # fmt: skip


def area_of_navigation(
    grid: NDArray[np.bool_] | NDArray[np.int8],
    *,
    resolution_m: float,
    agent_type: AgentType,
    field: FreeSpaceField | None = None,
    keep_clear: BoolGrid | None = None,
) -> AreaOfNavigation:
    """The AN of `agent_type` on a free mask (bool) or a tri-state grid (int: 1 free, 0 unknown, -1 obstacle).

    `field` (the grid's `free_space_field`, computed once for several types) saves the distance
    transforms. `keep_clear` marks free cells the agent's footprint must not touch although they
    need no error margin (cells the map knows poorly, traffic.map_error): the AN keeps r from them.
    Error handling: raises NavigationAreaError on a grid that is not 2-D, a bad
    resolution, or a map where no cell is free enough for this agent type.
    """
    if field is None or field.corner_angle_deg != agent_type.corner_angle_deg:
        field = free_space_field(grid, resolution_m=resolution_m, corner_angle_deg=agent_type.corner_angle_deg)
    res = field.resolution_m
    free, clearance, landmark, corners = field.free, field.clearance_grid_m, field.landmark_grid_m, field.corners_m
    mask, error, corner_weight = field.navigation_mask(agent_type)
    if keep_clear is not None and keep_clear.any():
        clear_of = _distance_to_blocked(np.logical_not(keep_clear), res)
        mask = mask & ~keep_clear & (clear_of >= agent_type.radius_m)
    if not mask.any():
        raise NavigationAreaError(
            f"no cell is free enough for agent type {agent_type.name!r} "
            f"(needs {agent_type.wall_margin_m:.2f} m from every wall)"
        )
    geometry = mask_to_geometry(mask, resolution_m=res, tolerance_cells=POLYGON_TOLERANCE_CELLS)
    parts = polygon_parts(geometry)
    parts.sort(key=lambda part: -part.area)
    inner = ndimage.distance_transform_edt(np.pad(mask, 1, constant_values=False))[1:-1, 1:-1] * res
    shapely.prepare(geometry)
    for part in parts:
        shapely.prepare(part)
    for array in (mask, error, corner_weight, inner):
        array.flags.writeable = False
    return AreaOfNavigation(
        agent_type=agent_type,
        resolution_m=res,
        free=free,
        mask=mask,
        geometry=geometry,
        components=tuple(parts),
        clearance_grid_m=clearance,
        landmark_grid_m=landmark,
        error_grid_m=error,
        corner_weight_grid=corner_weight,
        inner_distance_grid_m=inner,
        corners_m=corners,
    )


def area_from_workspace(workspace: Workspace, agent_type: AgentType | None = None) -> AreaOfNavigation:
    """The AN on a ground-truth map (planning on a known map): free = not occupied."""
    return area_of_navigation(
        np.ascontiguousarray(~workspace.occupied),
        resolution_m=workspace.resolution_m,
        agent_type=AgentType() if agent_type is None else agent_type,
    )


def areas_per_type(
    grid: NDArray[np.bool_] | NDArray[np.int8], *, resolution_m: float, agent_types: tuple[AgentType, ...]
) -> dict[str, AreaOfNavigation]:
    """One AN per agent type (§3.1: inhomogeneous fleets need one each), keyed by type name.

    Error handling: raises NavigationAreaError on two types of one name, or as `area_of_navigation`."""
    names = [kind.name for kind in agent_types]
    if len(set(names)) != len(names):
        raise NavigationAreaError(f"agent type names must be unique, got {names}")
    fields_by_angle: dict[float, FreeSpaceField] = {}
    out: dict[str, AreaOfNavigation] = {}
    for kind in agent_types:
        angle = kind.corner_angle_deg
        if angle not in fields_by_angle:
            fields_by_angle[angle] = free_space_field(grid, resolution_m=resolution_m, corner_angle_deg=angle)
        out[kind.name] = area_of_navigation(
            grid, resolution_m=resolution_m, agent_type=kind, field=fields_by_angle[angle]
        )
    return out


def accessibility(an: AreaOfNavigation) -> Accessibility:
    """Components of the AN and the narrow gaps (free space continues, the AN does not)."""
    components = an.components
    gaps: list[NarrowGap] = []
    if len(components) > 1:
        free_labels, _ = ndimage.label(an.free, structure=np.ones((3, 3), dtype=np.int8))
        res = an.resolution_m
        region_of: list[int] = []
        for part in components:
            point = part.representative_point()
            col, row = int(point.x / res), int(point.y / res)
            col = min(max(col, 0), an.width_cells - 1)
            row = min(max(row, 0), an.height_cells - 1)
            region_of.append(int(free_labels[row, col]))
        tree = shapely.STRtree(list(components))
        reach = 2.0 * max(an.agent_type.corner_margin_m, an.max_error_m + an.agent_type.radius_m) + 2.0 * res
        left, right = tree.query(list(components), predicate="dwithin", distance=reach)
        for i, j in zip(left.tolist(), right.tolist(), strict=True):
            if i >= j or region_of[i] != region_of[j] or region_of[i] == 0:
                continue
            (ax, ay), (bx, by) = shapely.get_coordinates(shapely.shortest_line(components[i], components[j]))
            mid = ((float(ax) + float(bx)) / 2.0, (float(ay) + float(by)) / 2.0)
            width = 2.0 * an.clearance_m(*mid)
            error = float(an.error_points(np.array([mid]))[0])
            required = 2.0 * (an.agent_type.radius_m + error)
            gaps.append(NarrowGap(between=(i, j), location_m=mid, width_m=width, required_m=required))
    return Accessibility(
        components=components,
        areas_m2=tuple(float(part.area) for part in components),
        narrow_gaps=tuple(gaps),
    )


# ---------------------------------------------------------------------------------------------
# Helpers


def _free_mask(grid: NDArray[np.bool_] | NDArray[np.int8]) -> BoolGrid:
    array = np.asarray(grid)
    if array.ndim != 2 or array.size == 0:
        raise NavigationAreaError(f"the map must be a non-empty 2-D grid, got shape {array.shape}")
    if array.dtype == np.bool_:
        return np.array(array, dtype=np.bool_, copy=True)
    if not np.issubdtype(array.dtype, np.integer):
        raise NavigationAreaError(
            f"the map must be bool (free) or int (1 free / 0 unknown / -1 obstacle), got {array.dtype}"
        )
    if array.min() < OBSTACLE or array.max() > FREE:
        raise NavigationAreaError("a tri-state map holds only 1 (free), 0 (unknown) and -1 (obstacle)")
    return np.asarray(array == FREE, dtype=np.bool_)


def _obstacle_mask(grid: NDArray[np.bool_] | NDArray[np.int8]) -> BoolGrid:
    """Cells a range sensor can range on: every non-free cell of a bool mask, the obstacle (−1)
    cells of a tri-state grid (unknown cells give no echo)."""
    array = np.asarray(grid)
    if array.dtype == np.bool_:
        return np.logical_not(array)
    return np.asarray(array == OBSTACLE, dtype=np.bool_)


def _distance_to_blocked(open_cells: BoolGrid, resolution_m: float) -> FloatGrid:
    """Distance (metres) from each cell centre to the nearest face of a cell not in `open_cells`
    (the map's outside counts as blocked)."""
    padded = np.pad(open_cells, 1, constant_values=False)
    centre_distance = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * resolution_m
    return np.asarray(np.maximum(centre_distance - 0.5 * resolution_m, 0.0), dtype=np.float64)


def mask_to_geometry(mask: BoolGrid, *, resolution_m: float, tolerance_cells: float) -> Polygon | MultiPolygon:
    """The region of a cell mask as polygons in world metres (marching squares at 0.5, simplified).

    Contours are closed by a blocked pad; in (x = col, y = row) coordinates outer rings run
    counter-clockwise and holes clockwise, so each hole goes to the smallest larger shell around it.
    """
    from skimage.measure import find_contours

    padded = np.pad(mask, 1, constant_values=False).astype(np.float32)
    shells: list[NDArray[np.float64]] = []
    holes: list[NDArray[np.float64]] = []
    for contour in find_contours(padded, 0.5, fully_connected="high"):  # type: ignore[no-untyped-call]
        if len(contour) < 4:
            continue
        ring = np.empty_like(contour)
        ring[:, 0] = (contour[:, 1] - 0.5) * resolution_m
        ring[:, 1] = (contour[:, 0] - 0.5) * resolution_m
        x, y = ring[:, 0], ring[:, 1]
        signed_area = 0.5 * float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))
        if signed_area > 0:
            shells.append(ring)
        elif signed_area < 0:
            holes.append(ring)
    shell_polys = [Polygon(ring) for ring in shells]
    shell_areas = np.array([poly.area for poly in shell_polys])
    hole_lists: list[list[NDArray[np.float64]]] = [[] for _ in shells]
    if holes and shell_polys:
        tree = shapely.STRtree(shell_polys)
        for ring in holes:
            hole_area = float(Polygon(ring).area)
            candidates = tree.query(Point(ring[0]), predicate="intersects")
            best = -1
            for index in candidates.tolist():
                if shell_areas[index] > hole_area and (best < 0 or shell_areas[index] < shell_areas[best]):
                    best = index
            if best >= 0:
                hole_lists[best].append(ring)
    tolerance = tolerance_cells * resolution_m
    polygons: list[Polygon] = []
    for ring, hole_rings in zip(shells, hole_lists, strict=True):
        polygon = Polygon(ring, hole_rings).simplify(tolerance, preserve_topology=True)
        if not polygon.is_valid:
            polygon = shapely.make_valid(polygon)
        polygons.extend(polygon_parts(polygon))
    if not polygons:
        return Polygon()
    if len(polygons) == 1:
        return polygons[0]
    return MultiPolygon(polygons)


def free_space_corners(free: BoolGrid, *, resolution_m: float, corner_angle_deg: float) -> NDArray[np.float64]:
    """Corners of the free space (world metres, (N, 2)): vertices of its simplified boundary whose
    turning angle exceeds `corner_angle_deg` (both the convex corners of obstacles and the inner
    corners of rooms)."""
    geometry = mask_to_geometry(free, resolution_m=resolution_m, tolerance_cells=CORNER_TOLERANCE_CELLS)
    threshold = math.radians(corner_angle_deg)
    corners: list[NDArray[np.float64]] = []
    for part in polygon_parts(geometry):
        for ring in [part.exterior, *part.interiors]:
            coords = np.asarray(ring.coords)[:-1]
            if len(coords) < 3:
                continue
            incoming = coords - np.roll(coords, 1, axis=0)
            outgoing = np.roll(coords, -1, axis=0) - coords
            turn = np.abs(
                np.arctan2(
                    incoming[:, 0] * outgoing[:, 1] - incoming[:, 1] * outgoing[:, 0],
                    np.sum(incoming * outgoing, axis=1),
                )
            )
            corners.append(coords[turn > threshold])
    if not corners:
        return np.zeros((0, 2))
    return np.concatenate(corners)
