"""Table 1's parameters in metres, converted once at the map's resolution: the same floor plan
explores alike at a coarse and a fine grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from corridor.traffic.exploration import ExplorationConfig, PaperParameters, paper_config, run_exploration
from corridor.traffic.mapgen import as_workspace, floor_plan


def test_table_1_in_cells_at_half_a_metre() -> None:
    config = paper_config(0.5, n_agents=6, steps=40, seed=0)
    default = ExplorationConfig()
    assert config.d_m_cells == default.d_m_cells == 8.0
    assert config.pf.association_radius_cells == 8.0
    assert math.isclose(config.pf.eta, 1.0 / 600.0) and math.isclose(config.pf.lam, 1.0)


def test_conversion_scales_with_the_resolution() -> None:
    fine = paper_config(0.05, n_agents=1, steps=1, seed=0)
    assert fine.d_m_cells == pytest.approx(80.0) and fine.pf.association_radius_cells == pytest.approx(80.0)
    # η·T0² and λ·D are the same in metres at every resolution.
    assert fine.pf.eta * 80.0**2 == pytest.approx((1.0 / 600.0) * 8.0**2)
    assert fine.pf.lam * 80.0 == pytest.approx(1.0 * 8.0)
    with pytest.raises(ValueError):
        PaperParameters(d_m_m=0.0)
    with pytest.raises(ValueError):
        paper_config(0.0)


def test_a_fine_grid_explores_like_a_coarse_one() -> None:
    blocked = floor_plan(seed=2, width_cells=48, height_cells=36, room_cells=14)
    coverage = {}
    for factor in (1, 4):  # 0.5 m and 0.125 m per cell, the same geometry
        res = 0.5 / factor
        workspace = as_workspace(np.kron(blocked, np.ones((factor, factor), dtype=bool)), name="f", resolution_m=res)
        result = run_exploration(workspace, paper_config(res, n_agents=4, steps=15, seed=0))
        coverage[factor] = result.reports[-1].coverage
    assert coverage[1] > 0.3, coverage
    assert coverage[4] >= 0.75 * coverage[1], coverage  # measured 0.352 vs 0.355; in cells (8 at 0.125 m) 0.172
