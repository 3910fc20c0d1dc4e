"""`corridor mapf` run as a user would: JSON summary, paths file, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from corridor.maps import read_movingai_grid, read_scen
from corridor.traffic.validate import validate_grid_paths

REPO = Path(__file__).resolve().parents[2]
SHARED_MAPS = REPO.parent / "shared" / "maps"

MAP = """type octile
height 6
width 8
map
........
.@@.@@..
........
..@@..@.
........
.@....@.
"""


def _corridor(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", "import sys; from corridor.cli.main import main; sys.exit(main())", "mapf", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture()
def instance(tmp_path: Path) -> tuple[Path, Path]:
    map_path = tmp_path / "small.map"
    map_path.write_text(MAP)
    blocked = read_movingai_grid(map_path)
    free = [(x, y) for y in range(blocked.shape[0]) for x in range(blocked.shape[1]) if not blocked[y, x]]
    rng = np.random.default_rng(5)
    starts = rng.choice(len(free), 10, replace=False)
    goals = rng.choice(len(free), 10, replace=False)
    lines = ["version 1"] + [
        f"0\tsmall.map\t8\t6\t{free[s][0]}\t{free[s][1]}\t{free[g][0]}\t{free[g][1]}\t0"
        for s, g in zip(starts, goals, strict=True)
    ]
    scen_path = tmp_path / "small.scen"
    scen_path.write_text("\n".join(lines) + "\n")
    return map_path, scen_path


def test_json_summary_and_paths_file(instance: tuple[Path, Path], tmp_path: Path) -> None:
    map_path, scen_path = instance
    out = tmp_path / "paths.json"
    done = _corridor("--map", str(map_path), "--scen", str(scen_path), "--agents", "8", "--json", "--out", str(out))
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    for key in ("agents", "solved", "sum_of_costs", "lower_bound", "makespan", "runtime_s", "conflicts"):
        assert key in summary
    assert summary["agents"] == 8 and summary["solved"] is True and summary["conflicts"] == 0
    assert summary["sum_of_costs"] >= summary["lower_bound"] > 0
    paths = json.loads(out.read_text())["paths"]
    tasks = read_scen(scen_path)[:8]
    assert len(paths) == 8
    for path, task in zip(paths, tasks, strict=True):
        assert path[0] == [task.start_x, task.start_y] and path[-1] == [task.goal_x, task.goal_y]
    assert sum(len(p) - 1 for p in paths) == summary["sum_of_costs"]
    assert max(len(p) - 1 for p in paths) == summary["makespan"]
    blocked = read_movingai_grid(map_path)
    assert validate_grid_paths([np.array(p) for p in paths], blocked=blocked) == []


def test_bad_input_is_one_line_and_exit_2(instance: tuple[Path, Path], tmp_path: Path) -> None:
    map_path, scen_path = instance
    cases = [
        ("--map", str(tmp_path / "missing.map"), "--scen", str(scen_path), "--agents", "2"),
        ("--map", str(map_path), "--scen", str(tmp_path / "missing.scen"), "--agents", "2"),
        ("--map", str(map_path), "--scen", str(scen_path), "--agents", "11"),
        ("--map", str(map_path), "--scen", str(scen_path), "--agents", "0"),
    ]
    garbage = tmp_path / "garbage.map"
    garbage.write_text("hello\n")
    cases.append(("--map", str(garbage), "--scen", str(scen_path), "--agents", "2"))
    for args in cases:
        done = _corridor(*args)
        assert done.returncode == 2, (args, done.stderr)
        assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr


@pytest.mark.skipif(not (SHARED_MAPS / "random-32-32-10.map").exists(), reason="shared maps not beside the repo")
def test_movingai_benchmark_instance() -> None:
    done = _corridor(
        "--map", str(SHARED_MAPS / "random-32-32-10.map"),
        "--scen", str(SHARED_MAPS / "random-32-32-10-random-1.scen"),
        "--agents", "60", "--json",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["solved"] and summary["conflicts"] == 0
    assert summary["sum_of_costs"] <= 1.2 * summary["lower_bound"]


POCKET_MAP = """type octile
height 2
width 5
map
.....
@@.@@
"""
POCKET_SCEN = "version 1\n0\tp.map\t5\t2\t0\t0\t4\t0\t4\n0\tp.map\t5\t2\t4\t0\t0\t0\t4\n"


@pytest.fixture()
def pocket(tmp_path: Path) -> tuple[Path, Path]:
    """Two agents swapping ends of a corridor with one pocket in the middle: prioritised planning
    cannot solve it in either order; the configuration-based fallback can."""
    map_path = tmp_path / "p.map"
    map_path.write_text(POCKET_MAP)
    scen_path = tmp_path / "p.scen"
    scen_path.write_text(POCKET_SCEN)
    return map_path, scen_path


def test_fallback_solves_what_prioritised_planning_cannot(pocket: tuple[Path, Path], tmp_path: Path) -> None:
    map_path, scen_path = pocket
    out = tmp_path / "paths.json"
    base = ("--map", str(map_path), "--scen", str(scen_path), "--agents", "2", "--json")
    done = _corridor(*base, "--max-restarts", "2", "--lns-iterations", "20", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert len(done.stdout.strip().splitlines()) == 1  # --json: stdout is the JSON object only
    summary = json.loads(done.stdout)
    assert summary["solved"] and summary["method"] == "lacam+lns" and summary["conflicts"] == 0
    assert summary["sum_of_costs"] <= summary["initial_sum_of_costs"] and summary["unplanned"] == []
    assert summary["wall_s"] >= summary["runtime_s"] > 0 and summary["failure"] is None
    document = json.loads(out.read_text())
    assert document["agents"] == 2 and document["solved"] and document["sum_of_costs"] == summary["sum_of_costs"]
    assert document["map"] == str(map_path) and document["scenario"] == str(scen_path) and "frame" in document
    blocked = read_movingai_grid(map_path)
    assert validate_grid_paths([np.array(p) for p in document["paths"]], blocked=blocked) == []
    again = _corridor(*base, "--max-restarts", "2", "--lns-iterations", "20")
    assert json.loads(again.stdout)["sum_of_costs"] == summary["sum_of_costs"]  # iteration budgets: repeatable


def test_an_unsolved_run_says_so(pocket: tuple[Path, Path], tmp_path: Path) -> None:
    map_path, scen_path = pocket
    out = tmp_path / "paths.json"
    done = _corridor(
        "--map", str(map_path), "--scen", str(scen_path), "--agents", "2", "--json",
        "--no-fallback", "--time-limit", "0.2", "--out", str(out),
    )  # fmt: skip
    assert done.returncode == 1, done.stderr
    summary = json.loads(done.stdout)
    assert summary["solved"] is False and summary["failure"]
    assert summary["sum_of_costs"] is None and summary["makespan"] is None and summary["conflicts"] is None
    assert summary["unplanned"] and set(summary["unplanned"]) <= {0, 1}
    document = json.loads(out.read_text())
    assert document["solved"] is False and document["sum_of_costs"] is None
    for agent in summary["unplanned"]:
        assert document["paths"][agent] is None  # never an empty path that reads as planned


def test_unwritable_out_is_refused_before_planning(pocket: tuple[Path, Path]) -> None:
    map_path, scen_path = pocket
    for target in ("/proc/p.json", "/nonexistent-dir/p.json"):
        done = _corridor("--map", str(map_path), "--scen", str(scen_path), "--agents", "2", "--out", target)
        assert done.returncode == 2, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
