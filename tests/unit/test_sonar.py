"""Sonar: ray casting against known geometry, the ring layout, the seeded error model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from corridor.traffic.sonar import SonarConfig, cast_rays, sensor_directions_rad, simulate_scan, simulate_scans
from corridor.traffic.world import Workspace


def box(width: int, height: int, resolution_m: float = 1.0) -> Workspace:
    occupied = np.zeros((height, width), dtype=np.bool_)
    occupied[0, :] = occupied[-1, :] = occupied[:, 0] = occupied[:, -1] = True
    return Workspace(name="box", occupied=occupied, resolution_m=resolution_m)


def test_sensor_directions_are_evenly_spaced_from_the_heading() -> None:
    directions = sensor_directions_rad(0.3, 16)
    assert directions.shape == (16,)
    assert directions[0] == pytest.approx(0.3)
    steps = np.diff(np.unwrap(directions))
    assert np.allclose(steps, 2 * math.pi / 16)
    assert np.all((directions >= -math.pi) & (directions < math.pi))


def test_wall_at_known_distance() -> None:
    occupied = np.zeros((20, 20), dtype=np.bool_)
    occupied[:, 15] = True  # a wall whose face is at x = 7.5 m (0.5 m cells)
    ws = Workspace(name="wall", occupied=occupied, resolution_m=0.5)
    d = cast_rays(ws, np.array([[2.25, 5.1]]), np.array([0.0]), 20.0)
    assert d[0] == pytest.approx(7.5 - 2.25)
    # Oblique: at 60°, the wall is 5.25 / cos 60° away along the ray (if no other obstacle first).
    d = cast_rays(ws, np.array([[2.25, 1.0]]), np.array([math.radians(30.0)]), 20.0)
    assert d[0] == pytest.approx(5.25 / math.cos(math.radians(30.0)))


def test_diagonal_into_a_corner() -> None:
    ws = box(20, 20)  # inner faces at x = 1, x = 19, y = 1, y = 19
    d = cast_rays(ws, np.array([[5.0, 5.0]]), np.array([math.pi / 4]), 50.0)
    assert d[0] == pytest.approx(14.0 * math.sqrt(2.0))
    d = cast_rays(ws, np.array([[5.0, 5.0]]), np.array([-3 * math.pi / 4]), 50.0)
    assert d[0] == pytest.approx(4.0 * math.sqrt(2.0))


def test_max_range_in_free_space_and_zero_inside_an_obstacle() -> None:
    ws = box(40, 40)
    d = cast_rays(ws, np.array([[20.0, 20.0], [0.5, 0.5]]), np.array([[0.0, 1.0], [0.0, 1.0]]), 3.0)
    assert d.shape == (2, 2)
    assert np.allclose(d[0], 3.0)
    assert np.allclose(d[1], 0.0)


def test_many_directions_match_single_casts() -> None:
    ws = box(30, 25, resolution_m=0.5)
    rng = np.random.default_rng(3)
    origins = rng.uniform([1.0, 1.0], [13.0, 11.0], size=(50, 2))
    angles = rng.uniform(-math.pi, math.pi, size=(50, 4))
    batch = cast_rays(ws, origins, angles, 30.0)
    for i in range(0, 50, 7):
        for k in range(4):
            single = cast_rays(ws, origins[i : i + 1], angles[i : i + 1, k], 30.0)
            assert batch[i, k] == pytest.approx(single[0])
            # Inside an empty box the ray ends on a wall face: x or y of the end is 1 or 14/11.5 m.
            end = origins[i] + batch[i, k] * np.array([math.cos(angles[i, k]), math.sin(angles[i, k])])
            on_face = np.isclose(end[0], [0.5, 14.5]).any() or np.isclose(end[1], [0.5, 12.0]).any()
            assert on_face


def test_noiseless_scan_is_the_nearest_echo_of_the_cone() -> None:
    ws = box(40, 30, resolution_m=0.5)
    config = SonarConfig().noiseless()
    ranges = simulate_scan(ws, x_m=6.0, y_m=5.0, heading_rad=0.0, config=config, rng=np.random.default_rng(0))
    assert ranges.shape == (16,)
    # Sensor 0 looks east along y = 5: the centre ray meets x = 19.5 at 13.5 m > max range 10.
    assert ranges[0] == pytest.approx(10.0)
    # Sensor 12 looks south: the wall face y = 0.5 is 4.5 m away; the cone's edges see farther.
    assert ranges[12] == pytest.approx(4.5)
    cone = np.linspace(-config.beam_half_angle_rad, config.beam_half_angle_rad, config.rays_per_beam)
    expected = cast_rays(ws, np.array([[6.0, 5.0]]), (math.pi / 2 + cone)[None, :], config.max_range_m).min()
    assert ranges[4] == pytest.approx(expected)


def test_scans_are_finite_bounded_and_seeded() -> None:
    ws = box(60, 40, resolution_m=0.5)
    config = SonarConfig(outlier_prob=0.2, corner_echo_prob=0.5)
    positions = np.tile([[5.0, 4.0]], (200, 1))
    headings = np.zeros(200)
    a = simulate_scans(
        ws, positions_m=positions, headings_rad=headings, config=config, rng=np.random.default_rng(7)
    )
    b = simulate_scans(
        ws, positions_m=positions, headings_rad=headings, config=config, rng=np.random.default_rng(7)
    )
    c = simulate_scans(
        ws, positions_m=positions, headings_rad=headings, config=config, rng=np.random.default_rng(8)
    )
    assert np.isfinite(a).all() and (a >= 0).all() and (a <= config.max_range_m).all()
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_range_noise_grows_with_distance() -> None:
    occupied = np.zeros((10, 60), dtype=np.bool_)
    occupied[:, 59] = True  # a wall facing east-looking sensors
    ws = Workspace(name="wall", occupied=occupied, resolution_m=0.5)
    config = SonarConfig(
        n_sensors=1, rays_per_beam=1, specular_miss_prob=0.0, corner_echo_prob=0.0, outlier_prob=0.0
    )
    rng = np.random.default_rng(0)
    near = simulate_scans(
        ws, positions_m=np.tile([[27.5, 2.5]], (2000, 1)), headings_rad=np.zeros(2000), config=config, rng=rng
    )
    far = simulate_scans(
        ws, positions_m=np.tile([[21.5, 2.5]], (2000, 1)), headings_rad=np.zeros(2000), config=config, rng=rng
    )
    assert np.mean(near) == pytest.approx(2.0, abs=0.01)
    assert np.mean(far) == pytest.approx(8.0, abs=0.02)
    assert np.std(near) == pytest.approx(0.01 + 0.01 * 2.0, rel=0.1)
    assert np.std(far) == pytest.approx(0.01 + 0.01 * 8.0, rel=0.1)


def test_specular_misses_at_steep_incidence_only() -> None:
    occupied = np.zeros((40, 40), dtype=np.bool_)
    occupied[:, 30:] = True  # a long vertical wall, face at x = 30
    ws = Workspace(name="wall", occupied=occupied, resolution_m=1.0)
    config = SonarConfig(
        n_sensors=1,
        rays_per_beam=1,
        range_noise_m=0.0,
        range_noise_per_m=0.0,
        specular_miss_prob=1.0,
        specular_long_echo_share=0.0,
        corner_echo_prob=0.0,
        outlier_prob=0.0,
        max_range_m=30.0,
    )
    n = 4000
    rng = np.random.default_rng(1)
    head_on = simulate_scans(
        ws, positions_m=np.tile([[25.0, 20.0]], (n, 1)), headings_rad=np.zeros(n), config=config, rng=rng
    )
    assert np.allclose(head_on, 5.0)  # perpendicular incidence: never missed
    # Incidence 75° (the ray 15° off the wall's direction): p_miss = (75 − 60) / 30 = ½.
    steep = simulate_scans(
        ws,
        positions_m=np.tile([[25.0, 5.0]], (n, 1)),
        headings_rad=np.full(n, math.radians(75.0)),
        config=config,
        rng=rng,
    )
    missed = np.isclose(steep, config.max_range_m)
    hit = np.isclose(steep, 5.0 / math.cos(math.radians(75.0)))
    assert (missed | hit).all()
    assert missed.mean() == pytest.approx(0.5, abs=0.04)


def test_false_echoes_only_near_corners() -> None:
    ws = box(40, 40)
    config = SonarConfig(
        n_sensors=1,
        rays_per_beam=1,
        range_noise_m=0.0,
        range_noise_per_m=0.0,
        specular_miss_prob=0.0,
        corner_echo_prob=1.0,
        corner_radius_m=1.0,
        outlier_prob=0.0,
        max_range_m=40.0,
    )
    n = 500
    rng = np.random.default_rng(2)
    middle = simulate_scans(
        ws, positions_m=np.tile([[20.0, 20.0]], (n, 1)), headings_rad=np.zeros(n), config=config, rng=rng
    )
    assert np.allclose(middle, 19.0)  # mid-wall: no corner, no phantom
    corner = simulate_scans(
        ws,
        positions_m=np.tile([[20.0, 20.0]], (n, 1)),
        headings_rad=np.full(n, math.pi / 4),
        config=config,
        rng=rng,
    )
    true = 19.0 * math.sqrt(2.0)  # into the corner (39, 39)
    assert (corner < true).all() and (corner >= 0.5 * true - 1e-9).all()


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="n_sensors"):
        SonarConfig(n_sensors=0)
    with pytest.raises(ValueError, match="outlier_prob"):
        SonarConfig(outlier_prob=1.5)
