"""host.store: atomic documents + arrays in SQLite WAL, surviving a reopen."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from corridor.host.store import Store, StoreError


def test_round_trip_and_versions(tmp_path: Path) -> None:
    grid = np.arange(12, dtype=np.float32).reshape(3, 4)
    with Store(tmp_path / "s") as store:
        assert store.load("missions") is None
        assert store.save("missions", {"done": 1}, arrays={"pf/u": grid}) == 1
        assert store.save("missions", {"done": 2}) == 2
    with Store(tmp_path / "s") as store:
        assert store.load("missions") == {"done": 2}
        assert store.version("missions") == 2
        loaded = store.load_array("pf/u")
        assert loaded is not None and loaded.dtype == np.float32
        np.testing.assert_array_equal(loaded, grid)
        assert store.load_array("nope") is None
        mode = store._db.execute("PRAGMA journal_mode").fetchone()[0]
        assert mode == "wal"


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    with Store(tmp_path) as store:
        store.save("a", {"x": 1})
        with pytest.raises(TypeError):
            store.save("a", {"x": object()})
        assert store.load("a") == {"x": 1}
        assert store.version("a") == 1


def test_foreign_schema_is_refused(tmp_path: Path) -> None:
    Store(tmp_path).close()
    db = sqlite3.connect(tmp_path / "state.db")
    db.execute("UPDATE meta SET value='99' WHERE key='schema'")
    db.commit()
    db.close()
    with pytest.raises(StoreError, match="schema 99"):
        Store(tmp_path)


def test_mission_history_is_appended_not_rewritten(tmp_path: Path) -> None:
    import math

    from corridor.traffic.occupancy import Reservation

    rows = [
        Reservation(segment_id="a/0", agent_id="r1", plan_id="r1.p1", t_in_s=0.0, t_out_s=1.5),
        Reservation(segment_id="dock:1", agent_id="r1", plan_id="r1.p1", t_in_s=1.5, t_out_s=math.inf),
    ]
    with Store(tmp_path / "s") as store:
        store.save_mission("mission", {"v": 1}, rows[:1])
        store.save_mission("mission", None, rows[1:])  # history only: the snapshot stays as it was
        assert store.load("mission") == {"v": 1} and store.version("mission") == 1
    with Store(tmp_path / "s") as store:
        assert store.load_history() == rows
        count = store._db.execute("SELECT COUNT(*) FROM history").fetchone()[0]
        assert count == 2


def test_the_mission_snapshot_is_msgpack_and_a_json_one_still_loads(tmp_path: Path) -> None:
    # a 300-agent snapshot took the core 0.5 s to write as JSON every turn; msgpack is 12x faster
    import math

    document = {"epoch_ns": 1_700_000_000_000_000_000, "x": [1.5, math.inf, -math.inf], "nan": math.nan,
                "name": "dock:3", "nested": {"a": [[1, "s", None]]}}  # fmt: skip
    with Store(tmp_path / "s") as store:
        store.save_mission("mission", document, [])
        loaded = store.load("mission")
        assert loaded["x"] == [1.5, math.inf, -math.inf] and math.isnan(loaded["nan"])
        assert {k: v for k, v in loaded.items() if k != "nan"} == {k: v for k, v in document.items() if k != "nan"}
    db = sqlite3.connect(tmp_path / "s" / "state.db")
    (body,) = db.execute("SELECT body FROM documents WHERE name='mission'").fetchone()
    assert isinstance(body, bytes)
    db.execute("UPDATE documents SET body=? WHERE name='mission'", ('{"epoch_ns": 5, "v": [NaN, Infinity]}',))
    db.commit()
    db.close()
    with Store(tmp_path / "s") as store:  # a state directory written by an earlier version
        old = store.load("mission")
        assert old["epoch_ns"] == 5 and math.isnan(old["v"][0]) and old["v"][1] == math.inf


def test_a_dispatcher_snapshot_round_trips_its_random_state_through_msgpack() -> None:
    import msgpack

    from corridor.maps import load_workspace
    from corridor.traffic.controller import TrafficController, build_layout
    from corridor.traffic.dispatcher import MissionParams
    workspace = load_workspace("hall")
    grid = np.where(workspace.free, 1, -1).astype(np.int8)
    layout = build_layout(grid, resolution_m=workspace.resolution_m, robot_radius_m=0.25, navigation_error_m=0.1,
                          segment_length_m=1.0, n_agents=2)  # fmt: skip
    ids = ["r1", "r2"]
    core = TrafficController(layout=layout, agent_ids=ids, params=MissionParams(missions_per_agent=1, seed=3),
                             robot_radius_m=0.25)  # fmt: skip
    document = msgpack.unpackb(msgpack.packb(core.dispatcher.export(), use_bin_type=True), raw=False)
    other = TrafficController(layout=layout, agent_ids=ids, params=MissionParams(missions_per_agent=1, seed=9),
                              robot_radius_m=0.25)  # fmt: skip
    other.dispatcher.restore(document)
    assert other.dispatcher.rng.random() == core.dispatcher.rng.random()
