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
