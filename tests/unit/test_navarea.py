"""Area of navigation: error model, unknown cells, corner zones, components, bad input."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from corridor.maps import load_workspace
from corridor.traffic.mapgen import as_workspace, generate
from corridor.traffic.navarea import (
    AgentType,
    NavigationAreaError,
    accessibility,
    area_from_workspace,
    area_of_navigation,
)
from corridor.traffic.obstacle_margin import distance_to_obstacles
from corridor.traffic.random_map import random_workspace
from corridor.traffic.world import Workspace

RES = 0.1


def room(width_cells: int = 100, height_cells: int = 60) -> np.ndarray:
    """A walled room: free mask, one blocked cell of wall on each side."""
    free = np.ones((height_cells, width_cells), dtype=np.bool_)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    return free


PLAIN = AgentType(radius_m=0.4, absolute_error_m=0.1, relative_error=0.0, corner_error_m=0.0)


def test_wall_margin_is_radius_plus_error() -> None:
    an = area_of_navigation(room(), resolution_m=RES, agent_type=PLAIN)
    # Walls occupy [0, 0.1) m: a point 0.5 m + a cell from the wall's face is in, 0.45 m is not.
    assert an.contains(0.1 + 0.5 + RES, 3.0)
    assert not an.contains(0.1 + 0.45, 3.0)
    assert an.contains(5.0, 3.0)
    assert PLAIN.wall_margin_m == pytest.approx(0.5)


def test_relative_error_widens_the_margin() -> None:
    relative = AgentType(radius_m=0.4, absolute_error_m=0.1, relative_error=0.2, corner_error_m=0.0)
    assert relative.wall_margin_m == pytest.approx(0.5 / 0.8)
    plain = area_of_navigation(room(), resolution_m=RES, agent_type=PLAIN)
    wider = area_of_navigation(room(), resolution_m=RES, agent_type=relative)
    assert wider.area_m2 < plain.area_m2
    # 0.55 m from the wall: inside with 0 relative error, outside when the margin is 0.625 m.
    assert plain.contains(0.1 + 0.55 + RES / 2, 3.0)
    assert not wider.contains(0.1 + 0.55 + RES / 2, 3.0)


def test_clearance_is_distance_to_the_nearest_wall() -> None:
    an = area_of_navigation(room(), resolution_m=RES, agent_type=PLAIN)
    # Cell centre (2.05, 3.05): the left wall's face is at x = 0.1, so 1.95 m.
    assert an.clearance_m(2.05, 3.05) == pytest.approx(1.95, abs=1e-9)
    assert an.clearance_m(-1.0, 3.0) == 0.0


@pytest.mark.parametrize(("family", "seed"), [("cave", 1), ("floor_plan", 2), ("random_grid", 1)])
def test_clearance_is_exact_to_the_blocked_cells_squares(family: str, seed: int) -> None:
    # on 1 m cells, where the grid interpolated between cell centres read up to half a cell too much
    options = {"width_cells": 80, "height_cells": 60} if family == "floor_plan" else {}
    truth = as_workspace(generate(family, seed=seed, **options), name=family, resolution_m=1.0)
    an = area_of_navigation(truth.free, resolution_m=1.0, agent_type=AgentType(radius_m=0.25))
    points = np.random.default_rng(seed).random((20_000, 2)) * [truth.width_m + 2, truth.height_m + 2] - 1
    assert np.allclose(an.clearance_points(points), distance_to_obstacles(truth, points), atol=1e-9)


def test_clearance_and_margin_beside_a_wall_on_1m_cells() -> None:
    wall = np.zeros((4, 6), dtype=np.bool_)
    wall[:, 3] = True  # a wall x in [3, 4] across a 6 m × 4 m map of 1 m cells
    kind = AgentType(radius_m=0.25, absolute_error_m=0.1, relative_error=0.0, corner_error_m=0.0)
    an = area_of_navigation(~wall, resolution_m=1.0, agent_type=kind)
    points = np.array([[2.998, 1.2], [2.5, 1.5], [3.5, 1.5], [4.2, 2.0], [-1.0, 1.0], [2.5, 3.9]])
    assert an.clearance_points(points) == pytest.approx([0.002, 0.5, 0.0, 0.2, 0.0, 0.1])
    assert an.margin_points(points[1:2])[0] == pytest.approx(0.5 - 0.35)
    assert an.keeps_margin(np.array([[0.5, 0.5], [1.5, 3.5]]))  # 0.5 m from the map's edge at its ends
    assert not an.keeps_margin(np.array([[2.5, 0.5], [2.9, 3.5]]))  # 0.1 m from the wall at its end


def test_unknown_is_never_free() -> None:
    grid = np.where(room(), 1, -1).astype(np.int8)
    grid[:, 60:] = 0  # the right part is unknown
    an = area_of_navigation(grid, resolution_m=RES, agent_type=PLAIN)
    assert not an.free[:, 60:].any()
    assert not an.contains(6.5, 3.0)  # unknown cell
    assert not an.contains(5.8, 3.0)  # within the margin of the unknown region
    assert an.contains(5.0, 3.0)
    # The same map with the unknown part blocked gives the same AN.
    blocked = grid.copy()
    blocked[:, 60:] = -1
    same = area_of_navigation(blocked, resolution_m=RES, agent_type=PLAIN)
    assert np.array_equal(an.mask, same.mask)


def test_corner_error_zone() -> None:
    free = room(120, 120)
    free[50:70, 50:70] = False  # a square block: x, y in [5, 7) m
    cornered = AgentType(radius_m=0.4, absolute_error_m=0.1, relative_error=0.0, corner_error_m=0.4)
    plain = area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)
    zoned = area_of_navigation(free, resolution_m=RES, agent_type=cornered)
    # 0.65 m diagonally off the block's corner (7, 7): outside the 0.5 + 0.4 m corner zone ...
    corner_probe = (7.0 + 0.65 / math.sqrt(2), 7.0 + 0.65 / math.sqrt(2))
    assert plain.contains(*corner_probe)
    assert not zoned.contains(*corner_probe)
    # ... while 0.65 m off the middle of the block's face (1 m from both corners: the nearest range
    # hits 0.46 m from a corner, at the edge of the 0.5 m zone) is fine for both.
    assert plain.contains(7.65, 6.0)
    assert zoned.contains(7.65, 6.0)
    assert any(np.hypot(*(zoned.corners_m - [7.0, 7.0]).T) < 0.2)


def test_workspace_and_free_mask_agree() -> None:
    workspace = load_workspace("hall")
    from_workspace = area_from_workspace(workspace)
    from_mask = area_of_navigation(~workspace.occupied, resolution_m=workspace.resolution_m, agent_type=AgentType())
    assert np.array_equal(from_workspace.mask, from_mask.mask)
    assert from_workspace.area_m2 == pytest.approx(from_mask.area_m2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_mask_cell_centre_is_in_the_polygon(seed: int) -> None:
    workspace = random_workspace(width_cells=160, height_cells=120, obstacle_count=14, seed=seed)
    an = area_from_workspace(workspace)
    rows, cols = np.nonzero(an.mask)
    centres = np.stack([(cols + 0.5) * an.resolution_m, (rows + 0.5) * an.resolution_m], axis=1)
    assert an.contains_points(centres).all()
    # Components are the polygon's parts, largest first, together the whole AN.
    areas = [part.area for part in an.components]
    assert areas == sorted(areas, reverse=True)
    assert sum(areas) == pytest.approx(an.area_m2)


def test_accessibility_finds_the_narrow_gap() -> None:
    free = room(120, 60)
    free[:, 59:61] = False  # a wall across the middle ...
    free[28:36, 59:61] = True  # ... with a 0.8 m door: free, but narrower than 2 × 0.5 m
    an = area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)
    result = accessibility(an)
    assert not result.is_accessible
    assert len(result.components) == 2
    assert len(result.narrow_gaps) == 1
    gap = result.narrow_gaps[0]
    assert 5.8 < gap.location_m[0] < 6.2 and 2.8 < gap.location_m[1] < 3.6
    assert gap.width_m < gap.required_m
    # A 1.6 m door lets the agent through: one component, no narrow gap.
    free[24:40, 59:61] = True
    wide = accessibility(area_of_navigation(free, resolution_m=RES, agent_type=PLAIN))
    assert wide.is_accessible and not wide.narrow_gaps
    # Two separate rooms (no door): two components but no gap (free space does not continue).
    free[:, 59:61] = False
    walled = accessibility(area_of_navigation(free, resolution_m=RES, agent_type=PLAIN))
    assert len(walled.components) == 2 and not walled.narrow_gaps


def test_component_of() -> None:
    free = room(120, 60)
    free[:, 59:61] = False
    an = area_of_navigation(free, resolution_m=RES, agent_type=PLAIN)
    left, right = an.component_of(2.0, 3.0), an.component_of(10.0, 3.0)
    assert left is not None and right is not None and left != right
    assert an.component_of(6.0, 3.0) is None


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"radius_m": 0.0}, "radius_m"),
        ({"radius_m": -1.0}, "radius_m"),
        ({"absolute_error_m": math.nan}, "absolute_error_m"),
        ({"relative_error": 1.0}, "relative_error"),
        ({"corner_error_m": -0.1}, "corner_error_m"),
    ],
)
def test_bad_agent_type(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(NavigationAreaError, match=message):
        AgentType(**kwargs)


def test_bad_grids() -> None:
    with pytest.raises(NavigationAreaError, match="2-D"):
        area_of_navigation(np.ones((3, 3, 3), dtype=np.bool_), resolution_m=RES, agent_type=PLAIN)
    with pytest.raises(NavigationAreaError, match="only 1"):
        area_of_navigation(np.full((10, 10), 2, dtype=np.int8), resolution_m=RES, agent_type=PLAIN)
    with pytest.raises(NavigationAreaError, match="resolution"):
        area_of_navigation(room(), resolution_m=0.0, agent_type=PLAIN)
    with pytest.raises(NavigationAreaError, match="free enough"):
        area_of_navigation(room(8, 8), resolution_m=RES, agent_type=PLAIN)
    with pytest.raises(NavigationAreaError, match="bool"):
        floats: Any = np.ones((10, 10))
        area_of_navigation(floats, resolution_m=RES, agent_type=PLAIN)


def test_per_type_areas_differ() -> None:
    workspace = Workspace(name="room", occupied=~room(), resolution_m=RES)
    small = area_from_workspace(workspace, AgentType(name="small", radius_m=0.2))
    big = area_from_workspace(workspace, AgentType(name="big", radius_m=0.8))
    assert big.area_m2 < small.area_m2
    assert big.agent_type.name == "big"
