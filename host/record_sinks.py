"""Where a recording goes: its `.rrd` file (rotated on a long run) and the live viewers.

A host that runs for days cannot grow one `.rrd` file forever, and a user wants to watch it while
it runs. `RecordingSinks` stands where `host.recorder` and `host.record_traffic` /
`host.record_planning` used to hold a `rr.RecordingStream`: it has the same `log`, `set_time`,
`reset_time`, `send_blueprint`, `flush`, `disconnect` and fans every call out to

- the file stream: one `rr.RecordingStream` with a `FileSink`. With a `Rotation` it is replaced by
  a new stream on `<stem>.0001.rrd`, `<stem>.0002.rrd`, ... when the file reaches `max_bytes` or
  `max_age_s` (checked at each flush, so a file overshoots by at most one flush interval), and
  `keep` deletes the oldest files of the set beyond that many. Every new file is viewable on its
  own: it starts with the default blueprint, every static entity logged so far (true map, AN,
  roadmaps, lanes, docks, legends) and the latest value of every temporal entity at its own time
  (explored map, agents, plans, reservations, metrics), then goes on with new data. A file is only
  rotated once it holds at least as much new data as that copy (`size >= 2 × size after the copy`),
  so a huge map under a small `max_bytes` cannot make a new file at every flush. A closed file gets
  its footer at once and is compacted (`rerun rrd optimize`) on a worker thread, so the host loop
  never waits for it. All files of a run share one recording id: opened together
  (`rerun runs/host*.rrd`) they are one recording again. With rotation an existing set is never
  overwritten: a run that finds `FILE` or `<stem>.NNNN.rrd` continues at the next free number.
- the live stream (when asked): a second `rr.RecordingStream` with a gRPC server on 127.0.0.1
  (`serve_port`; it keeps up to `serve_memory` of history for late viewers, oldest dropped first,
  static data never) and/or a gRPC client to a running viewer (`connect_url`). It is separate
  from the file stream so that rotating the file never restarts the server (a viewer stays
  connected), and a live sink that fails mid-run is dropped with a warning while the file recording
  goes on (the price: what is logged is serialised twice). A gRPC client whose viewer is closed
  fails at its next flush ("connection severed") and never reconnects (rerun-sdk 0.41): without
  this, closing the viewer would stop the host. A viewer that comes and goes should connect to the
  server (`serve_port`) instead.

Rerun's time is per thread and per stream: `set_time` is remembered per thread and applied again
to a new file stream on that thread's next `log`.

`WebViewer` serves rerun's web viewer on 127.0.0.1 for the live gRPC server: the `rerun` CLI
(`rerun --serve-web --bind 127.0.0.1`) in a child process, because `rr.serve_web_viewer` of
rerun-sdk 0.41 binds every interface and cannot be stopped.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import importlib.util
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun as rr

__all__ = [
    "LogTarget",
    "RecorderError",
    "RecordingSinks",
    "Rotation",
    "WebViewer",
    "compact_file",
    "recording_files",
    "rerun_binary",
    "rerun_cli",
    "rotated_path",
]

log = logging.getLogger(__name__)

DEFAULT_SERVE_MEMORY = "1GiB"


class RecorderError(Exception):
    """A recording that cannot start or go on: a port in use, a viewer not reachable, bad options."""


@dataclass(frozen=True)
class Rotation:
    """When the file of a recording is closed and the next one started (None: never for that
    reason), and how many files of the set are kept (None: all)."""

    max_bytes: int | None = None
    max_age_s: float | None = None
    keep: int | None = None

    def __post_init__(self) -> None:
        if self.max_bytes is not None and self.max_bytes <= 0:
            raise ValueError(f"rotation size must be positive, got {self.max_bytes} bytes")
        if self.max_age_s is not None and not self.max_age_s > 0:
            raise ValueError(f"rotation age must be positive, got {self.max_age_s} s")
        if self.keep is not None and self.keep < 1:
            raise ValueError(f"at least one recording file must be kept, got {self.keep}")

    @property
    def enabled(self) -> bool:
        return self.max_bytes is not None or self.max_age_s is not None


def rotated_path(base: str | Path, index: int) -> Path:
    """File `index` of the set of `base`: 0 is `base` itself, then `<stem>.0001.rrd`, ..."""
    base = Path(base)
    return base if index == 0 else base.with_name(f"{base.stem}.{index:04d}{base.suffix}")


def _index_of(base: Path, candidate: Path) -> int | None:
    if candidate.name == base.name:
        return 0
    match = re.fullmatch(re.escape(base.stem) + r"\.(\d{4,})" + re.escape(base.suffix), candidate.name)
    return int(match.group(1)) if match else None


def recording_files(base: str | Path) -> list[Path]:
    """The existing files of the set of `base` (itself and its numbered siblings), oldest first."""
    base = Path(base)
    if not base.parent.is_dir():
        return []
    found = [(i, p) for p in base.parent.iterdir() if (i := _index_of(base, p)) is not None and p.is_file()]
    return [p for _, p in sorted(found)]


def rerun_cli() -> str | None:
    """The `rerun` executable beside this Python (the venv's), else the one on PATH."""
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.exists() else shutil.which("rerun")


def rerun_binary() -> str | None:
    """The `rerun` executable itself (rerun_cli's, which the `rerun` script runs as a child): a
    process started from it is the viewer, so stopping it stops the viewer."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).with_name("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    return rerun_cli()


def _rerun_env() -> dict[str, str]:
    return dict(os.environ, RERUN_ANALYTICS="0")


def compact_file(path: str | Path) -> None:
    """Rewrite the file with fewer, larger chunks (`rerun rrd optimize`); keeps it if that fails."""
    binary = rerun_cli()
    if binary is None or not Path(path).exists():
        return
    tmp = f"{path}.compact.rrd"
    try:
        done = subprocess.run(
            [binary, "rrd", "optimize", str(path), "-o", tmp], capture_output=True, timeout=120, env=_rerun_env(),
            check=False,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        done = None
    if done is not None and done.returncode == 0 and Path(tmp).exists() and Path(tmp).stat().st_size > 0:
        os.replace(tmp, path)
    else:
        Path(tmp).unlink(missing_ok=True)


Times = tuple[tuple[str, dict[str, Any]], ...]  # a thread's timelines and their values at a log call


def _key(entity_path: str, entities: tuple[Any, ...]) -> tuple[str, tuple[str, ...]]:
    return entity_path, tuple(type(e).__name__ for e in entities)


class RecordingSinks:
    """One recording fanned out to its file (optionally rotated) and its live sinks; see the module
    docstring. Thread-safe: the host logs from its event loop and from its traffic-core thread."""

    def __init__(
        self,
        application_id: str,
        recording_id: str,
        *,
        path: str | Path | None,
        rotation: Rotation | None = None,
        serve_port: int | None = None,
        serve_memory: str = DEFAULT_SERVE_MEMORY,
        connect_url: str | None = None,
        compact: bool = True,
        batcher_config: Callable[[], rr.ChunkBatcherConfig] | None = None,
    ) -> None:
        self.application_id = application_id
        self.recording_id = recording_id
        self.base = Path(path) if path is not None else None
        self.rotation = rotation if rotation is not None and rotation.enabled else None
        if rotation is not None and rotation.enabled and self.base is None:
            raise RecorderError("rotation needs a recording file")
        self.compact = compact
        self._batcher = batcher_config
        self._lock = threading.RLock()
        self._local = threading.local()
        self._generation = 0
        self._static: dict[tuple[str, tuple[str, ...]], tuple[str, tuple[Any, ...]]] = {}
        self._latest: dict[tuple[str, tuple[str, ...]], tuple[Times, str, tuple[Any, ...]]] = {}
        self._blueprint: tuple[Any, bool, bool] | None = None
        self._worker: concurrent.futures.ThreadPoolExecutor | None = None
        self._pending: list[concurrent.futures.Future[None]] = []
        self.files: list[Path] = []  # every file this recording has written, in order
        self.deleted: list[Path] = []  # the ones `keep` removed since
        self.serve_uri: str | None = None
        self._closed = False

        live_sinks: list[rr.GrpcServerSink | rr.GrpcSink] = []
        if serve_port is not None:
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=serve_port, server_memory_limit=serve_memory)
            self.serve_uri = server.uri
            live_sinks.append(server)
        if connect_url is not None:
            live_sinks.append(rr.GrpcSink(connect_url))
        if self.base is None and not live_sinks:
            raise RecorderError("a recorder needs a file path, a serve port or a viewer URL")

        self._index = 0
        if self.rotation is not None:
            assert self.base is not None
            existing = [i for p in recording_files(self.base) if (i := _index_of(self.base, p)) is not None]
            self._index = max(existing) + 1 if existing else 0
        self._file: rr.RecordingStream | None = None
        self._live: rr.RecordingStream | None = None
        if live_sinks:
            # a stream of its own: a failing live sink never stops the file, rotating never restarts the server
            self._live = self._stream()
            try:
                self._live.set_sinks(*live_sinks)
                self._live.flush(timeout_sec=10.0)  # a server that cannot listen fails here
            except (RuntimeError, ValueError) as error:
                self._live.disconnect()
                raise RecorderError(f"the live recording cannot start: {error}") from None
        if self.base is not None:
            self._file = self._open_file(self._current_target())
        self._opened_at = time.monotonic()
        self._opened_size = 0

    # -- streams ---------------------------------------------------------------------------------
    def _stream(self) -> rr.RecordingStream:
        return rr.RecordingStream(
            self.application_id, recording_id=self.recording_id,
            batcher_config=self._batcher() if self._batcher is not None else None,
        )  # fmt: skip

    def _current_target(self) -> Path:
        assert self.base is not None
        return rotated_path(self.base, self._index)

    def _open_file(self, target: Path) -> rr.RecordingStream:
        target.parent.mkdir(parents=True, exist_ok=True)
        stream = self._stream()
        stream.set_sinks(rr.FileSink(str(target)))
        self.files.append(target)
        return stream

    def _streams(self) -> list[rr.RecordingStream]:
        return [s for s in (self._file, self._live) if s is not None]

    @property
    def live(self) -> bool:
        """Whether the recording still streams live (False without live sinks or once they failed)."""
        return self._live is not None

    def next_path(self) -> Path | None:
        """The file a rotation would start now (None without a file)."""
        return rotated_path(self.base, self._index + 1) if self.base is not None else None

    @property
    def current_path(self) -> Path | None:
        """The file being written now (None when only live)."""
        return self.files[-1] if self._file is not None and self.files else None

    # -- the RecordingStream interface -----------------------------------------------------------
    def _times(self) -> dict[str, dict[str, Any]]:
        times: dict[str, dict[str, Any]] | None = getattr(self._local, "times", None)
        if times is None:
            times = {}
            self._local.times = times
        return times

    def set_time(self, timeline: str, **time_kwargs: Any) -> None:
        with self._lock:
            self._times()[timeline] = dict(time_kwargs)
            for stream in self._streams():
                stream.set_time(timeline, **time_kwargs)

    def reset_time(self) -> None:
        with self._lock:
            self._times().clear()
            for stream in self._streams():
                stream.reset_time()

    def log(self, entity_path: str, entity: Any, *extra: Any, static: bool = False) -> None:
        entities = (entity, *extra)
        with self._lock:
            if getattr(self._local, "generation", -1) != self._generation:
                # a new file stream since this thread last logged: give it this thread's time
                for stream in self._streams():
                    stream.reset_time()
                    for timeline, kwargs in self._times().items():
                        stream.set_time(timeline, **kwargs)
                self._local.generation = self._generation
            for stream in self._streams():
                stream.log(entity_path, *entities, static=static)
            if self.rotation is not None:
                key = _key(entity_path, entities)
                if static:
                    self._static[key] = (entity_path, entities)
                    self._latest.pop(key, None)
                else:
                    times = tuple((t, dict(kw)) for t, kw in self._times().items())
                    self._latest[key] = (times, entity_path, entities)

    def send_blueprint(self, blueprint: Any, *, make_active: bool = True, make_default: bool = True) -> None:
        with self._lock:
            self._blueprint = (blueprint, make_active, make_default)
            for stream in self._streams():
                stream.send_blueprint(blueprint, make_active=make_active, make_default=make_default)

    def flush(self, *, timeout_sec: float = 1e38) -> None:
        with self._lock:
            if self._file is not None:
                self._file.flush(timeout_sec=timeout_sec)
            if self._live is not None:
                try:
                    self._live.flush(timeout_sec=min(timeout_sec, 10.0))
                except RuntimeError as error:
                    self._drop_live(error)

    def _drop_live(self, error: Exception) -> None:
        assert self._live is not None
        where = self.serve_uri or "the viewer"
        if self._file is not None:
            log.warning("rerun: live streaming to %s stopped (%s); the file recording goes on", where, error)
        else:
            log.warning("rerun: live streaming to %s stopped (%s); nothing is recorded any more", where, error)
        live, self._live = self._live, None
        try:
            live.disconnect()
        except RuntimeError:
            pass

    # -- rotation --------------------------------------------------------------------------------
    def maybe_rotate(self) -> Path | None:
        """Start the next file when the current one is due (size or age); returns the new path."""
        if self.rotation is None or self._file is None:
            return None
        current = self.current_path
        assert current is not None
        due = False
        if self.rotation.max_age_s is not None and time.monotonic() - self._opened_at >= self.rotation.max_age_s:
            due = True
        if self.rotation.max_bytes is not None:
            try:
                size = current.stat().st_size
            except OSError:
                size = 0
            due = due or (size >= self.rotation.max_bytes and size >= 2 * self._opened_size)
        return self.rotate() if due else None

    def rotate(self) -> Path:
        """Close the current file (footer; compacted and pruned on the worker) and start the next one
        with the blueprint, the static entities and the latest value of every temporal entity."""
        with self._lock:
            assert self.base is not None and self._file is not None
            old, old_path = self._file, self.files[-1]
            old.flush()
            self._index += 1
            new = self._open_file(self._current_target())
            if self._blueprint is not None:
                blueprint, make_active, make_default = self._blueprint
                new.send_blueprint(blueprint, make_active=make_active, make_default=make_default)
            new.reset_time()
            for entity_path, entities in self._static.values():
                new.log(entity_path, *entities, static=True)
            for times, entity_path, entities in self._latest.values():
                new.reset_time()
                for timeline, kwargs in times:
                    new.set_time(timeline, **kwargs)
                new.log(entity_path, *entities)
            new.reset_time()
            new.flush()
            self._file = new
            self._generation += 1
            self._opened_at = time.monotonic()
            try:
                self._opened_size = self.files[-1].stat().st_size
            except OSError:
                self._opened_size = 0
            old.disconnect()
            self._submit(old_path)
            return self.files[-1]

    def _submit(self, closed: Path) -> None:
        if self._worker is None:
            self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="rrd-rotate")
        self._pending = [f for f in self._pending if not f.done()]
        self._pending.append(self._worker.submit(self._finish_file, closed))

    def _finish_file(self, closed: Path) -> None:
        """On the worker: compact a closed file, then delete the oldest files beyond `keep`."""
        if self.compact:
            compact_file(closed)
        keep = self.rotation.keep if self.rotation is not None else None
        if keep is None or self.base is None:
            return
        with self._lock:
            current = self.files[-1] if self._file is not None else None
        files = [p for p in recording_files(self.base) if p != current]
        excess = len(files) + (1 if current is not None else 0) - keep
        for old in files[: max(excess, 0)]:
            try:
                old.unlink()
                self.deleted.append(old)
                log.info("rerun: deleted the old recording file %s (--record-keep %d)", old, keep)
            except OSError as error:
                log.warning("rerun: could not delete the old recording file %s: %s", old, error)

    # -- the end ---------------------------------------------------------------------------------
    def disconnect(self) -> None:
        """Flush and close every sink; the last file is compacted and pruned, then the worker ends."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self.flush()
            finally:
                last = self.files[-1] if self._file is not None and self.files else None
                for stream in self._streams():
                    try:
                        stream.disconnect()
                    except RuntimeError as error:
                        log.warning("rerun: closing a live sink: %s", error)
                self._file = self._live = None
        if last is not None and (self.compact or self.rotation is not None):
            self._submit(last)
        if self._worker is not None:
            self._worker.shutdown(wait=True)


class WebViewer:
    """Rerun's web viewer on 127.0.0.1:`port`, showing the live gRPC server at `grpc_uri`
    (`rerun --serve-web` in a child process that dies with this one). `url` is what to open."""

    def __init__(self, grpc_uri: str, port: int, *, timeout_s: float = 30.0) -> None:
        binary = rerun_binary()
        if binary is None:
            raise RecorderError("the web viewer needs the `rerun` command of rerun-sdk; it is not installed")
        self.port = port
        self.url = f"http://127.0.0.1:{port}/?url={urllib.parse.quote(grpc_uri, safe='')}"
        self._log = tempfile.TemporaryFile()
        self.process = subprocess.Popen(
            [binary, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(port), grpc_uri],
            stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT, env=_rerun_env(),
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )  # fmt: skip
        deadline = time.monotonic() + timeout_s
        while True:
            if self.process.poll() is not None:
                self._log.seek(0)
                tail = self._log.read().decode(errors="replace").strip().splitlines()[-3:]
                self.close()
                raise RecorderError(f"the web viewer on 127.0.0.1:{port} did not start: {' / '.join(tail)}")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                return
            except OSError:
                if time.monotonic() > deadline:
                    self.close()
                    raise RecorderError(
                        f"the web viewer on 127.0.0.1:{port} did not listen within {timeout_s:.0f} s"
                    ) from None
                time.sleep(0.1)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log.close()


LogTarget = rr.RecordingStream | RecordingSinks  # what host.record_traffic / record_planning log to


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """The web viewer gets SIGTERM when this process dies, even by SIGKILL (Linux prctl)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
