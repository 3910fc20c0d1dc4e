"""Persistence of the host's state (DESIGN §3.8): SQLite in WAL mode plus array snapshots.

Layout of a state directory:

    state.db        SQLite (journal_mode=WAL, synchronous=NORMAL): `documents` (name → JSON, with a
                    version per write), `arrays` (name → one .npy blob per array) and `history`
                    (the executed windows of the mission, appended row by row, never rewritten)
    (WAL files)     state.db-wal / state.db-shm while the host runs

Writes are transactions: a document and the arrays it refers to are committed together, so a host
killed with SIGKILL at any instant restarts from the last committed state (WAL recovers committed
transactions on open). Readers get exactly what a writer committed, never a partial update.

Error handling: a state directory that cannot be created or a database that is not corridor's
raises StoreError naming the path.
"""

from __future__ import annotations

import io
import json
import math
import sqlite3
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.occupancy import Reservation

SCHEMA = 1


class StoreError(RuntimeError):
    pass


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
                    (name, version, time.time_ns(), json.dumps(document, allow_nan=True)),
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
        return None if row is None else json.loads(row[0])

    def version(self, name: str) -> int:
        row = self._db.execute("SELECT version FROM documents WHERE name=?", (name,)).fetchone()
        return 0 if row is None else int(row[0])

    def load_array(self, name: str) -> NDArray[Any] | None:
        row = self._db.execute("SELECT body FROM arrays WHERE name=?", (name,)).fetchone()
        if row is None:
            return None
        array: NDArray[Any] = np.load(io.BytesIO(row[0]), allow_pickle=False)
        return array
