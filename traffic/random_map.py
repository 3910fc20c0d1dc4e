"""Seeded random workspaces with obstacles of various shapes, for planning tests and benchmarks.

A walled rectangle of `width_cells` × `height_cells` holding `obstacle_count` obstacles, each a
rectangle, a disc, a diamond or a convex triangle, sized between `min_size_cells` and
`max_size_cells` (half-extent) and placed uniformly. Same seed, same map. Obstacles may overlap
(giving L- and T-like shapes) and may cut the free space into several components.
"""

from __future__ import annotations

import numpy as np

from corridor.traffic.world import Workspace


def random_workspace(
    *,
    width_cells: int = 200,
    height_cells: int = 200,
    resolution_m: float = 0.1,
    obstacle_count: int = 20,
    min_size_cells: float = 4.0,
    max_size_cells: float = 20.0,
    seed: int = 0,
) -> Workspace:
    """A seeded random map (see the module docstring)."""
    rng = np.random.default_rng(seed)
    occupied = np.zeros((height_cells, width_cells), dtype=np.bool_)
    occupied[0, :] = occupied[-1, :] = occupied[:, 0] = occupied[:, -1] = True
    for _ in range(obstacle_count):
        size = float(rng.uniform(min_size_cells, max_size_cells))
        cx = float(rng.uniform(0, width_cells))
        cy = float(rng.uniform(0, height_cells))
        kind = int(rng.integers(4))
        extent = int(np.ceil(size * 1.5)) + 1
        r0, r1 = max(int(cy) - extent, 0), min(int(cy) + extent + 1, height_cells)
        c0, c1 = max(int(cx) - extent, 0), min(int(cx) + extent + 1, width_cells)
        if r0 >= r1 or c0 >= c1:
            continue
        rows, cols = np.mgrid[r0:r1, c0:c1]
        x = cols + 0.5 - cx
        y = rows + 0.5 - cy
        if kind == 0:
            aspect = float(rng.uniform(0.25, 1.0))
            shape = (np.abs(x) < size) & (np.abs(y) < size * aspect)
            if rng.random() < 0.5:
                shape = (np.abs(y) < size) & (np.abs(x) < size * aspect)
        elif kind == 1:
            shape = x * x + y * y < size * size
        elif kind == 2:
            shape = np.abs(x) + np.abs(y) < size
        else:
            angles = float(rng.uniform(0, 2 * np.pi)) + np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.3, 0.3, 3)
            vx, vy = size * np.cos(angles), size * np.sin(angles)
            shape = np.ones_like(x, dtype=np.bool_)
            for k in range(3):
                ax, ay, bx, by = vx[k], vy[k], vx[(k + 1) % 3], vy[(k + 1) % 3]
                shape &= (bx - ax) * (y - ay) - (by - ay) * (x - ax) >= 0
        occupied[r0:r1, c0:c1] |= shape
    return Workspace(
        name=f"random-{width_cells}x{height_cells}-seed{seed}", occupied=occupied, resolution_m=resolution_m
    )
