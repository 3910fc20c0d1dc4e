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


def test_a_soak_row_ends_after_its_tasks_keeps_the_queue_bounded_and_samples_memory() -> None:
    done = corridor(
        "bench", "lifelong", "--agents", "3", "--stops", "1", "--tasks", "12", "--backlog", "2",
        "--tasks-per-min", "600", "--duration", "120", "--sample-every", "2", "--map", "hall", "--json",
        timeout_s=300.0,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    (row,) = last_json(done.stdout)["rows"]
    assert row["done"] >= 12 and row["stalled"] == "" and row["failure"] is None
    assert row["wall_s"] < 120.0  # it ended on its task count, not on the wall-time cap
    # the generator held back while two tasks waited: far fewer submitted than 600/min would give
    assert row["submitted"] <= row["done"] + 3 + 2 + 1
    samples = row["samples"]
    assert len(samples) >= 2 and all(s["waiting"] <= 2 + 1 for s in samples)
    assert samples[-1]["done"] == row["done"] and all(s["rss_mb"] > 0 and s["state_mb"] >= 0 for s in samples)
