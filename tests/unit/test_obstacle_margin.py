"""The obstacle-margin check against the true map, and the map-error model of the free space."""

from __future__ import annotations

import math

import numpy as np
import pytest

from corridor.traffic.map_error import MapErrorModel, map_quality, navigation_areas, surely_free
from corridor.traffic.navarea import AgentType
from corridor.traffic.obstacle_margin import distance_to_obstacles, obstacle_margins
from corridor.traffic.world import Workspace

RES = 0.5


def workspace() -> Workspace:
    occupied = np.zeros((20, 30), dtype=np.bool_)
    occupied[8:12, 10:14] = True  # block x in [5, 7), y in [4, 6)
    return Workspace(name="block", occupied=occupied, resolution_m=RES)


def test_distance_is_exact_to_squares_and_the_map_edge() -> None:
    ws = workspace()
    points = np.array([[8.0, 5.0], [7.0 + 0.3, 6.0 + 0.4], [6.0, 5.0], [2.0, 0.25], [-1.0, 3.0], [3.0, 5.0]])
    d = distance_to_obstacles(ws, points)
    assert d[0] == pytest.approx(1.0)  # face of the block at x = 7
    assert d[1] == pytest.approx(0.5)  # corner (7, 6): hypot(0.3, 0.4)
    assert d[2] == 0.0  # inside the block
    assert d[3] == pytest.approx(0.25)  # the map's bottom edge
    assert d[4] == 0.0  # outside the map
    assert d[5] == pytest.approx(2.0)  # face at x = 5


def test_margins_per_agent_and_type() -> None:
    ws = workspace()
    tracks = {
        "a": np.array([[8.0, 5.0], [9.0, 5.0]]),  # 1 m from the block
        "b": np.array([[7.2, 5.0], [10.0, 5.0]]),  # 0.2 m from it
    }
    report = obstacle_margins(ws, tracks, radius_of={"a": 0.3, "b": 0.3}, type_of={"a": "small", "b": "large"})
    assert report.per_type_m["small"] == pytest.approx(0.7)
    assert report.per_type_m["large"] == pytest.approx(-0.1)
    assert not report.ok
    assert [v.agent_id for v in report.violations()] == ["b"]
    assert report.violations()[0].location_m == pytest.approx((7.2, 5.0))
    assert obstacle_margins(ws, {}, radius_of={}).min_margin_m == math.inf
    with pytest.raises(KeyError, match="no radius"):
        obstacle_margins(ws, {"c": np.array([[1.0, 1.0]])}, radius_of={})


def test_views_count_scan_positions_with_the_eq4_weight() -> None:
    visited = np.zeros((40, 40), dtype=np.bool_)
    visited[20, 10] = True
    visited[20, 12] = True
    quality = map_quality(visited=visited, obstacle_evidence=np.zeros((40, 40)), eta=1 / 600, radius_cells=8)
    assert quality.views[20, 11] == pytest.approx(2 * math.exp(-1 / 600))
    assert quality.views[20, 19] == pytest.approx(math.exp(-49 / 600))  # 7 cells; 9 is beyond 8 + ½√2
    assert quality.views[20, 30] == 0.0  # beyond the radius of both


def test_poorly_known_cells_are_not_surely_free_and_the_shrink_is_split() -> None:
    grid = np.full((40, 60), 1, dtype=np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = -1
    visited = np.zeros(grid.shape, dtype=np.bool_)
    visited[20, 5:30:3] = True  # scans only in the left half
    evidence = np.zeros(grid.shape)
    evidence[10:14, 10:14] = 0.8  # a patch the scans disagree on
    quality = map_quality(visited=visited, obstacle_evidence=evidence, eta=1 / 600, radius_cells=8)
    model = MapErrorModel(min_views=1.5, disagreement_limit=0.5)
    sure = surely_free(grid, quality, model)
    assert (sure[10:14, 10:14] == 0).all()
    assert (sure[20, 50:59] == 0).all()  # seen from no scan position
    assert (sure[20, 10:20] == 1).all()
    kind = AgentType(name="t", radius_m=0.25, absolute_error_m=0.05, relative_error=0.02, corner_error_m=0.0)
    typed = navigation_areas(grid, resolution_m=RES, agent_types=[kind], quality=quality, model=model)
    report = typed.reports["t"]
    assert report.shrink_sensing_m2 > 0 and report.shrink_map_m2 > 0
    assert 0 < report.sensing_share < 1
    assert report.an_m2 == pytest.approx(typed.areas["t"].mask.sum() * RES * RES)
    assert not typed.areas["t"].mask[10:14, 10:14].any()
    # Without quality information the map is taken as it is: no map share.
    plain = navigation_areas(grid, resolution_m=RES, agent_types=[kind]).reports["t"]
    assert plain.shrink_map_m2 == 0 and plain.sensing_share == pytest.approx(1.0)
