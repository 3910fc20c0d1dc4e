"""`corridor bench lifelong` end to end: the real host serving tasks, real agents, a task generator
over the Zenoh task interface; one JSON object with the figures of the issue's rows."""

from __future__ import annotations

from tests.e2e.cli import corridor, last_json


def test_a_short_lifelong_run_reports_throughput_and_no_conflict() -> None:
    done = corridor(
        "bench", "lifelong", "--agents", "3", "--tasks-per-min", "12", "--duration", "15", "--map", "hall",
        "--time-scale", "20", "--json", timeout_s=300.0,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    result = last_json(done.stdout)
    (row,) = result["rows"]
    assert row["assignment"] == "arrival" and row["trd_weight"] == 1.0
    assert row["submitted"] > 0 and row["done"] > 0 and row["unanswered"] == 0
    assert row["tasks_per_sim_hour"] > 0 and row["latency_p50_s"] > 0
    assert row["conflicts"] == 0 and row["min_separation_margin_m"] >= 0 and row["failure"] is None
    assert row["state_mb_end"] > 0 and row["rss_mb_end"] > 0
