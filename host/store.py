"""Persistence of the host's state (DESIGN §3.8): SQLite in WAL mode plus array snapshots.

Layout of a state directory:

    state.db        SQLite (journal_mode=WAL, synchronous=NORMAL): `documents` (name → JSON, or
                    msgpack for the mission snapshot, which a busy host writes several times a
                    second: 12× faster to encode than JSON, measured on a 300-agent snapshot; with a
                    version per write), `arrays` (name → one .npy blob per array) and `history`
                    (the executed windows of the mission, appended row by row, never rewritten)
    (WAL files)     state.db-wal / state.db-shm while the host runs

Writes are transactions: a document and the arrays it refers to are committed together, so a host
killed with SIGKILL at any instant restarts from the last committed state (WAL recovers committed
transactions on open). Readers get exactly what a writer committed, never a partial update.

Error handling: a state directory that cannot be created or a database that is not corridor's
raises StoreError naming the path. `check_state_dir` (run by the CLI before anything starts) checks
a directory fully on open: writable, SQLite header, integrity check, schema, documents, epoch.

A finished run (`mark_finished`, at the end of a run that was not interrupted) is kept as a record:
the next host on the directory moves it to `finished/<UTC time>/` (`archive_finished`) and starts
a new run.
"""

from __future__ import annotations

import io
import json
import math
import os
import sqlite3
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

from corridor.traffic.occupancy import Reservation

SCHEMA = 1


class StoreError(RuntimeError):
    pass


def decode_document(body: bytes | str) -> Any:
    """A stored document: msgpack (a BLOB: the mission snapshot, written every core turn) or JSON
    (text: the other documents, and snapshots of earlier versions)."""
    if isinstance(body, bytes):
        return msgpack.unpackb(body, raw=False)
    return json.loads(body)


class Store:
    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.directory / "state.db", isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS documents"
                " (name TEXT PRIMARY KEY, version INTEGER, saved_ns INTEGER, body TEXT)"
            )
            self._db.execute("CREATE TABLE IF NOT EXISTS arrays (name TEXT PRIMARY KEY, body BLOB)")
            self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS history"
                " (seq INTEGER PRIMARY KEY, segment_id TEXT, agent_id TEXT, plan_id TEXT, t_in_s REAL, t_out_s REAL)"
            )
            self._db.execute(  # issue 11: finished tasks that left the core's bounded book
                "CREATE TABLE IF NOT EXISTS task_archive (task_id TEXT PRIMARY KEY, state TEXT, body TEXT)"
            )
            row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
            if row is None:
                self._db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA),))
            elif row[0] != str(SCHEMA):
                raise StoreError(f"state {str(self.directory)!r} has schema {row[0]}, this build reads {SCHEMA}")
        except (OSError, sqlite3.Error) as error:
            raise StoreError(f"cannot open state directory {str(self.directory)!r}: {error}") from None

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def save(self, name: str, document: Any, *, arrays: Mapping[str, NDArray[Any]] | None = None) -> int:
        """Commit one JSON document (and arrays) atomically; returns the document's new version."""
        body = json.dumps(document, allow_nan=True)
        try:
            self._db.execute("BEGIN IMMEDIATE")
            row = self._db.execute("SELECT version FROM documents WHERE name=?", (name,)).fetchone()
            version = 1 if row is None else int(row[0]) + 1
            self._db.execute(
                "INSERT OR REPLACE INTO documents VALUES (?, ?, ?, ?)", (name, version, time.time_ns(), body)
            )
            for array_name, array in (arrays or {}).items():
                buffer = io.BytesIO()
                np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
                self._db.execute("INSERT OR REPLACE INTO arrays VALUES (?, ?)", (array_name, buffer.getvalue()))
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        return version

    def save_mission(self, name: str, document: Any | None, history: Sequence[Reservation]) -> None:
        """One transaction: the snapshot `document` (None: unchanged) and the executed windows
        appended to `history` (a finite t_out; ∞ stored as NULL)."""
        try:
            self._db.execute("BEGIN IMMEDIATE")
            if document is not None:
                row = self._db.execute("SELECT version FROM documents WHERE name=?", (name,)).fetchone()
                version = 1 if row is None else int(row[0]) + 1
                self._db.execute(
                    "INSERT OR REPLACE INTO documents VALUES (?, ?, ?, ?)",
                    (name, version, time.time_ns(), msgpack.packb(document, use_bin_type=True)),
                )
            self._db.executemany(
                "INSERT INTO history (segment_id, agent_id, plan_id, t_in_s, t_out_s) VALUES (?, ?, ?, ?, ?)",
                [
                    (str(r.segment_id), r.agent_id, r.plan_id, r.t_in_s, None if math.isinf(r.t_out_s) else r.t_out_s)
                    for r in history
                ],
            )
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def archive_tasks(self, tasks: Sequence[Mapping[str, Any]]) -> None:
        """Append finished tasks (their documents) to the task archive (append only)."""
        self._db.executemany(
            "INSERT OR REPLACE INTO task_archive VALUES (?, ?, ?)",
            [(str(t["task_id"]), str(t["state"]), json.dumps(t, allow_nan=True)) for t in tasks],
        )

    def trim(self, *, history_before_s: float | None = None, archive_keep: int | None = None) -> None:
        """A service that runs for days stays flat: executed windows that ended before
        `history_before_s` (validated already) and all but the newest `archive_keep` archived tasks
        are deleted (SQLite reuses their pages)."""
        if history_before_s is not None:
            self._db.execute("DELETE FROM history WHERE t_out_s IS NOT NULL AND t_out_s < ?", (history_before_s,))
        if archive_keep is not None:
            self._db.execute(
                "DELETE FROM task_archive WHERE rowid NOT IN"
                " (SELECT rowid FROM task_archive ORDER BY rowid DESC LIMIT ?)",
                (archive_keep,),
            )

    def archived_task(self, task_id: str) -> dict[str, Any] | None:
        row = self._db.execute("SELECT body FROM task_archive WHERE task_id=?", (task_id,)).fetchone()
        return None if row is None else dict(json.loads(row[0]))

    def load_history(self) -> list[Reservation]:
        rows = self._db.execute("SELECT segment_id, agent_id, plan_id, t_in_s, t_out_s FROM history ORDER BY seq")
        return [
            Reservation(
                segment_id=s, agent_id=a, plan_id=p, t_in_s=float(t0), t_out_s=math.inf if t1 is None else float(t1)
            )
            for s, a, p, t0, t1 in rows
        ]

    def load(self, name: str) -> Any | None:
        row = self._db.execute("SELECT body FROM documents WHERE name=?", (name,)).fetchone()
        return None if row is None else decode_document(row[0])

    def version(self, name: str) -> int:
        row = self._db.execute("SELECT version FROM documents WHERE name=?", (name,)).fetchone()
        return 0 if row is None else int(row[0])

    def load_array(self, name: str) -> NDArray[Any] | None:
        row = self._db.execute("SELECT body FROM arrays WHERE name=?", (name,)).fetchone()
        if row is None:
            return None
        array: NDArray[Any] = np.load(io.BytesIO(row[0]), allow_pickle=False)
        return array


