"""Maps, lanes and paths in the formats of the field: each export read back and checked against
its format's rules (ROS map_server YAML + PGM, Open-RMF nav graph, GeoJSON RFC 7946)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from PIL import Image

from corridor.export import ExportError, write_geojson, write_nav_graph, write_ros_map
from corridor.host.fleet import FleetConfig
from corridor.maps import load_ros_map, load_workspace, ros_free_cells
from corridor.traffic.exploration import ExplorationConfig, run_exploration
from corridor.traffic.fleet_types import TypedLayout as Layout
from corridor.traffic.fleet_types import build_typed_layout
from corridor.traffic.formats import PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN, nav_graph_arcs, pgm_bytes, ros_map_image
from corridor.traffic.navarea import AgentType, area_from_workspace, area_of_navigation
from corridor.traffic.pfmap import project_free
from corridor.traffic.world import WorkspaceError, hall

ORIGIN = (-10.0, -6.0)


@pytest.fixture(scope="module")
def layout() -> Layout:
    grid = np.where(hall().occupied, -1, 1).astype(np.int8)
    fleet = FleetConfig()
    return build_typed_layout(
        grid, resolution_m=0.5, specs=[fleet.agent_types[fleet.default_type]], n_agents=3, planners=False
    )


def _ros_yaml(tmp_path: Path, image: str, **fields: Any) -> Path:
    meta = {"image": image, "resolution": 0.5, "origin": [*ORIGIN, 0.0], "negate": 0,
            "occupied_thresh": 0.65, "free_thresh": 0.196, **fields}  # fmt: skip
    path = tmp_path / "office.yaml"
    path.write_text(yaml.safe_dump(meta))
    return path


# -- ROS map_server in ---------------------------------------------------------------------------


def test_ros_origin_is_the_map_frame_of_the_lower_left_corner(tmp_path: Path) -> None:
    grey = np.full((4, 6), 254, dtype=np.uint8)
    grey[0, :] = 0  # top row obstacle
    Image.fromarray(grey).save(tmp_path / "office.pgm")
    workspace = load_ros_map(_ros_yaml(tmp_path, "office.pgm"))
    assert workspace.origin_m == ORIGIN
    assert workspace.occupied[-1].all() and not workspace.occupied[0].any()  # row 0 is the bottom
    assert workspace.to_map(0.0, 0.0) == ORIGIN
    assert workspace.from_map(-8.0, -4.0) == (2.0, 2.0)
    assert workspace.is_free_xy(*workspace.from_map(-8.75, -5.75))


def test_ros_modes_negate_and_thresholds() -> None:
    pixels = np.array([[0.0, 50.0, 100.0, 205.0, 254.0, 255.0]])
    free, occupied = ros_free_cells(pixels, None, mode="trinary", negate=False, free_thresh=0.196, occupied_thresh=0.65)
    assert free.tolist() == [[False, False, False, False, True, True]]
    assert occupied.tolist() == [[True, True, False, False, False, False]]
    free, occupied = ros_free_cells(pixels, None, mode="trinary", negate=True, free_thresh=0.196, occupied_thresh=0.65)
    assert free.tolist() == [[True, False, False, False, False, False]]
    assert occupied.tolist()[0][-2:] == [True, True]
    free, _ = ros_free_cells(pixels, None, mode="trinary", negate=False, free_thresh=0.7, occupied_thresh=0.9)
    assert free.tolist() == [[False, False, True, True, True, True]]
    raw = np.array([[0.0, 10.0, 50.0, 100.0, 255.0]])
    free, occupied = ros_free_cells(raw, None, mode="raw", negate=False, free_thresh=0.196, occupied_thresh=0.65)
    assert free.tolist() == [[True, True, False, False, False]]
    assert occupied.tolist() == [[False, False, False, True, False]]
    alpha = np.array([[255.0, 255.0, 255.0, 255.0, 0.0, 255.0]])
    free, _ = ros_free_cells(pixels, alpha, mode="scale", negate=False, free_thresh=0.196, occupied_thresh=0.65)
    assert free.tolist() == [[False, False, False, False, False, True]]  # transparent = unknown


@pytest.mark.parametrize(
    ("fields", "message"),
    [({"origin": [1.0, 2.0, 0.5]}, "rotated origin"), ({"mode": "fancy"}, "mode must be"),
     ({"free_thresh": 0.8}, "thresholds"), ({"origin": "here"}, "numbers")],
)  # fmt: skip
def test_bad_ros_yaml_is_named(tmp_path: Path, fields: dict[str, Any], message: str) -> None:
    Image.fromarray(np.full((3, 3), 254, dtype=np.uint8)).save(tmp_path / "office.pgm")
    with pytest.raises(WorkspaceError, match=message):
        load_ros_map(_ros_yaml(tmp_path, "office.pgm", **fields))


# -- ROS map_server out: the explored map round trip ------------------------------------------------


def _check_pgm(path: Path, width: int, height: int) -> None:
    data = path.read_bytes()
    fields: list[bytes] = []
    rest = data
    while len(fields) < 4:  # magic, width, height, maxval; comments start with '#'
        line, rest = rest.split(b"\n", 1)
        if line.startswith(b"#"):
            continue
        fields.extend(line.split())
    assert fields == [b"P5", str(width).encode(), str(height).encode(), b"255"]
    assert len(rest) == width * height
    assert set(np.frombuffer(rest, dtype=np.uint8).tolist()) <= {PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN}


def test_saved_explored_map_reads_back_to_the_same_area_of_navigation(tmp_path: Path) -> None:
    workspace = hall()
    result = run_exploration(workspace, ExplorationConfig(n_agents=3, steps=6, seed=1))
    pf = result.config.pf
    grid = project_free(result.snapshot, threshold=pf.free_threshold, obstacle_share_max=pf.obstacle_share_max)
    assert (grid == 0).any() and (grid > 0).any() and (grid < 0).any()  # all three states occur
    yaml_path, pgm_path = write_ros_map(tmp_path / "explored.yaml", grid, resolution_m=0.5, origin_m=(3.5, -2.0))
    meta = yaml.safe_load(yaml_path.read_text())
    assert meta["image"] == "explored.pgm" and meta["mode"] in ("trinary", "scale", "raw")
    assert meta["origin"] == [3.5, -2.0, 0.0] and meta["negate"] in (0, 1) and meta["resolution"] == 0.5
    assert 0 <= meta["free_thresh"] < meta["occupied_thresh"] <= 1
    _check_pgm(pgm_path, grid.shape[1], grid.shape[0])
    back = load_workspace(yaml_path)
    assert back.origin_m == (3.5, -2.0) and back.resolution_m == 0.5
    assert np.array_equal(~back.occupied, grid > 0)
    kind = AgentType(name="sim", radius_m=0.25, absolute_error_m=0.1, relative_error=0.0, corner_error_m=0.1)
    host_an = area_of_navigation(grid, resolution_m=0.5, agent_type=kind)
    plan_an = area_from_workspace(back, kind)
    assert np.array_equal(host_an.mask, plan_an.mask)
    assert math.isclose(host_an.area_m2, plan_an.area_m2)


def test_pgm_image_runs_top_row_first() -> None:
    grid = np.array([[1, -1], [0, 1]], dtype=np.int8)  # row 0 (bottom): free, obstacle
    image = ros_map_image(grid)
    assert image.tolist() == [[PGM_UNKNOWN, PGM_FREE], [PGM_FREE, PGM_OCCUPIED]]
    assert pgm_bytes(image).startswith(b"P5\n")


def test_ros_map_must_be_yaml(tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="yaml"):
        write_ros_map(tmp_path / "map.png", np.ones((2, 2), dtype=np.int8), resolution_m=1.0, origin_m=(0.0, 0.0))


# -- Open-RMF nav graph -------------------------------------------------------------------------------


def test_nav_graph_follows_the_format_and_round_trips_the_transitions(tmp_path: Path, layout: Layout) -> None:
    path = write_nav_graph(tmp_path / "nav.yaml", layout.lanes, layout.docks, origin_m=ORIGIN, name="hall")
    document = yaml.safe_load(path.read_text())
    assert isinstance(document["building_name"], str)
    (level,) = document["levels"].values()
    vertices, lanes = level["vertices"], level["lanes"]
    names = []
    for vertex in vertices:
        assert len(vertex) == 3 and all(isinstance(v, float | int) for v in vertex[:2])
        assert isinstance(vertex[2], dict) and isinstance(vertex[2]["name"], str)
        names.append(vertex[2]["name"])
    assert len(set(names)) == len(names) == len(layout.lanes.segments)
    for start, end, params in lanes:
        assert isinstance(start, int) and isinstance(end, int) and start != end
        assert 0 <= start < len(vertices) and 0 <= end < len(vertices)
        assert isinstance(params["is_bidirectional"], bool)
    assert any(p["is_bidirectional"] for *_, p in lanes) and not all(p["is_bidirectional"] for *_, p in lanes)
    expected = {(a, b) for a in layout.lanes.segments for b in layout.lanes.successors(a) if a != b}
    assert nav_graph_arcs(document) == expected
    parking = {v[2]["name"] for v in vertices if v[2].get("is_parking_spot")}
    assert parking == set(layout.docks)
    # Map frame: each vertex is its segment's anchor + origin.
    first = layout.lanes.segments[names[0]]
    x, y = first.polyline_m[0] if first.kind == "junction" else layout.lanes.midpoint(names[0])
    assert vertices[0][0] == pytest.approx(x + ORIGIN[0], abs=1e-3)
    assert vertices[0][1] == pytest.approx(y + ORIGIN[1], abs=1e-3)


# -- GeoJSON --------------------------------------------------------------------------------------------


def _ring_area(ring: list[list[float]]) -> float:
    return 0.5 * sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(ring, ring[1:], strict=False))


def test_geojson_follows_rfc_7946_structure_and_round_trips(tmp_path: Path, layout: Layout) -> None:
    path = write_geojson(tmp_path / "lanes.geojson", layout.lanes, layout.docks, origin_m=ORIGIN)
    document = json.loads(path.read_text())
    assert document["type"] == "FeatureCollection" and document["corridor:frame"]["name"] == "map"
    seen: dict[str, int] = {}
    for feature in document["features"]:
        assert feature["type"] == "Feature" and isinstance(feature["properties"], dict)
        geometry = feature["geometry"]
        kind = geometry["type"]
        seen[kind] = seen.get(kind, 0) + 1
        if kind == "Point":
            assert len(geometry["coordinates"]) == 2
            assert feature["id"] in layout.docks
        elif kind == "LineString":
            coords = geometry["coordinates"]
            assert len(coords) >= 2 and all(len(p) == 2 for p in coords)
            length = sum(math.dist(a, b) for a, b in zip(coords, coords[1:], strict=False))
            assert length == pytest.approx(feature["properties"]["length_m"], rel=0.02, abs=0.01)
        else:
            assert kind == "Polygon"
            for ring in geometry["coordinates"]:
                assert len(ring) >= 4 and ring[0] == ring[-1]
            assert _ring_area(geometry["coordinates"][0]) > 0  # exterior ring counter-clockwise
    assert {"LineString", "Polygon", "Point"} <= set(seen)
    ids = [f["id"] for f in document["features"]]
    assert sorted(ids) == sorted(layout.lanes.segments)
    successors = {f["id"]: set(f["properties"]["successors"]) for f in document["features"]}
    assert successors == {s: {str(t) for t in layout.lanes.successors(s)} for s in layout.lanes.segments}
