"""Workspaces: boolean occupancy grids in a metric world frame (DESIGN §3.1).

Frame: the origin is the lower-left corner of the map, x to the right, y up, metres. The grid is
stored as `occupied[row, col]` with **row 0 at the bottom** (y = 0), so cell (col, row) covers
[col·res, (col+1)·res) × [row·res, (row+1)·res) and its centre is ((col+½)·res, (row+½)·res).
Image and MovingAI files are written top row first; the loaders flip them.

Sources:
- PNG/BMP (any image Pillow reads): dark (< 50 % grey) is obstacle; give `resolution_m`.
- ROS map_server PGM + YAML: the YAML's `image`, `resolution`, `negate`, `occupied_thresh`,
  `free_thresh`; cells between the thresholds (unknown) count as obstacles for the ground truth.
  The YAML `origin` is not used: corridor's frame always starts at the lower-left corner.
- MovingAI `.map` (`type`, `height`, `width`, `map`; `.`, `G`, `S` passable; `@`, `O`, `T`, `W`
  blocked): 1 cell = 1 m unless `resolution_m` is given.
- Built-in named maps (`builtin_names()`), the default `hall`: a hall with obstacles of different
  shapes, in the spirit of the paper's case study (Figures 3-4).

The ground truth is for simulated agents and validation only, never for the host's mapping.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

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
# Loading


def load_workspace(spec: str | Path, *, resolution_m: float | None = None) -> Workspace:
    """A built-in name, or a path to a PNG/BMP, PGM+YAML (give the .yaml) or MovingAI .map file.

    Error handling: raises WorkspaceError naming the file and the problem (missing file, unknown
    format, malformed header, no free cell); never returns a partial map.
    """
    text = str(spec)
    if text in BUILTIN_MAPS:
        workspace = BUILTIN_MAPS[text]()
        if resolution_m is not None:
            workspace = Workspace(name=workspace.name, occupied=workspace.occupied, resolution_m=resolution_m)
        return workspace
    path = Path(text)
    if not path.exists():
        names = ", ".join(sorted(BUILTIN_MAPS))
        raise WorkspaceError(f"map {text!r} does not exist (not a file, and not a built-in map: {names})")
    if not path.is_file():
        raise WorkspaceError(f"map {text!r} is not a file")
    suffix = path.suffix.lower()
    if suffix == ".map":
        return load_movingai(path, resolution_m=resolution_m)
    if suffix in {".yaml", ".yml"}:
        return load_ros_map(path, resolution_m=resolution_m)
    if suffix in IMAGE_SUFFIXES or suffix == ".pgm":
        return load_image(path, resolution_m=1.0 if resolution_m is None else resolution_m)
    raise WorkspaceError(f"map {text!r}: unknown format {suffix!r} (use .png/.bmp, .yaml + .pgm, or .map)")


def read_movingai_grid(path: str | Path) -> BoolGrid:
    """The blocked cells of a MovingAI `.map`, **as in the file**: row 0 is the top row (y = row in
    `.scen` files), column = x. True = blocked.

    Error handling: raises WorkspaceError on a missing file or a malformed header/body.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="ascii", errors="strict").splitlines()
    except FileNotFoundError:
        raise WorkspaceError(f"map {str(path)!r} does not exist") from None
    except UnicodeDecodeError as error:
        raise WorkspaceError(f"map {str(path)!r}: not an ASCII MovingAI map ({error.reason})") from None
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
        raise WorkspaceError(f"map {str(path)!r}: missing MovingAI header (type/height/width/map)")
    try:
        height, width = int(header["height"]), int(header["width"])
    except ValueError:
        raise WorkspaceError(f"map {str(path)!r}: height/width are not integers") from None
    body = [line.rstrip("\r\n") for line in lines[body_start : body_start + height]]
    if len(body) != height or any(len(row) < width for row in body):
        raise WorkspaceError(f"map {str(path)!r}: expected {height} rows of {width} cells")
    chars = np.array([list(row[:width]) for row in body])
    passable = np.isin(chars, list(MOVINGAI_PASSABLE))
    return ~passable


def load_movingai(path: str | Path, *, resolution_m: float | None = None) -> Workspace:
    blocked_top_first = read_movingai_grid(path)
    return Workspace(
        name=Path(path).stem,
        occupied=np.ascontiguousarray(blocked_top_first[::-1]),
        resolution_m=1.0 if resolution_m is None else resolution_m,
    )


def _read_grey(path: Path, *, label: str) -> NDArray[np.float64]:
    """Grey levels in [0, 1] of an image file. Raises WorkspaceError starting with `label`."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("L"), dtype=np.float64) / 255.0
    except FileNotFoundError:
        raise WorkspaceError(f"{label} does not exist") from None
    except (UnidentifiedImageError, OSError) as error:
        raise WorkspaceError(f"{label}: not a readable image ({error})") from None


def load_image(path: str | Path, *, resolution_m: float, threshold: float = 0.5, negate: bool = False) -> Workspace:
    """Dark pixels (grey level below `threshold`, 0..1) are obstacles."""
    path = Path(path)
    grey = _read_grey(path, label=f"map {str(path)!r}")
    occupancy = grey if negate else 1.0 - grey
    occupied = occupancy > threshold
    return Workspace(name=path.stem, occupied=np.ascontiguousarray(occupied[::-1]), resolution_m=resolution_m)


def load_ros_map(yaml_path: str | Path, *, resolution_m: float | None = None) -> Workspace:
    """ROS map_server map: YAML metadata + PGM (or PNG) image."""
    import yaml

    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text())
    except yaml.YAMLError as error:
        raise WorkspaceError(f"map {str(yaml_path)!r}: invalid YAML ({error})") from None
    if not isinstance(meta, dict) or "image" not in meta or "resolution" not in meta:
        raise WorkspaceError(f"map {str(yaml_path)!r}: a map_server YAML needs 'image' and 'resolution'")
    try:
        resolution = float(meta["resolution"]) if resolution_m is None else resolution_m
        occupied_thresh = float(meta.get("occupied_thresh", 0.65))
        free_thresh = float(meta.get("free_thresh", 0.196))
        negate = bool(int(meta.get("negate", 0)))
    except (TypeError, ValueError):
        raise WorkspaceError(f"map {str(yaml_path)!r}: resolution/thresholds/negate must be numbers") from None
    image_path = Path(str(meta["image"]))
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    grey = _read_grey(image_path, label=f"map {str(yaml_path)!r}: image {str(image_path)!r}")
    occupancy = grey if negate else 1.0 - grey
    free = occupancy < free_thresh
    # occupied (> occupied_thresh) and unknown (between the thresholds) are both not free.
    del occupied_thresh
    return Workspace(name=yaml_path.stem, occupied=np.ascontiguousarray(~free[::-1]), resolution_m=resolution)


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