# -- checks on open (issue 10) ------------------------------------------------------------------
# Kept apart from the Store class: `check_state_dir` runs before the host starts anything, reads
# only, and turns every problem into one StoreError line (the CLI exits 2); `mark_finished` and
# `archive_finished` keep a finished run as a record and let a new run start.

SQLITE_HEADER = b"SQLite format 3\x00"
FINISHED_KEY = "finished_ns"
RECORDS_DIR = "finished"  # <state dir>/finished/<UTC time>/state.db: runs that ended
MAX_EPOCH_SKEW_NS = 60 * 10**9  # a mission epoch may be this far in the future (clock skew)
STATE_FILES = ("state.db", "state.db-wal", "state.db-shm")


@dataclass(frozen=True, slots=True, kw_only=True)
class StateCheck:
    directory: Path
    fresh: bool  # no state yet: a new run
    resumable: bool  # holds a mission to resume
    finished: bool  # holds a finished run (archive it, then start a new one)


def _check_writable(directory: Path) -> None:
    if not os.access(directory, os.W_OK | os.X_OK):
        raise StoreError(f"state directory {str(directory)!r} is not writable")
    try:
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=directory)
        os.close(fd)
        os.unlink(probe)
    except OSError as error:
        raise StoreError(f"state directory {str(directory)!r} is not writable: {error.strerror}") from None


