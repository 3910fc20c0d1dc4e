"""host.store checks on open (issue 10): every bad state directory is one StoreError line, and
nothing in it is overwritten; a finished run is kept as a record."""

from __future__ import annotations

import os
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest

from corridor.host.store import Store, StoreError, archive_finished, check_state_dir, mark_finished


def make_state(directory: Path, *, epoch_ns: int | None = None) -> Path:
    with Store(directory) as store:
        store.save("map", {"agent_ids": ["r1"], "steps": 1, "scans": 2}, arrays={"map/grid": np.ones((4, 5))})
        store.save("mission", {"epoch_ns": epoch_ns or time.time_ns(), "table": {}, "dispatcher": {}})
    return directory / "state.db"


def test_fresh_and_resumable(tmp_path: Path) -> None:
    assert check_state_dir(tmp_path / "new" / "deeper").fresh
    make_state(tmp_path / "s")
    checked = check_state_dir(tmp_path / "s")
    assert checked.resumable and not checked.finished


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda db: db.write_bytes(b""), r"not a SQLite database \(0 bytes, empty\)"),
        (lambda db: db.write_bytes(b"\0" * 8192), "not a SQLite database"),
        (lambda db: db.write_bytes(b"hello, not a database at all" * 100), "not a SQLite database"),
        (lambda db: db.write_bytes(db.read_bytes()[:4096 + 100]), "integrity|unreadable|malformed"),
    ],
)
def test_damaged_files_are_one_line(tmp_path: Path, damage: object, message: str) -> None:
    db = make_state(tmp_path / "s")
    for extra in ("state.db-wal", "state.db-shm"):
        (tmp_path / "s" / extra).unlink(missing_ok=True)
    damage(db)  # type: ignore[operator]
    before = db.read_bytes()
    with pytest.raises(StoreError, match=message) as raised:
        check_state_dir(tmp_path / "s")
    assert "\n" not in str(raised.value)
    assert db.read_bytes() == before  # nothing overwritten


def test_corrupted_pages_fail_the_integrity_check(tmp_path: Path) -> None:
    db = make_state(tmp_path / "s")
    with Store(tmp_path / "s") as store:  # enough pages that a page in the middle holds table data
        for i in range(200):
            store.save(f"doc{i}", {"payload": "x" * 2000})
    con = sqlite3.connect(db)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()
    raw = bytearray(db.read_bytes())
    page = 4096
    for offset in range(3 * page, len(raw) - page, 7 * page):
        raw[offset + 8 : offset + 200] = os.urandom(192)
    db.write_bytes(bytes(raw))
    with pytest.raises(StoreError, match="integrity|unreadable|malformed|not valid JSON"):
        check_state_dir(tmp_path / "s")


def test_wrong_schema_bad_documents_future_epoch(tmp_path: Path) -> None:
    db = make_state(tmp_path / "a")
    con = sqlite3.connect(db)
    con.execute("UPDATE meta SET value='99' WHERE key='schema'")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match="schema '99'"):
        check_state_dir(tmp_path / "a")

    db = make_state(tmp_path / "b")
    con = sqlite3.connect(db)
    con.execute("UPDATE documents SET body='{not json' WHERE name='mission'")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match="not valid JSON"):
        check_state_dir(tmp_path / "b")

    make_state(tmp_path / "c", epoch_ns=time.time_ns() + 3600 * 10**9)
    with pytest.raises(StoreError, match="in the future"):
        check_state_dir(tmp_path / "c")

    with Store(tmp_path / "d") as store:
        store.save("mission", {"epoch_ns": time.time_ns()})
    with pytest.raises(StoreError, match="lacks epoch_ns, table or dispatcher"):
        check_state_dir(tmp_path / "d")

    (tmp_path / "e").write_text("a file")
    with pytest.raises(StoreError, match="not a directory"):
        check_state_dir(tmp_path / "e")


def test_read_only_directory(tmp_path: Path) -> None:
    """A directory the host cannot write to is found on open, not at the first write. Root writes
    through permission bits, so as root a filesystem that refuses new files (sysfs) stands in."""
    if os.geteuid() == 0:
        with pytest.raises(StoreError, match="not writable"):
            check_state_dir(Path("/sys/kernel/corridor-state"))
        return
    make_state(tmp_path / "s")
    (tmp_path / "s").chmod(0o500)
    try:
        with pytest.raises(StoreError, match="not writable"):
            check_state_dir(tmp_path / "s")
    finally:
        (tmp_path / "s").chmod(0o700)


def test_finished_run_is_kept_and_a_new_one_starts(tmp_path: Path) -> None:
    make_state(tmp_path / "s")
    with Store(tmp_path / "s") as store:
        mark_finished(store)
    checked = check_state_dir(tmp_path / "s")
    assert checked.finished and not checked.resumable
    record = archive_finished(tmp_path / "s")
    assert record.parent == tmp_path / "s" / "finished"
    assert check_state_dir(tmp_path / "s").fresh
    with Store(record) as kept:
        assert kept.load("map") == {"agent_ids": ["r1"], "steps": 1, "scans": 2}
