"""`corridor plan` and `corridor bench plan` run as a user runs them."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
from PIL import Image

from tests.e2e.cli import corridor, last_json
from tests.rrd import entity_paths

FIELDS = {"nodes", "length_m", "execution_time_s", "complexity", "min_clearance_m"}


def assert_one_line_error(done: subprocess.CompletedProcess[str], *fragments: str) -> None:
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_plan_default_map_json_and_recording(tmp_path: Path) -> None:
    record = tmp_path / "plan.rrd"
    done = corridor("plan", "--json", "--record", str(record))
    assert done.returncode == 0, done.stderr
    summary = last_json(done.stdout)
    assert set(summary) == {"safe", "fast"}
    for row in summary.values():
        assert set(row) == FIELDS
    safe, fast = summary["safe"], summary["fast"]
    # The paper's claim on the default map with its parameters (Tables 2-3).
    assert fast["length_m"] < safe["length_m"]
    assert fast["execution_time_s"] < safe["execution_time_s"]
    assert fast["nodes"] < safe["nodes"]
    assert safe["min_clearance_m"] >= fast["min_clearance_m"]
    assert "nodes" in done.stderr.splitlines()[2]  # with --json the human table goes to stderr
    paths = entity_paths(record)
    for entity in (
        "world/an/default",
        "world/roadmap/safe",
        "world/roadmap/fast",
        "world/plan/safe/route",
        "world/plan/safe/spline",
        "world/plan/fast/route",
        "world/plan/fast/spline",
        "clearance",
    ):
        assert entity in paths, sorted(paths)


def test_plan_given_points_one_mode() -> None:
    done = corridor("plan", "--map", "rooms", "--start", "3,3", "--goal", "36,27", "--mode", "fast", "--json")
    assert done.returncode == 0, done.stderr
    summary = last_json(done.stdout)
    assert set(summary) == {"fast"}
    assert summary["fast"]["length_m"] >= float(np.hypot(33.0, 24.0)) - 1e-6


def test_plan_bad_points_exit_2() -> None:
    assert_one_line_error(corridor("plan", "--start", "24,23"), "start (24, 23)", "outside the area of navigation")
    assert_one_line_error(corridor("plan", "--goal", "0.2,0.2"), "goal (0.2, 0.2)", "outside the area of navigation")
    assert_one_line_error(corridor("plan", "--start", "500,3"), "start (500, 3)", "outside the map")
    assert_one_line_error(corridor("plan", "--start", "3;4"), "--start must be x,y")
    assert_one_line_error(corridor("plan", "--map", "no-such-map"), "does not exist")
    assert_one_line_error(corridor("plan", "--agent-radius", "-1"), "--agent-radius")
    assert_one_line_error(corridor("plan", "--agent-radius", "20"), "free enough")


def test_plan_unreachable_goal_exit_2(tmp_path: Path) -> None:
    pixels = np.full((40, 80), 255, dtype=np.uint8)  # white = free; 0.25 m cells: 20 m × 10 m
    pixels[0, :] = pixels[-1, :] = pixels[:, 0] = pixels[:, -1] = 0
    pixels[:, 39:41] = 0  # a wall without a door
    image = tmp_path / "two-rooms.png"
    Image.fromarray(pixels).save(image)
    done = corridor("plan", "--map", str(image), "--resolution", "0.25", "--start", "3,5", "--goal", "17,5")
    assert_one_line_error(done, "goal (17, 5) is not reachable from start (3, 5)")


def test_bench_plan_small_json() -> None:
    done = corridor("bench", "plan", "--size", "200", "--obstacles", "12", "--queries", "5", "--json")
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    for key in ("build_s", "query_ms", "safe_query_ms", "fast_query_ms", "spline_ms"):
        assert summary[key] > 0
    assert summary["cells"] == 200 * 200
    assert summary["fast_not_longer"] == 5
