"""`corridor up` as a user runs it: host + 3 agent processes over Zenoh, recording read back."""

from __future__ import annotations

from pathlib import Path

from tests.e2e.cli import corridor, last_json
from tests.rrd import entity_paths, scalar_series, timelines


def test_up_three_agents_records_everything(tmp_path: Path) -> None:
    record = tmp_path / "up.rrd"
    done = corridor("up", "--agents", "3", "--steps", "4", "--missions", "0", "--record", str(record), "--json")
    assert done.returncode == 0, done.stderr[-3000:]
    summary = last_json(done.stdout)
    assert summary["agents"] == 3
    assert summary["steps"] == 4  # move rounds; round 0 is the scan at the start poses
    assert summary["scans"] == 3 * 5
    assert summary["agents_lost"] == []
    assert 0.0 < summary["coverage"] <= 1.0
    assert 0.0 < summary["free_space_iou"] <= 1.0
    assert summary["pf_rms_error"] >= 0.0
    assert summary["recording"] == str(record)
    assert set(summary["agent_exit_codes"].values()) == {0}
    assert "step   4/4" in done.stderr or "step 4/4" in done.stderr.replace("  ", " ")

    entities = entity_paths(record)
    for entity in ("world/truth", "world/pf", "world/free", "metrics/coverage", "metrics/pf_rms_error"):
        assert entity in entities, sorted(entities)
    for agent_id in ("r1", "r2", "r3"):
        assert f"world/agents/{agent_id}" in entities
        assert f"world/agents/{agent_id}/rays" in entities
        assert f"world/agents/{agent_id}/path" in entities
    assert "step" in timelines(record)
    coverage = scalar_series(record, "metrics/coverage")
    assert len(coverage) == 5
    assert coverage == sorted(coverage), "coverage never shrinks"
    assert abs(coverage[-1] - summary["coverage"]) < 1e-6  # the JSON rounds to 6 decimals


def test_up_missing_map_is_a_usage_error(tmp_path: Path) -> None:
    done = corridor("up", "--map", str(tmp_path / "nope.map"), "--no-record")
    assert done.returncode == 2
    assert "does not exist" in done.stderr
    assert "Traceback" not in done.stderr
