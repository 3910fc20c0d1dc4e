"""`corridor explore` and `corridor bench pf` run as a user runs them."""

from __future__ import annotations

from pathlib import Path

from tests.e2e.cli import corridor, last_json

REQUIRED = {"agents", "steps", "scans", "coverage", "pf_rms_error", "free_space_iou", "recording"}


def test_explore_json_summary_and_progress() -> None:
    done = corridor("explore", "--agents", "3", "--steps", "5", "--seed", "2", "--json")
    assert done.returncode == 0, done.stderr
    summary = last_json(done.stdout)
    assert REQUIRED <= set(summary)
    assert summary["agents"] == 3
    assert summary["recording"] is None
    steps = summary["steps"]
    assert isinstance(steps, int) and 0 < steps <= 5
    assert summary["scans"] == 3 * (steps + 1)
    coverage = summary["coverage"]
    assert isinstance(coverage, float) and 0 < coverage <= 1
    by_step = summary["coverage_by_step"]
    assert isinstance(by_step, list) and by_step == sorted(by_step)
    assert done.stderr.count("step ") == steps + 1  # one progress line per round, on stderr
    again = corridor("explore", "--agents", "3", "--steps", "5", "--seed", "2", "--json", "--quiet")
    assert {k: v for k, v in last_json(again.stdout).items() if k != "wall_s"} == {
        k: v for k, v in summary.items() if k != "wall_s"
    }


def test_explore_missing_map_is_a_usage_error() -> None:
    done = corridor("explore", "--map", "no/such/map.map")
    assert done.returncode == 2
    assert "does not exist" in done.stderr
    assert "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_explore_bad_numbers_are_usage_errors() -> None:
    for flags in (["--agents", "0"], ["--steps", "-1"], ["--association-radius", "-2"]):
        done = corridor("explore", *flags)
        assert done.returncode == 2, flags
        assert "Traceback" not in done.stderr


def test_explore_record_hook(tmp_path: Path) -> None:
    target = tmp_path / "explore.rrd"
    done = corridor("explore", "--agents", "2", "--steps", "2", "--record", str(target), "--json", "--quiet")
    assert done.returncode == 0, done.stderr
    recording = last_json(done.stdout)["recording"]
    if recording is None:  # no recorder hook in this tree: nothing may be written
        assert not target.exists()
    else:
        assert Path(str(recording)) == target and target.stat().st_size > 0


def test_bench_pf_reports_a_rate() -> None:
    done = corridor("bench", "pf", "--json", "--scans", "256", "--seconds", "0.05")
    assert done.returncode == 0, done.stderr
    summary = last_json(done.stdout)
    rate = summary["pf_scans_per_s"]
    assert isinstance(rate, int) and rate > 0
    assert summary["association_radius_cells"] == 8.0 and summary["n_sensors"] == 16
