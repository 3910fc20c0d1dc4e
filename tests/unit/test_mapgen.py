"""traffic.mapgen: every family is seeded, connected and of the promised kind."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from corridor.traffic.mapgen import FAMILIES, aisle_warehouse, as_workspace, floor_plan, generate, to_movingai
from corridor.traffic.world import parse_movingai_grid


@pytest.mark.parametrize("family", sorted(FAMILIES))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seeded_and_connected(family: str, seed: int) -> None:
    grid = generate(family, seed=seed)
    assert np.array_equal(grid, generate(family, seed=seed))
    assert not np.array_equal(grid, generate(family, seed=seed + 10))
    _, components = ndimage.label(~grid)
    assert components == 1
    assert 0.2 < (~grid).mean() < 0.95
    assert np.array_equal(parse_movingai_grid(to_movingai(grid), label="x"), grid)
    assert as_workspace(grid, name=family).free.sum() == (~grid).sum()


def test_warehouse_aisles_are_one_cell_wide() -> None:
    grid = aisle_warehouse(seed=0, shelf_columns=4, shelf_rows=5)
    # a column through the shelf blocks alternates shelf (2 cells) and aisle (1 cell)
    column = grid[1:-1, 1 + 6 + 3]
    runs = np.diff(np.flatnonzero(np.diff(column.astype(int)) != 0))
    assert set(runs.tolist()) <= {1, 2}


def test_floor_plan_has_rooms_doors_and_a_corridor() -> None:
    grid = floor_plan(seed=3)
    mid = grid.shape[0] // 2
    assert not grid[mid, 1:-1].any()  # the corridor runs the whole width
    wall_above = grid[mid - 4]
    doors = np.flatnonzero(~wall_above[1:-1])
    assert 2 <= len(doors)
