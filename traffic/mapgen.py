"""Seeded generators of map families, for tests and benchmarks that must generalise beyond the
shipped examples (same seed, same map; every generator keeps its free space connected):

- `floor_plan`: an office floor: rooms on both sides of a central corridor, doors of 2-4 cells
  to the corridor and between neighbouring rooms, furniture blocks inside the rooms.
- `aisle_warehouse`: shelf blocks separated by aisles one cell wide (MovingAI
  warehouse-10-20-10-2-1 style), with open strips at both ends.
- `cave`: a cellular-automaton cave (random fill, smoothing), its largest open component kept.
- `random_grid`: uniformly random blocked cells at a given density (random-32-32-10 style), its
  largest open component kept.

Grids are `blocked[row, col]` with **row 0 on top** (as in MovingAI files and `traffic.grid`);
`as_workspace` turns one into a Workspace (row 0 at the bottom) at a resolution.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from corridor.traffic.world import Workspace, workspace_from_top_first

BoolGrid = NDArray[np.bool_]


def largest_component_only(blocked: BoolGrid) -> BoolGrid:
    """Blocks every free cell outside the largest 4-connected free component."""
    labels, count = ndimage.label(~blocked)
    if count <= 1:
        return blocked.copy()
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return np.asarray(labels != int(np.argmax(sizes)), dtype=np.bool_)


def floor_plan(
    *,
    seed: int,
    width_cells: int = 160,
    height_cells: int = 120,
    corridor_cells: int = 6,
    room_cells: int = 20,
    door_cells: tuple[int, int] = (2, 4),
    furniture_per_room: int = 3,
) -> BoolGrid:
    """An office floor (see the module docstring). Walls are one cell thick; furniture keeps two
    cells from every wall, so a room never splits."""
    rng = np.random.default_rng(seed)
    blocked = np.zeros((height_cells, width_cells), dtype=np.bool_)
    blocked[0, :] = blocked[-1, :] = blocked[:, 0] = blocked[:, -1] = True
    mid = height_cells // 2
    c0, c1 = mid - corridor_cells // 2, mid - corridor_cells // 2 + corridor_cells  # corridor rows [c0, c1)
    blocked[c0 - 1, :] = blocked[c1, :] = True  # corridor walls
    bands = [(1, c0 - 1), (c1 + 1, height_cells - 1)]  # room rows [r0, r1) above and below
    xs = list(range(1, width_cells - 1, room_cells + 1))
    for r0, r1 in bands:
        facing_corridor = c0 - 1 if r1 == c0 - 1 else c1
        for k, x0 in enumerate(xs):
            x1 = min(x0 + room_cells, width_cells - 1)
            if x1 - x0 < 6:
                blocked[r0:r1, x0:x1] = True
                continue
            if x1 < width_cells - 1:
                blocked[r0:r1, x1] = True  # wall to the next room
            door = int(rng.integers(door_cells[0], door_cells[1] + 1))
            d0 = int(rng.integers(x0 + 1, max(x0 + 2, x1 - door - 1)))
            blocked[facing_corridor, d0 : d0 + door] = False  # door to the corridor
            if x1 < width_cells - 1 and k + 1 < len(xs) and rng.random() < 0.6:
                door = int(rng.integers(door_cells[0], door_cells[1] + 1))
                e0 = int(rng.integers(r0 + 1, max(r0 + 2, r1 - door - 1)))
                blocked[e0 : e0 + door, x1] = False  # door to the neighbouring room
            for _ in range(furniture_per_room):
                w = int(rng.integers(2, max(3, (x1 - x0) // 3)))
                h = int(rng.integers(2, max(3, (r1 - r0) // 3)))
                fx = int(rng.integers(x0 + 2, max(x0 + 3, x1 - w - 2)))
                fy = int(rng.integers(r0 + 2, max(r0 + 3, r1 - h - 2)))
                blocked[fy : fy + h, fx : fx + w] = True
    return largest_component_only(blocked)


def aisle_warehouse(
    *,
    seed: int,
    shelf_columns: int = 10,
    shelf_rows: int = 20,
    shelf_length: int = 10,
    shelf_depth: int = 2,
    aisle_cells: int = 1,
    margin_cells: int = 6,
) -> BoolGrid:
    """Shelf blocks `shelf_length` × `shelf_depth` separated by aisles `aisle_cells` wide, open
    strips `margin_cells` wide left and right; `seed` removes a few shelf cells (cross passages) so
    two seeds give two sites."""
    rng = np.random.default_rng(seed)
    width = 2 * margin_cells + shelf_columns * shelf_length + (shelf_columns - 1) * aisle_cells
    height = shelf_rows * shelf_depth + (shelf_rows + 1) * aisle_cells
    blocked = np.zeros((height + 2, width + 2), dtype=np.bool_)
    blocked[0, :] = blocked[-1, :] = blocked[:, 0] = blocked[:, -1] = True
    for row in range(shelf_rows):
        y0 = 1 + aisle_cells + row * (shelf_depth + aisle_cells)
        for column in range(shelf_columns):
            x0 = 1 + margin_cells + column * (shelf_length + aisle_cells)
            blocked[y0 : y0 + shelf_depth, x0 : x0 + shelf_length] = True
            if rng.random() < 0.1:  # a cross passage through this block
                gap = int(rng.integers(x0 + 1, x0 + shelf_length - 1))
                blocked[y0 : y0 + shelf_depth, gap] = False
    return largest_component_only(blocked)


def movingai_warehouse(
    *, shelf_columns: int = 10, shelf_rows: int = 20, shelf_length: int = 10, shelf_depth: int = 2, open_cells: int = 25
) -> BoolGrid:
    """MovingAI's warehouse-10-20-10-2-1 with its defaults (161 × 63, row 0 on top, True =
    blocked), cell for cell as the benchmark's .map file: a wall round it, open strips 25 cells wide
    left and right, 10 × 20 shelf blocks of 10 × 2 cells with aisles one cell wide between them."""
    width = 2 * (open_cells + 1) + shelf_columns * (shelf_length + 1) - 1
    height = 3 + 3 * shelf_rows
    blocked = np.zeros((height, width), dtype=np.bool_)
    blocked[0, :] = blocked[-1, :] = blocked[:, 0] = blocked[:, -1] = True
    for row in range(shelf_rows):
        for col in range(shelf_columns):
            y0, x0 = 2 + 3 * row, open_cells + 1 + (shelf_length + 1) * col
            blocked[y0 : y0 + shelf_depth, x0 : x0 + shelf_length] = True
    return blocked


def cave(
    *, seed: int, width_cells: int = 96, height_cells: int = 64, fill: float = 0.45, smoothing: int = 5
) -> BoolGrid:
    """A cellular-automaton cave: random fill, then `smoothing` rounds of the 4-5 rule."""
    rng = np.random.default_rng(seed)
    blocked = rng.random((height_cells, width_cells)) < fill
    kernel = np.ones((3, 3), dtype=np.int32)
    for _ in range(smoothing):
        padded = np.pad(blocked, 1, constant_values=True).astype(np.int32)
        neighbours = ndimage.convolve(padded, kernel, mode="constant")[1:-1, 1:-1] - blocked
        blocked = np.where(blocked, neighbours >= 4, neighbours >= 5)
    blocked[0, :] = blocked[-1, :] = blocked[:, 0] = blocked[:, -1] = True
    return largest_component_only(np.asarray(blocked, dtype=np.bool_))


def random_grid(*, seed: int, width_cells: int = 32, height_cells: int = 32, density: float = 0.1) -> BoolGrid:
    """Uniformly random blocked cells at `density` (no outer wall, as in MovingAI random maps)."""
    rng = np.random.default_rng(seed)
    return largest_component_only(rng.random((height_cells, width_cells)) < density)


FAMILIES: dict[str, Callable[..., BoolGrid]] = {
    "floor_plan": floor_plan,
    "aisle_warehouse": aisle_warehouse,
    "cave": cave,
    "random_grid": random_grid,
}


def generate(family: str, *, seed: int, **options: Any) -> BoolGrid:
    """The map of `family` for `seed` (see FAMILIES); raises KeyError naming the families."""
    if family not in FAMILIES:
        raise KeyError(f"unknown map family {family!r} (one of {', '.join(sorted(FAMILIES))})")
    return FAMILIES[family](seed=seed, **options)


def as_workspace(blocked_top_first: BoolGrid, *, name: str, resolution_m: float = 1.0) -> Workspace:
    """A Workspace (row 0 at the bottom) of a generated grid."""
    return workspace_from_top_first(name, blocked_top_first, resolution_m=resolution_m)


def to_movingai(blocked_top_first: BoolGrid) -> str:
    """The grid as MovingAI `.map` text (`@` blocked, `.` free)."""
    height, width = blocked_top_first.shape
    rows = ["".join("@" if cell else "." for cell in row) for row in blocked_top_first]
    return f"type octile\nheight {height}\nwidth {width}\nmap\n" + "\n".join(rows) + "\n"
