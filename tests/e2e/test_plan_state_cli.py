"""`corridor plan --state DIR`: Tables 2-3 on the map a host explored, beside the true map."""

from __future__ import annotations

from pathlib import Path

from corridor.host.store import Store
from corridor.maps import load_workspace
from corridor.traffic.exploration import ExplorationConfig, run_exploration
from corridor.traffic.pfmap import project_free
from tests.e2e.cli import corridor, last_json


def write_state(directory: Path, steps: int) -> None:
    """What the host writes when its mission phase starts (host/service.py, `map` document)."""
    workspace = load_workspace("hall")
    config = ExplorationConfig(steps=steps)
    result = run_exploration(workspace, config)
    snapshot = result.snapshot
    grid = project_free(snapshot, threshold=config.pf.free_threshold, obstacle_share_max=config.pf.obstacle_share_max)
    with Store(directory) as store:
        store.save(
            "map",
            {"agent_ids": [f"r{i + 1}" for i in range(6)], "steps": result.move_rounds, "scans": snapshot.n_scans},
            arrays={
                "map/grid": grid,
                "pf/u": snapshot.u,
                "pf/estimated": snapshot.estimated,
                "pf/obstacle_evidence": snapshot.obstacle_evidence,
                "pf/visited": snapshot.visited,
            },
        )


def test_plan_on_the_explored_map_beside_the_true_one(tmp_path: Path) -> None:
    state = tmp_path / "state"
    write_state(state, steps=20)
    done = corridor("plan", "--state", str(state), "--type", "large", "--json")
    assert done.returncode == 0, done.stderr
    summary = last_json(done.stdout)
    assert summary["failure"] is None and summary["agent_type"] == "large"
    assert summary["an_m2"]["explored"] < summary["an_m2"]["true"]
    shrink = summary["shrink"]
    assert shrink["shrink_sensing_m2"] > 0 and shrink["shrink_map_m2"] > 0
    for mode in ("safe", "fast"):
        explored, true = summary[mode], summary["true"][mode]
        assert explored["length_m"] > 0 and true["length_m"] > 0 and explored["execution_time_s"] > 0
    # the true map's AN holds the explored one: its fast (visibility) path is no longer; the safe
    # path follows the centreline, which moves when the AN grows, so it has no such bound
    assert summary["true"]["fast"]["length_m"] <= summary["fast"]["length_m"] + 1e-6
    assert summary["state"]["steps"] == 20


def test_plan_state_bad_input(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    done = corridor("plan", "--state", str(empty))
    assert done.returncode == 2 and "no host state" in done.stderr
    state = tmp_path / "state"
    write_state(state, steps=2)
    done = corridor("plan", "--state", str(state), "--map", "rooms")
    assert done.returncode == 2 and "give the map the host explored" in done.stderr
    done = corridor("plan", "--state", str(state), "--type", "huge")
    assert done.returncode == 2 and "not a known agent type" in done.stderr
