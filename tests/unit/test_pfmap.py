"""PF map: eqs 3, 4, 5, 6, 9-10 and 18 against numbers computed by hand.

The hand cases use a 4-sensor ring (east, north, west, south at heading 0) on 1 m cells, so that
T0 cos β_i is just the offset's x or y component.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from corridor.maps import load_workspace
from corridor.traffic.pfmap import PFMap, PFParams, PFSnapshot, evaluate_map, project_free, true_pf
from corridor.traffic.sonar import SonarConfig, simulate_scans
from corridor.traffic.world import Workspace

E = math.exp
RING4 = SonarConfig(n_sensors=4, max_range_m=30.0, beam_half_angle_rad=math.pi / 4)


def pf_map(*, eta: float = 1 / 600, association: str = "first-order", size: int = 24) -> PFMap:
    return PFMap(
        width_cells=size,
        height_cells=size,
        resolution_m=1.0,
        sonar=RING4,
        params=PFParams(eta=eta, association=association),
    )


def fold_one(pf: PFMap, x_m: float, y_m: float, ranges: list[float], heading_rad: float = 0.0) -> None:
    pf.fold(np.array([[x_m, y_m]]), np.array([heading_rad]), np.array([ranges]))


def test_eq3_eq6_single_scan() -> None:
    pf = pf_map()
    fold_one(pf, 10.5, 10.5, [3.0, 2.0, 5.0, 4.0])  # E, N, W, S
    snap = pf.snapshot()
    # Cell (11, 10), offset (1, 0): D̂ = [3−1, 2−0, 5+1, 4−0] (eq 3); û = Σ exp(−D̂) (eq 6).
    assert snap.u[10, 11] == pytest.approx(E(-2) + E(-2) + E(-6) + E(-4), rel=1e-6)
    # Cell (10, 12), offset (0, 2): D̂ = [3, 0, 5, 6].
    assert snap.u[12, 10] == pytest.approx(E(-3) + 1.0 + E(-5) + E(-6), rel=1e-6)
    # Cell (11, 11), offset (1, 1), T0 = √2, cos β = 1/√2 on E and N: D̂ = [2, 1, 6, 5].
    assert snap.u[11, 11] == pytest.approx(E(-2) + E(-1) + E(-6) + E(-5), rel=1e-6)
    # Heading π/2 rotates the ring: the same readings now mean N, W, S, E.
    rotated = pf_map()
    fold_one(rotated, 10.5, 10.5, [2.0, 5.0, 4.0, 3.0], heading_rad=math.pi / 2)
    assert np.allclose(rotated.snapshot().u, snap.u, equal_nan=True)


def test_condition_5_discards_and_counts_obstacle_evidence() -> None:
    pf = pf_map()
    fold_one(pf, 10.5, 10.5, [3.0, 2.0, 5.0, 4.0])
    snap = pf.snapshot()
    assert snap.estimated[10, 13]  # offset (3, 0): D̂_E = 0 satisfies (5)
    assert not snap.estimated[10, 14]  # offset (4, 0): D̂_E = −1 fails (5)
    assert np.isnan(snap.u[10, 14])
    assert snap.associated[10, 14] and snap.obstacle_evidence[10, 14] == pytest.approx(1.0)
    assert not snap.associated[19, 10]  # offset (0, 9) is beyond the association radius 8
    assert snap.visited[10, 10] and snap.visited.sum() == 1
    assert snap.n_scans == 1


def test_only_a_shadow_is_obstacle_evidence() -> None:
    narrow = SonarConfig(n_sensors=4, max_range_m=30.0, beam_half_angle_rad=math.pi / 8)
    pf = PFMap(width_cells=24, height_cells=24, resolution_m=1.0, sonar=narrow, params=PFParams())
    fold_one(pf, 10.5, 10.5, [3.0, 2.0, 5.0, 4.0])
    snap = pf.snapshot()
    # Offset (1, 3): D̂_N = 2 − 3 < 0, bearing 71.6° lies in the north cone (±22.5°) beyond its
    # echo at 2: the shadow of the sensed obstacle.
    assert not snap.estimated[13, 11] and snap.obstacle_evidence[13, 11] == pytest.approx(1.0)
    # Offset (2, 3): also D̂_N < 0, but bearing 56.3° lies outside every cone: discarded, no
    # evidence, still non-visited.
    assert not snap.estimated[13, 12] and not snap.associated[13, 12]
    assert snap.obstacle_evidence[13, 12] == 0.0


def test_eq4_eq9_eq10_weighted_fusion_and_self_measurement() -> None:
    eta = 0.1
    pf = pf_map(eta=eta)
    fold_one(pf, 10.5, 10.5, [3.0, 2.0, 5.0, 4.0])
    fold_one(pf, 13.5, 10.5, [1.0, 3.0, 8.0, 4.0])
    snap = pf.snapshot()
    # Cell (11, 10): T0 = 1 from the first scan, 2 from the second (eq 4: w = exp(−η T0²)).
    u1 = E(-2) + E(-2) + E(-6) + E(-4)
    u2 = E(-3) + E(-3) + E(-6) + E(-4)  # offset (−2, 0): D̂ = [1+2, 3, 8−2, 4]
    w1, w2 = E(-eta * 1), E(-eta * 4)
    assert snap.u[10, 11] == pytest.approx((w1 * u1 + w2 * u2) / (w1 + w2), rel=1e-6)  # eqs 9-10
    # Cell (10, 10) holds the first scan's own position: that measurement wins (eq 9).
    assert snap.u[10, 10] == pytest.approx(E(-3) + E(-2) + E(-5) + E(-4), rel=1e-6)
    # Cell (14, 10): behind the first scan's east echo (weight e^{−1.6}), accepted by the second
    # (offset (1, 0), D̂_E = 0, weight e^{−0.1}).
    wb, wa = E(-eta * 16), E(-eta * 1)
    assert snap.obstacle_evidence[10, 14] == pytest.approx(wb / (wb + wa), rel=1e-6)
    assert snap.u[10, 14] == pytest.approx(1.0 + E(-3) + E(-9) + E(-4), rel=1e-6)  # D̂ = [0, 3, 9, 4]


def test_exact_association_recasts_the_hit_points() -> None:
    pf = pf_map(association="exact")
    fold_one(pf, 10.5, 10.5, [2.0, 2.0, 2.0, 2.0])  # the sensed polygon: a diamond of radius 2
    snap = pf.snapshot()
    # From offset (1, 0): east hits the vertex (2, 0) at 1; north and south hit the edges x ± y = 2
    # at 1; west reaches (−2, 0) at 3.
    assert snap.u[10, 11] == pytest.approx(3 * E(-1) + E(-3), rel=1e-6)
    # Offset (2, 1) is outside the diamond: behind the sensed boundary.
    assert not snap.estimated[11, 12] and snap.obstacle_evidence[11, 12] == pytest.approx(1.0)
    first = pf_map()
    fold_one(first, 10.5, 10.5, [2.0, 2.0, 2.0, 2.0])
    assert first.snapshot().estimated[11, 12]  # eq (3)'s half-planes accept it (D̂ = [0, 1, 4, 3])


def test_no_echo_reading_adds_no_potential() -> None:
    pf = pf_map()
    fold_one(pf, 10.5, 10.5, [30.0, 30.0, 30.0, 2.0])  # only the south sensor has an echo
    snap = pf.snapshot()
    assert snap.u[10, 15] == pytest.approx(E(-2), rel=1e-6)  # offset (5, 0): only D̂_S = 2 counts
    assert snap.estimated[10, 18]  # offset (8, 0): no half-plane from a no-echo reading


def test_batch_equals_one_by_one_and_fast_path_equals_general() -> None:
    ws = load_workspace("hall")
    sonar = SonarConfig()
    rng = np.random.default_rng(5)
    rows, cols = np.nonzero(ws.free)
    pick = rng.integers(rows.size, size=40)
    positions = np.column_stack([(cols[pick] + rng.random(40)) * 0.5, (rows[pick] + rng.random(40)) * 0.5])
    headings = rng.integers(16, size=40) * (2 * math.pi / 16)
    ranges = simulate_scans(ws, positions_m=positions, headings_rad=headings, config=sonar, rng=rng)

    def fresh() -> PFMap:
        return PFMap(width_cells=96, height_cells=64, resolution_m=0.5, sonar=sonar, params=PFParams())

    batch, single, general = fresh(), fresh(), fresh()
    batch.fold(positions, headings, ranges)
    for i in range(40):
        single.fold(positions[i : i + 1], headings[i : i + 1], ranges[i : i + 1])
    general._lattice_shift = lambda _headings: None  # type: ignore[method-assign]
    general.fold(positions, headings, ranges)
    a, b, c = batch.snapshot(), single.snapshot(), general.snapshot()
    for other in (b, c):
        assert np.array_equal(a.estimated, other.estimated)
        assert np.allclose(a.u, other.u, equal_nan=True, rtol=1e-5)
        assert np.allclose(a.obstacle_evidence, other.obstacle_evidence, atol=1e-6)
    assert a.n_scans == b.n_scans == 40


def test_fold_rejects_bad_input_and_leaves_the_map_unchanged() -> None:
    pf = pf_map()
    with pytest.raises(ValueError, match="ranges"):
        pf.fold(np.zeros((1, 2)), np.zeros(1), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="finite"):
        pf.fold(np.array([[1.0, math.nan]]), np.zeros(1), np.ones((1, 4)))
    snap = pf.snapshot()
    assert snap.n_scans == 0 and not snap.associated.any()
    with pytest.raises(ValueError):
        snap.u[0, 0] = 1.0  # snapshots are read-only


def strip() -> Workspace:
    occupied = np.ones((3, 5), dtype=np.bool_)
    occupied[1, 1:4] = False  # free cells (1,1), (1,2), (1,3): a corridor 3 m × 1 m
    return Workspace(name="strip", occupied=occupied, resolution_m=1.0)


def snapshot_of(u: np.ndarray, estimated: np.ndarray) -> PFSnapshot:
    return PFSnapshot(
        u=np.where(estimated, u, np.nan).astype(np.float32),
        estimated=estimated,
        obstacle_evidence=np.zeros(u.shape, dtype=np.float32),
        associated=estimated.copy(),
        visited=np.zeros(u.shape, dtype=np.bool_),
        n_scans=1,
        resolution_m=1.0,
    )


def test_true_pf_by_hand() -> None:
    ws = strip()
    truth = true_pf(ws, RING4, PFParams())
    # Centre cell (2.5, 1.5): walls 1.5 east and west, 0.5 north and south.
    assert truth[1, 2] == pytest.approx(2 * E(-1.5) + 2 * E(-0.5))
    # End cell (1.5, 1.5): 2.5 east, 0.5 the three other ways.
    assert truth[1, 1] == pytest.approx(E(-2.5) + 3 * E(-0.5))
    assert truth[1, 3] == pytest.approx(truth[1, 1])
    assert np.isnan(truth[0, 0])  # not free: no truth


def test_eq18_coverage_and_iou_by_hand() -> None:
    ws = strip()
    params = PFParams(free_threshold=6.0)
    truth = true_pf(ws, RING4, params)
    u = np.nan_to_num(truth) + np.array([[0, 0, 0, 0, 0], [0, 0.3, -0.4, 0.0, 0], [0, 0, 0, 0, 0]])
    all_free = ws.free.copy()
    metrics = evaluate_map(snapshot_of(u, all_free), ws, RING4, params)
    assert metrics.pf_rms_error == pytest.approx(math.sqrt((0.3**2 + 0.4**2 + 0.0) / 3), rel=1e-5)
    assert metrics.coverage == pytest.approx(1.0)
    assert metrics.free_space_iou == pytest.approx(1.0)
    # Two of the three free cells estimated, plus a wall cell wrongly estimated free (u = 0.5).
    estimated = ws.free.copy()
    estimated[1, 3] = False
    estimated[0, 2] = True
    u[0, 2] = 0.5
    metrics = evaluate_map(snapshot_of(u, estimated), ws, RING4, params)
    assert metrics.coverage == pytest.approx(2 / 3)
    assert metrics.pf_rms_error == pytest.approx(math.sqrt((0.3**2 + 0.4**2) / 2), rel=1e-5)
    assert metrics.free_space_iou == pytest.approx(2 / 4)  # {2 right} / {3 free ∪ 1 wrong}


def test_projection_threshold_and_unknown_never_free() -> None:
    ws = strip()
    u = np.full((3, 5), 1.0)
    u[1, 2] = 7.0  # above the threshold: obstacle
    estimated = ws.free.copy()
    estimated[1, 3] = False
    snap = snapshot_of(u, estimated)
    projected = project_free(snap, threshold=6.0)
    assert projected[1, 1] == 1
    assert projected[1, 2] == -1
    assert projected[1, 3] == 0  # never associated: unknown, not free
    assert (projected[~snap.associated] == 0).all()
