"""Maps, lanes and paths in and out through the CLI, in the map frame of a ROS map's origin."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from corridor.export import write_ros_map
from corridor.traffic.world import hall
from tests.e2e.cli import corridor, last_json

ORIGIN = (-10.0, -6.0)


def _office(tmp_path: Path) -> Path:
    yaml_path, _ = write_ros_map(tmp_path / "office.yaml", ~hall().occupied, resolution_m=0.5, origin_m=ORIGIN)
    return yaml_path


def test_plan_takes_and_gives_map_frame_points(tmp_path: Path) -> None:
    office = _office(tmp_path)
    out, rows = tmp_path / "path.json", tmp_path / "path.csv"
    done = corridor(
        "plan", "--map", str(office), "--start=-8,-4", "--goal=34,14", "--out", str(out), "--csv", str(rows), "--json"
    )
    assert done.returncode == 0, done.stderr
    assert "start (-8.00, -4.00) -> goal (34.00, 14.00)" in done.stdout + done.stderr  # the table: stderr with --json
    document = json.loads(out.read_text())
    assert document["frame"]["name"] == "map" and document["frame"]["origin_m"] == list(ORIGIN)
    assert document["start"] == [-8.0, -4.0] and document["goal"] == [34.0, 14.0]
    assert {p["mode"] for p in document["paths"]} == {"safe", "fast"}
    for path in document["paths"]:
        assert path["waypoints"][0] == [-8.0, -4.0] and path["waypoints"][-1] == [34.0, 14.0]
        samples = path["samples"]
        times = [s["t_s"] for s in samples]
        assert times == sorted(times) and times[0] == 0.0
        assert times[-1] == path["report"]["execution_time_s"] or math.isclose(
            times[-1], path["report"]["execution_time_s"], abs_tol=0.01
        )
        assert math.dist((samples[0]["x_m"], samples[0]["y_m"]), (-8.0, -4.0)) < 0.01
        assert math.dist((samples[-1]["x_m"], samples[-1]["y_m"]), (34.0, 14.0)) < 0.01
        assert samples[0]["speed_mps"] == 0.0 and max(s["speed_mps"] for s in samples) <= 3.0 + 1e-6
    with rows.open() as handle:
        table = list(csv.DictReader(handle))
    assert len(table) == sum(len(p["samples"]) for p in document["paths"])
    first = document["paths"][0]["samples"][5]
    assert float(table[5]["x_m"]) == first["x_m"] and float(table[5]["t_s"]) == first["t_s"]
    # The same points in the grid frame are outside this map.
    outside = corridor("plan", "--map", str(office), "--start=42,30", "--goal=34,14")
    assert outside.returncode == 2, outside.stderr


def test_image_map_without_resolution_says_which(tmp_path: Path) -> None:
    image = np.full((20, 30), 255, dtype=np.uint8)
    image[[0, -1], :] = image[:, [0, -1]] = 0
    Image.fromarray(image).save(tmp_path / "room.png")
    done = corridor("plan", "--map", str(tmp_path / "room.png"), "--agent-radius", "1")
    assert "no resolution" in done.stderr and "1 m per pixel" in done.stderr
    given = corridor("plan", "--map", str(tmp_path / "room.png"), "--resolution", "0.5", "--agent-radius", "1")
    assert "no resolution" not in given.stderr


def test_explored_map_and_lanes_out_of_a_host_state(tmp_path: Path) -> None:
    state = tmp_path / "state"
    up = corridor(
        "up", "--agents", "2", "--missions", "1", "--time-scale", "20", "--state", str(state), "--no-record",
        timeout_s=300,
    )  # fmt: skip
    assert up.returncode == 0, up.stderr[-3000:]
    saved = corridor("map", "save", str(tmp_path / "explored.yaml"), "--state", str(state))
    assert saved.returncode == 0, saved.stderr
    meta = yaml.safe_load((tmp_path / "explored.yaml").read_text())
    assert meta["image"] == "explored.pgm" and (tmp_path / "explored.pgm").is_file()
    plan = corridor("plan", "--map", str(tmp_path / "explored.yaml"), "--json")
    assert plan.returncode == 0, plan.stderr
    lanes = corridor(
        "map", "lanes", "--state", str(state), "--agents", "2", "--nav-graph", str(tmp_path / "nav.yaml"),
        "--geojson", str(tmp_path / "lanes.geojson"), "--json",
    )  # fmt: skip
    assert lanes.returncode == 0, lanes.stderr
    summary = last_json(lanes.stdout)
    nav = yaml.safe_load((tmp_path / "nav.yaml").read_text())
    (level,) = nav["levels"].values()
    assert len(level["vertices"]) == summary["segments"]
    geo = json.loads((tmp_path / "lanes.geojson").read_text())
    assert len(geo["features"]) == summary["segments"]
    assert sum(1 for f in geo["features"] if f["geometry"]["type"] == "Point") == summary["docks"]


def test_map_save_needs_a_state(tmp_path: Path) -> None:
    done = corridor("map", "save", str(tmp_path / "x.yaml"), "--state", str(tmp_path / "nothing"))
    assert done.returncode == 2
    assert done.stderr.startswith("corridor map: error:") and "no host state" in done.stderr
    assert not (tmp_path / "nothing").exists()
    wrong = corridor("map", "lanes", "--map", "hall")
    assert wrong.returncode == 2 and "--nav-graph" in wrong.stderr


def test_up_and_explore_save_the_same_explored_map(tmp_path: Path) -> None:
    """`up --save-map` (host + agent processes over Zenoh) and `explore --save-map` (in process)
    build the same map from the same seed: the saved files are identical, and read back."""
    up = corridor(
        "up", "--agents", "3", "--steps", "10", "--missions", "0", "--no-record", "--save-map",
        str(tmp_path / "up.yaml"), timeout_s=300,
    )  # fmt: skip
    assert up.returncode == 0, up.stderr[-3000:]
    explore = corridor("explore", "--agents", "3", "--steps", "10", "--quiet", "--save-map", str(tmp_path / "ex.yaml"))
    assert explore.returncode == 0, explore.stderr
    assert (tmp_path / "up.pgm").read_bytes() == (tmp_path / "ex.pgm").read_bytes()
    assert yaml.safe_load((tmp_path / "up.yaml").read_text())["image"] == "up.pgm"
    bad = corridor("up", "--agents", "1", "--missions", "0", "--save-map", str(tmp_path / "map.png"))
    assert bad.returncode == 2 and "--save-map" in bad.stderr
