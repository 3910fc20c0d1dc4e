"""`corridor up --mix`: a fleet of two agent types over Zenoh (real host and agent processes)."""

from __future__ import annotations

from pathlib import Path

from tests.e2e.cli import corridor, last_json


def test_mixed_fleet_completes_with_no_conflict_and_a_safe_margin() -> None:
    done = corridor(
        "up", "--mix", "small:2,large:2", "--steps", "20", "--missions", "1", "--no-record", "--json",
        timeout_s=240.0,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    summary = last_json(done.stdout)
    assert summary["failure"] is None
    assert summary["agents"] == 4 and summary["agent_types"] == {"small": 2, "large": 2}
    assert summary["missions_completed"] == summary["missions"] == 4
    assert summary["conflicts"] == 0
    assert summary["min_separation_margin_m"] >= 0
    margins = summary["min_obstacle_margin_m"]
    assert set(margins) == {"small", "large"} and min(margins.values()) >= 0.0
    # one AN per type: the bigger type gets less room
    assert summary["an_m2"]["large"] < summary["an_m2"]["small"]
    # lanes fit the biggest type: its diameter plus twice a positive navigation error
    assert summary["lane_width_m"] > 2 * 0.3


def test_bad_mix_is_a_usage_error(tmp_path: Path) -> None:
    for mix, message in (("small:0", "name:count"), ("huge:2", "unknown agent type")):
        done = corridor("up", "--mix", mix, "--no-record")
        assert done.returncode == 2, done.stderr
        assert message in done.stderr and "Traceback" not in done.stderr
    bad = tmp_path / "types.yaml"
    bad.write_text("types:\n  tiny:\n    radius_m: -1\n")
    done = corridor("agent", "--id", "r1", "--type", "tiny", "--agent-types", str(bad))
    assert done.returncode == 2 and "radius_m" in done.stderr
