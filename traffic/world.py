"""Workspaces: boolean occupancy grids in a metric world frame (DESIGN §3.1).

Frames. Inside corridor every coordinate is in the **grid frame**: origin at the lower-left corner
of the map, x to the right, y up, metres. The grid is stored as `occupied[row, col]` with **row 0
at the bottom** (y = 0), so cell (col, row) covers [col·res, (col+1)·res) × [row·res, (row+1)·res)
and its centre is ((col+½)·res, (row+½)·res). Every input and output a user sees (CLI points,
exports, recordings) is in the **map frame** (ROS map_server): grid frame + `origin_m`, the map
position of the lower-left corner (a map_server YAML's `origin`; (0, 0) for the other sources, so
for them both frames coincide). `Workspace.to_map` / `from_map` convert.
Image and MovingAI files are written top row first; the loaders flip them.

This module is pure (no file I/O): `corridor.maps.load_workspace` reads the files. Sources:
- PNG/BMP (any image Pillow reads): dark (< 50 % grey) is obstacle; give `resolution_m`.
- ROS map_server PGM + YAML: the YAML's `image`, `resolution`, `origin` ([x, y, yaw]; yaw must
  be 0), `mode` (trinary, scale, raw), `negate`, `occupied_thresh`, `free_thresh`; only free cells
  are free in the ground truth (unknown and, in scale mode, partly occupied cells count as
  obstacles).
- MovingAI `.map` (`type`, `height`, `width`, `map`; `.`, `G`, `S` passable; `@`, `O`, `T`, `W`
  blocked): 1 cell = 1 m unless `resolution_m` is given.
- Built-in named maps (`builtin_names()`), the default `hall`: a hall with obstacles of different
  shapes, in the spirit of the paper's case study (Figures 3-4).

The ground truth is for simulated agents and validation only, never for the host's mapping.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

BoolGrid = NDArray[np.bool_]

DEFAULT_MAP = "hall"
MOVINGAI_PASSABLE = frozenset(".GS")
IMAGE_SUFFIXES = frozenset({".png", ".bmp", ".jpg", ".jpeg", ".gif", ".tif", ".tiff"})


class WorkspaceError(ValueError):
    """A workspace could not be loaded: the message names the file and what was wrong."""


class GridExtent:
    """Sizes of a map stored as a grid of square cells (rows, cols) of `resolution_m` metres."""

    __slots__ = ()
    resolution_m: float

    @property
    def grid_shape(self) -> tuple[int, int]:
        raise NotImplementedError

    @property
    def height_cells(self) -> int:
        return self.grid_shape[0]

    @property
    def width_cells(self) -> int:
        return self.grid_shape[1]

    @property
    def width_m(self) -> float:
        return self.width_cells * self.resolution_m

    @property
    def height_m(self) -> float:
        return self.height_cells * self.resolution_m


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Workspace(GridExtent):
    """A ground-truth occupancy grid. `occupied[row, col]`, row 0 at the bottom (y up)."""

    name: str
    occupied: BoolGrid
    resolution_m: float
    # The map frame position of the grid's lower-left corner (ROS map_server `origin`); every
    # coordinate inside corridor is in the grid frame, inputs and outputs in the map frame.
    origin_m: tuple[float, float] = (0.0, 0.0)
    # Quantities derived from this (immutable) map by pure functions, memoised on the map itself so
    # they live and die with it: e.g. the sonar's surface normals, the true PF of the metrics.
    derived: dict[tuple[Any, ...], Any] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.occupied.ndim != 2 or self.occupied.dtype != np.bool_:
            raise WorkspaceError(f"{self.name}: occupancy must be a 2-D bool array")
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise WorkspaceError(f"{self.name}: resolution must be positive, got {self.resolution_m}")
        if not (~self.occupied).any():
            raise WorkspaceError(f"{self.name}: the map has no free cell")
        self.occupied.flags.writeable = False

    @property
    def grid_shape(self) -> tuple[int, int]:
        return int(self.occupied.shape[0]), int(self.occupied.shape[1])

    @property
    def free(self) -> BoolGrid:
        return ~self.occupied

    def to_map(self, x_m: float, y_m: float) -> tuple[float, float]:
        """Grid frame (corridor's internal frame) → map frame (inputs and outputs)."""
        return x_m + self.origin_m[0], y_m + self.origin_m[1]

    def from_map(self, x_m: float, y_m: float) -> tuple[float, float]:
        """Map frame → grid frame."""
        return x_m - self.origin_m[0], y_m - self.origin_m[1]

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        """(col, row) of the cell holding a world point (may lie outside the grid)."""
        return int(math.floor(x_m / self.resolution_m)), int(math.floor(y_m / self.resolution_m))

    def centre_of(self, col: int, row: int) -> tuple[float, float]:
        return (col + 0.5) * self.resolution_m, (row + 0.5) * self.resolution_m

    def inside(self, x_m: float, y_m: float) -> bool:
        return 0.0 <= x_m < self.width_m and 0.0 <= y_m < self.height_m

    def is_free_xy(self, x_m: float, y_m: float) -> bool:
        """True when the point lies inside the map on a free cell."""
        if not self.inside(x_m, y_m):
            return False
        col, row = self.cell_of(x_m, y_m)
        return not bool(self.occupied[row, col])

    def cell_centres_m(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """x and y of every cell centre, each shaped like the grid."""
        cols = (np.arange(self.width_cells) + 0.5) * self.resolution_m
        rows = (np.arange(self.height_cells) + 0.5) * self.resolution_m
        x_m, y_m = np.meshgrid(cols, rows)
        return x_m, y_m


# ---------------------------------------------------------------------------------------------
# Parsing (pure: text and arrays in, grids out; reading files is corridor.maps' job)


def parse_movingai_grid(text: str, *, label: str) -> BoolGrid:
    """The blocked cells of a MovingAI `.map` text, **as in the file**: row 0 is the top row (y = row
    in `.scen` files), column = x. True = blocked. `label` names the source in errors.

    Error handling: raises WorkspaceError on a malformed header/body.
    """
    lines = text.splitlines()
    header: dict[str, str] = {}
    body_start = None
    for index, line in enumerate(lines[:8]):
        words = line.split()
        if words == ["map"]:
            body_start = index + 1
            break
        if len(words) == 2:
            header[words[0]] = words[1]
    if body_start is None or "height" not in header or "width" not in header:
        raise WorkspaceError(f"{label}: missing MovingAI header (type/height/width/map)")
    try:
        height, width = int(header["height"]), int(header["width"])
    except ValueError:
        raise WorkspaceError(f"{label}: height/width are not integers") from None
    body = [line.rstrip("\r\n") for line in lines[body_start : body_start + height]]
    if len(body) != height or any(len(row) < width for row in body):
        raise WorkspaceError(f"{label}: expected {height} rows of {width} cells")
    chars = np.array([list(row[:width]) for row in body])
    passable = np.isin(chars, list(MOVINGAI_PASSABLE))
    return ~passable


def workspace_from_top_first(
    name: str, occupied_top_first: BoolGrid, *, resolution_m: float, origin_m: tuple[float, float] = (0.0, 0.0)
) -> Workspace:
    """A Workspace from a grid written top row first (images, MovingAI files)."""
    return Workspace(
        name=name, occupied=np.ascontiguousarray(occupied_top_first[::-1]), resolution_m=resolution_m,
        origin_m=origin_m,
    )  # fmt: skip


def builtin_workspace(name: str, *, resolution_m: float | None = None) -> Workspace | None:
    """The built-in map `name` (optionally at another resolution), or None when there is none."""
    if name not in BUILTIN_MAPS:
        return None
    workspace = BUILTIN_MAPS[name]()
    if resolution_m is not None:
        workspace = Workspace(
            name=workspace.name, occupied=workspace.occupied, resolution_m=resolution_m, origin_m=workspace.origin_m
        )
    return workspace


# ---------------------------------------------------------------------------------------------
# Built-in maps. Drawn in cell units on a grid whose row 0 is the bottom.


class _Canvas:
    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self.occupied = np.zeros((height, width), dtype=np.bool_)
        cols = np.arange(width) + 0.5
        rows = np.arange(height) + 0.5
        self.x, self.y = np.meshgrid(cols, rows)

    def walls(self, thickness: int = 1) -> None:
        t = thickness
        self.occupied[:t, :] = self.occupied[-t:, :] = True
        self.occupied[:, :t] = self.occupied[:, -t:] = True

    def rect(self, x0: float, y0: float, x1: float, y1: float) -> None:
        self.occupied |= (self.x >= x0) & (self.x < x1) & (self.y >= y0) & (self.y < y1)

    def disc(self, cx: float, cy: float, r: float) -> None:
        self.occupied |= (self.x - cx) ** 2 + (self.y - cy) ** 2 <= r * r

    def polygon(self, vertices: list[tuple[float, float]]) -> None:
        """A convex polygon, vertices counter-clockwise."""
        inside = np.ones_like(self.occupied)
        for (ax, ay), (bx, by) in zip(vertices, vertices[1:] + vertices[:1], strict=True):
            inside &= (bx - ax) * (self.y - ay) - (by - ay) * (self.x - ax) >= 0
        self.occupied |= inside

    def workspace(self, name: str, resolution_m: float) -> Workspace:
        return Workspace(name=name, occupied=self.occupied.copy(), resolution_m=resolution_m)


def hall() -> Workspace:
    """The default: a 96 × 64-cell hall (0.5 m cells, 48 m × 32 m) with a rectangle, a disc, a
    triangle, an L-shaped block and a thin partition: the kind of room of the paper's Figure 3."""
    c = _Canvas(96, 64)
    c.walls()
    c.rect(14, 12, 26, 22)  # rectangle, lower left
    c.disc(48, 46, 7)  # disc, upper middle
    c.polygon([(64, 10), (82, 10), (73, 26)])  # triangle, lower right
    c.rect(12, 40, 30, 44)  # L-shape, upper left: horizontal bar
    c.rect(12, 44, 16, 54)  # ... and its vertical bar
    c.rect(40, 8, 42, 28)  # thin partition in the middle
    c.rect(76, 38, 84, 54)  # pillar, upper right
    return c.workspace("hall", 0.5)


def rooms() -> Workspace:
    """Four rooms joined by doors around a central corridor: 80 × 60 cells of 0.5 m."""
    c = _Canvas(80, 60)
    c.walls()
    c.rect(0, 28, 80, 32)  # corridor walls: a horizontal band with doors
    c.rect(38, 0, 42, 60)  # vertical wall
    for x0, x1 in ((10, 18), (56, 64)):
        c.occupied[28:32, x0:x1] = False  # doors between the upper and lower rooms
    c.occupied[8:16, 38:42] = False  # door between the lower rooms
    c.occupied[44:52, 38:42] = False  # door between the upper rooms
    c.disc(20, 46, 5)
    c.rect(56, 8, 66, 14)
    return c.workspace("rooms", 0.5)


def warehouse() -> Workspace:
    """Rows of storage racks with aisles and a cross aisle: 100 × 60 cells of 0.5 m."""
    c = _Canvas(100, 60)
    c.walls()
    for x0 in range(12, 88, 12):
        c.rect(x0, 8, x0 + 4, 26)
        c.rect(x0, 34, x0 + 4, 52)
    return c.workspace("warehouse", 0.5)


BUILTIN_MAPS: dict[str, Callable[[], Workspace]] = {"hall": hall, "rooms": rooms, "warehouse": warehouse}


def builtin_names() -> list[str]:
    return sorted(BUILTIN_MAPS)
