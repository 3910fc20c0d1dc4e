"""The reproductions of issue 9, pinned with real processes over Zenoh: runs that used to end with
conflicts (time scale 20 on the hall, seeds 1 and 4) or crash the host (50 agents on the
warehouse: 'times must be strictly increasing'), and the packing of agents into processes."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest

from corridor.protocol.keys import Keys
from corridor.protocol.transport import loopback_host_config, open_bus
from tests.integration.procs import corridor, json_summary, reaped


def check_clean(summary: dict[str, object], *, missions: int) -> None:
    assert summary["failure"] is None, summary["failure"]
    assert summary["missions"] == missions and summary["missions_completed"] == missions
    assert summary["conflicts"] == 0
    margin = summary["min_separation_margin_m"]
    assert isinstance(margin, float) and margin >= 0.0
    assert summary["agents_stuck"] == [] and summary["agents_lost"] == []


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 4])
def test_hall_three_agents_at_time_scale_20_have_no_conflict(seed: int) -> None:
    # was: 9/9 missions, conflicts 1, margin -0.19 (seed 4: -0.002), exit 0, failure null
    up = corridor(
        "up", "--agents", "3", "--missions", "3", "--no-record", "--json", "--time-scale", "20", "--seed", str(seed)
    )
    with reaped(up):
        out, err = up.communicate(timeout=300)
    assert up.returncode == 0, err[-3000:]
    check_clean(json_summary(out), missions=9)


def agent_process(port: int, first: int, count: int, size: int, map_spec: str) -> subprocess.Popen[str]:
    command = [
        sys.executable, "-m", "corridor.cli.main", "agent", "--id", "r", "--count", str(count), "--first", str(first),
        "--fleet-size", str(size), "--map", map_spec, "--port", str(port),
    ]  # fmt: skip
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True)


@pytest.mark.slow
def test_fifty_agents_on_the_warehouse_run_to_the_end_without_a_crash_or_conflict(
    free_port: int, tmp_path: Path
) -> None:
    # was: the host crashed in 5 of 6 runs (a float tie in a plan's times); the one that finished
    # had 10 conflicts, margin -0.41 m, 36 re-plans. The built-in warehouse (50 x 30 m) no longer
    # has a dock for each of 50 agents once the lanes are sized by the determined error of
    # navigation (issue 14), so the fleet runs on a seeded generated warehouse of the same kind
    # (shelf blocks, 4 m aisles: two one-way lanes and docks), laid out from the true map: this test
    # is about scale; exploration by 50 agents is measured by `corridor bench navigation`.
    from corridor.traffic.mapgen import aisle_warehouse, to_movingai

    blocked = aisle_warehouse(
        seed=0, shelf_columns=5, shelf_rows=11, shelf_length=6, shelf_depth=2, aisle_cells=4, margin_cells=4
    )
    map_spec = str(tmp_path / "warehouse-4m-aisles.map")
    Path(map_spec).write_text(to_movingai(blocked))
    host = corridor(
        "host", "--agents", "50", "--missions", "1", "--map", map_spec, "--time-scale", "5", "--port",
        str(free_port), "--json", "--startup-timeout", "60", "--map-source", "truth",
    )  # fmt: skip
    fleet = [agent_process(free_port, 1, 25, 50, map_spec), agent_process(free_port, 26, 25, 50, map_spec)]
    with reaped(host, *fleet):
        out, err = host.communicate(timeout=600)
    assert "times must be strictly increasing" not in err
    summary = json_summary(out)
    assert summary["agents"] == 50
    # was (issue 14's check against the truth): a few agents 0.03-0.09 m inside a shelf, where bays
    # sat beside a shelf's end (the AN polygon reaches the obstacles' faces on 1 m cells); bays now
    # keep their way radius + e(x) from the blocked cells (traffic.docks)
    assert host.returncode == 0, (summary["failure"], err[-3000:])
    assert min(summary["min_obstacle_margin_m"].values()) >= 0.0
    check_clean(summary, missions=50)


async def test_one_agent_with_a_first_number_runs_under_that_number(free_port: int) -> None:
    # was: `corridor agent --id b --count 1 --first 2` ran as `b` (and `bench fleet --agents 2` hung)
    keys = Keys("default")
    async with open_bus(loopback_host_config(free_port)) as bus:
        alive = bus.watch_liveliness(keys.alive_agents)
        agent = corridor(
            "agent", "--id", "b", "--count", "1", "--first", "2", "--index", "0", "--fleet-size", "1", "--port",
            str(free_port),
        )  # fmt: skip
        with reaped(agent):
            async with asyncio.timeout(60):
                event = await alive.get()
            assert event.alive and keys.agent_id_of(event.key) == "b2"