def _check_documents(db: sqlite3.Connection, where: str, now_ns: int) -> tuple[bool, bool]:
    """(holds a mission, finished); raises StoreError on anything inconsistent."""
    tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    missing = {"documents", "arrays", "meta"} - tables
    if missing:
        raise StoreError(f"{where} is not a corridor state (no table {sorted(missing)[0]!r})")
    meta = dict(db.execute("SELECT key, value FROM meta").fetchall())
    if meta.get("schema") != str(SCHEMA):
        raise StoreError(f"{where} has schema {meta.get('schema')!r}, this build reads {SCHEMA}")
    documents: dict[str, Any] = {}
    for name, body in db.execute("SELECT name, body FROM documents"):
        try:
            documents[name] = decode_document(body)
        except (TypeError, ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
            what = "msgpack" if isinstance(body, bytes) else "JSON"
            raise StoreError(f"{where}: document {name!r} is not valid {what}") from None
    mission = documents.get("mission")
    if mission is not None:
        if not isinstance(mission, dict) or not {"epoch_ns", "table", "dispatcher"} <= set(mission):
            raise StoreError(f"{where}: the mission document lacks epoch_ns, table or dispatcher")
        epoch = mission["epoch_ns"]
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch <= 0:
            raise StoreError(f"{where}: the mission epoch {epoch!r} is not a time")
        if epoch > now_ns + MAX_EPOCH_SKEW_NS:
            ahead_s = (epoch - now_ns) * 1e-9
            raise StoreError(f"{where}: the mission epoch is {ahead_s:.0f} s in the future (clock or file wrong)")
        map_doc = documents.get("map")
        if not isinstance(map_doc, dict) or not isinstance(map_doc.get("agent_ids"), list):
            raise StoreError(f"{where}: a mission without its map document (agent_ids)")
        row = db.execute("SELECT body FROM arrays WHERE name='map/grid'").fetchone()
        if row is None:
            raise StoreError(f"{where}: a mission without its map grid")
        try:
            grid = np.load(io.BytesIO(row[0]), allow_pickle=False)
        except (OSError, ValueError) as error:
            raise StoreError(f"{where}: the map grid is unreadable ({error})") from None
        if grid.ndim != 2 or grid.size == 0:
            raise StoreError(f"{where}: the map grid has shape {grid.shape}")
    return mission is not None, FINISHED_KEY in meta


def check_state_dir(directory: str | Path, *, now_ns: int | None = None) -> StateCheck:
    """Check a state directory before anything opens it for writing; read-only on the database.

    Checks: the path is a directory (or can be one), writable; `state.db`, if present, is a SQLite
    file (header), passes `PRAGMA integrity_check`, has corridor's tables and schema version, every
    document is JSON, a mission has its epoch (not in the future), its map document and grid.

    Error handling: raises StoreError with one line naming the path and the problem.
    """
    path = Path(directory)
    now = time.time_ns() if now_ns is None else now_ns
    if path.exists() and not path.is_dir():
        raise StoreError(f"state directory {str(path)!r} is not a directory")
    if not path.exists():
        parent = path.parent if str(path.parent) else Path(".")
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise StoreError(f"state directory {str(path)!r} cannot be created: {str(parent)!r} is not a directory")
        _check_writable(parent)
        return StateCheck(directory=path, fresh=True, resumable=False, finished=False)
    _check_writable(path)
    db_path = path / "state.db"
    where = f"state {str(db_path)!r}"
    if not db_path.exists():
        return StateCheck(directory=path, fresh=True, resumable=False, finished=False)
    if not db_path.is_file():
        raise StoreError(f"{where} is not a file")
    with db_path.open("rb") as handle:
        header = handle.read(len(SQLITE_HEADER))
    if header != SQLITE_HEADER:
        size = db_path.stat().st_size
        raise StoreError(f"{where} is not a SQLite database ({size} bytes{', empty' if size == 0 else ''})")
    try:
        db = sqlite3.connect(db_path, isolation_level=None)
        try:
            verdict = [row[0] for row in db.execute("PRAGMA integrity_check(5)")]
            if verdict != ["ok"]:
                raise StoreError(f"{where} fails its integrity check: {str(verdict[0])[:200]}")
            resumable, finished = _check_documents(db, where, now)
        finally:
            db.close()
    except sqlite3.Error as error:
        raise StoreError(f"{where} is unreadable: {error}") from None
    return StateCheck(directory=path, fresh=False, resumable=resumable and not finished, finished=finished)


def archive_finished(directory: str | Path, *, now_ns: int | None = None) -> Path:
    """Move a finished run's database into `<directory>/finished/<UTC time>/` (kept as a record);
    the directory is then empty of state and a new run starts. Returns the record's directory."""
    path = Path(directory)
    now = time.time_ns() if now_ns is None else now_ns
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now // 10**9))
    record = path / RECORDS_DIR / stamp
    suffix = 1
    while record.exists():
        suffix += 1
        record = path / RECORDS_DIR / f"{stamp}-{suffix}"
    try:
        record.mkdir(parents=True)
        for name in STATE_FILES:
            if (path / name).exists():
                os.replace(path / name, record / name)
    except OSError as error:
        raise StoreError(f"cannot keep the finished run in {str(record)!r}: {error}") from None
    return record


def mark_finished(store: Store) -> None:
    """Record that the run ended (done or failed, not interrupted): the next host on this directory
    keeps it as a record and starts a new run instead of resuming it."""
    store._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (FINISHED_KEY, str(time.time_ns())))
