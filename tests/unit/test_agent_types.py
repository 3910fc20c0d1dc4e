"""Agent types: the error of navigation derived from the sensor model, files, fleet mixes."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from corridor.agent_types_io import load_agent_types
from corridor.traffic.agent_types import (
    BUILTIN_TYPES,
    AgentSpec,
    AgentTypeError,
    parse_mix,
    phantom_sigma_per_m,
    spec_from_mapping,
    spec_to_mapping,
    specs_from_mapping,
)
from corridor.traffic.lanes import build_lanes, lane_width
from corridor.traffic.map_error import envelope_type, navigation_areas
from corridor.traffic.navarea import area_of_navigation
from corridor.traffic.roadmap import build_safe_roadmap
from corridor.traffic.sonar import SonarConfig

RES = 0.1


def room(width_cells: int = 200, height_cells: int = 120) -> np.ndarray:
    free = np.ones((height_cells, width_cells), dtype=np.bool_)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    return free


def test_error_model_comes_from_the_sonar() -> None:
    sonar = SonarConfig(range_noise_m=0.02, range_noise_per_m=0.01, corner_radius_m=0.7, corner_echo_prob=0.2)
    kind = AgentSpec(name="t", radius_m=0.3, sensor=sonar, k_sigma=2.0).navigation_type()
    assert kind.absolute_error_m == pytest.approx(0.04)
    assert kind.relative_error == pytest.approx(0.02)
    assert kind.corner_zone_m == pytest.approx(0.7)
    assert kind.corner_error_m == pytest.approx(2.0 * math.sqrt(0.2 / 12 - 0.04 / 16) * 0.7)
    assert kind.corner_relative_error == 0
    # A perfect sonar: no error of navigation at all.
    perfect = SonarConfig().noiseless()
    ideal = AgentSpec(name="ideal", radius_m=0.3, sensor=perfect).navigation_type()
    assert ideal.absolute_error_m == 0 and ideal.relative_error == 0
    assert ideal.corner_error_m == 0
    assert phantom_sigma_per_m(0.0) == 0.0


def test_error_grows_with_the_distance_to_the_nearest_landmark() -> None:
    kind = BUILTIN_TYPES["sim"].navigation_type()
    an = area_of_navigation(room(), resolution_m=RES, agent_type=kind)
    # Along a line from the bottom wall to the middle (far from corners), e(x) rises with L(x).
    ys = np.arange(0.6, 5.9, 0.5)
    points = np.column_stack([np.full(ys.size, 10.0), ys])
    errors = an.error_points(points)
    assert np.all(np.diff(errors) > 0)
    landmark = ys - 0.1  # the wall's face is at y = 0.1
    expected = kind.absolute_error_m + kind.relative_error * landmark
    assert np.allclose(errors, expected, atol=kind.relative_error * RES)
    # The AN keeps the sonar-derived margin (r + abs) / (1 - rel) from a straight wall.
    margin = kind.wall_margin_m
    assert an.contains(10.0, 0.1 + margin + RES)
    assert not an.contains(10.0, 0.1 + margin - RES)


def test_error_widens_in_the_corner_zones() -> None:
    kind = BUILTIN_TYPES["sim"].navigation_type()
    free = room()
    free[50:70, 80:100] = False  # a block: x in [8, 10), y in [5, 7)
    an = area_of_navigation(free, resolution_m=RES, agent_type=kind)
    offset = 0.45
    at_corner = an.error_points(np.array([[10.0 + offset / math.sqrt(2), 7.0 + offset / math.sqrt(2)]]))[0]
    mid_face = an.error_points(np.array([[10.0 + offset, 6.0]]))[0]
    plain = kind.absolute_error_m + kind.relative_error * offset
    assert mid_face == pytest.approx(plain, abs=0.01)  # 1 m from both corners: outside the zone
    assert at_corner > mid_face + 0.5 * kind.corner_error_m
    # So the AN keeps more room at the block's corner than at its face.
    probe = 0.35  # beyond the wall margin (0.29 m), inside the corner margin (0.42 m)
    assert an.contains(10.0 + probe, 6.0)
    assert not an.contains(10.0 + probe / math.sqrt(2), 7.0 + probe / math.sqrt(2))
    assert (an.corner_weight_grid > 0).any()


def test_two_types_get_two_areas_and_the_lanes_fit_the_bigger() -> None:
    free = room(240, 140)
    free[40:100, 60:70] = False
    free[40:100, 150:160] = False
    small, large = BUILTIN_TYPES["small"].navigation_type(), BUILTIN_TYPES["large"].navigation_type()
    typed = navigation_areas(free, resolution_m=RES, agent_types=[small, large])
    assert set(typed.areas) == {"small", "large"}
    a_small, a_large = typed.areas["small"], typed.areas["large"]
    assert a_large.area_m2 < a_small.area_m2
    assert not np.array_equal(a_small.mask, a_large.mask)
    assert (a_large.mask <= a_small.mask).all()  # same sensor: the bigger type's AN lies inside
    envelope = envelope_type([small, large])
    assert envelope.radius_m == large.radius_m
    shared = area_of_navigation(free, resolution_m=RES, agent_type=envelope)
    assert (shared.mask <= a_small.mask).all() and (shared.mask <= a_large.mask).all()
    roadmap = build_safe_roadmap(shared)
    error = float(shared.error_points(np.array([roadmap.nodes[n]["xy"] for n in roadmap.nodes])).max())
    lanes = build_lanes(roadmap, agent_diameter_m=2 * large.radius_m, navigation_error_m=error, segment_length_m=1.0)
    width = lane_width(2 * large.radius_m, error)
    assert width > 2 * small.radius_m + 2 * small.absolute_error_m
    centres = np.concatenate([s.polyline_m for s in lanes.segments.values() if s.kind == "lane"])
    assert len(centres) > 10
    assert a_large.contains_points(centres).all()  # the bigger type can drive every lane
    report = typed.reports["large"]
    assert report.disc_m2 > report.sensing_m2 >= report.an_m2
    assert report.shrink_map_m2 == pytest.approx(0.0)  # a known map has no map error


def test_spec_mapping_round_trip_and_base() -> None:
    for spec in BUILTIN_TYPES.values():
        assert spec_from_mapping(spec.name, spec_to_mapping(spec)) == spec
    derived = spec_from_mapping("heavy", {"base": "large", "radius_m": 0.6, "sensor": {"range_noise_m": 0.05}})
    assert derived.radius_m == 0.6
    assert derived.motion == BUILTIN_TYPES["large"].motion
    assert derived.sensor.range_noise_m == 0.05
    assert derived.navigation_type().absolute_error_m == pytest.approx(0.15)


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ({"radius_m": -0.1}, "radius_m"),
        ({"radius_m": "big"}, "radius_m"),
        ({"speed": 1}, "unknown field"),
        ({"motion": {"v_max_mps": 0}}, "v_max_mps"),
        ({"sensor": {"corner_echo_prob": 2.0}}, "corner_echo_prob"),
        ({"sensor": {"n_sensors": 2.5}}, "integer"),
        ({"base": "nope"}, "base"),
        ({"k_sigma": 0}, "k_sigma"),
    ],
)
def test_bad_types_say_what_is_wrong(body: dict[str, Any], message: str) -> None:
    with pytest.raises(AgentTypeError, match=message):
        spec_from_mapping("x", body)


def test_files(tmp_path: Path) -> None:
    yaml_file = tmp_path / "types.yaml"
    yaml_file.write_text("types:\n  tiny:\n    base: small\n    radius_m: 0.1\n")
    types = load_agent_types(yaml_file)
    assert types["tiny"].radius_m == 0.1 and "sim" in types and "large" in types
    json_file = tmp_path / "types.json"
    json_file.write_text(json.dumps({"types": {"large": {"radius_m": 0.5}}}))
    assert load_agent_types(json_file)["large"].radius_m == 0.5
    assert load_agent_types(None) == BUILTIN_TYPES
    with pytest.raises(AgentTypeError, match="does not exist"):
        load_agent_types(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("types:\n  tiny:\n    radius_m: -1\n")
    with pytest.raises(AgentTypeError, match=r"bad\.yaml.*radius_m"):
        load_agent_types(bad)
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(AgentTypeError, match="not valid JSON"):
        load_agent_types(broken)
    with pytest.raises(AgentTypeError, match="types"):
        specs_from_mapping({"types": {}})


def test_mix() -> None:
    mix = parse_mix("small:4,large:2")
    assert mix.n_agents == 6 and mix.type_names == ("small", "large")
    assert mix.assign([f"r{i}" for i in range(1, 7)]) == {
        "r1": "small", "r2": "small", "r3": "small", "r4": "small", "r5": "large", "r6": "large",
    }  # fmt: skip
    for text, message in [
        ("small", "name:count"),
        ("small:0", "name:count"),
        ("tiny:2", "unknown agent type"),
        ("small:1,small:2", "twice"),
    ]:
        with pytest.raises(AgentTypeError, match=message):
            parse_mix(text)
