"""Live inspection: the recording streamed to real Rerun viewers while its file is written.

The "viewer" is rerun's own CLI without a window: `rerun URL --save out.rrd` connects to a gRPC
server as the native viewer does and saves what it receives; `rerun --serve-grpc` is a viewer a
host connects to. What they received is read back with `RrdReader`. Also: the web viewer on
loopback, and the CLI's clear errors for a port in use and a viewer that is not there.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

import corridor.host.recorder as recorder_module
from corridor.host.record_sinks import RecorderError, recording_files, rerun_binary, rotated_path
from corridor.host.recorder import Recorder, Rotation
from corridor.traffic.pfmap import PFParams
from tests.conftest import pick_free_port
from tests.e2e.cli import REPO, corridor
from tests.e2e.service_recording import LAYOUT_ENTITIES, start_service, ticks
from tests.rrd import blueprint_views, entity_paths, scalar_series

RERUN_ENV = dict(os.environ, RERUN_ANALYTICS="0")


@pytest.fixture(autouse=True)
def flush_at_every_tick(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(recorder_module, "FLUSH_EVERY_S", 0.0)


def rerun(*args: str, log: Path) -> subprocess.Popen[bytes]:
    binary = rerun_binary()
    assert binary is not None, "rerun-sdk's rerun binary is missing"
    with open(log, "wb") as out:
        return subprocess.Popen([binary, *args], stdin=subprocess.DEVNULL, stdout=out, stderr=out, env=RERUN_ENV)


@contextmanager
def saving_viewer(url: str, out: Path) -> Iterator[subprocess.Popen[bytes]]:
    """A viewer without a window connected to `url`, saving what it receives to `out` (closed with
    Ctrl-C at the end: the server going away does not end its stream)."""
    process = rerun(url, "--save", str(out), "--bind", "127.0.0.1", "--port", str(pick_free_port()),
                    log=out.with_suffix(".log"))  # fmt: skip
    try:
        yield process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)  # Ctrl-C: the viewer closes the file with its footer
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def read_ticks(path: Path) -> list[float]:
    """metrics/tick as received so far ([] while the file is still empty or mid-chunk)."""
    if not path.exists():
        return []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no footer while the viewer still writes
        try:
            return scalar_series(path, "metrics/tick")
        except Exception:  # noqa: BLE001 - a chunk half written: read again later
            return []


def wait_for_ticks(path: Path, expected: list[float], *, timeout_s: float = 60.0) -> list[float]:
    deadline = time.monotonic() + timeout_s
    got = read_ticks(path)
    while got != expected and time.monotonic() < deadline:
        time.sleep(0.2)
        got = read_ticks(path)
    return got


def wait_listening(port: int, process: subprocess.Popen[bytes], *, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        assert process.poll() is None, f"the viewer exited with {process.returncode}"
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            assert time.monotonic() < deadline, f"nothing listens on 127.0.0.1:{port}"
            time.sleep(0.1)


def test_a_served_recording_reaches_a_late_viewer_whole_while_the_file_rotates(tmp_path: Path) -> None:
    base, received = tmp_path / "host.rrd", tmp_path / "viewer.rrd"
    recorder = Recorder(
        base, pf=PFParams(), timeline="sim_time", serve_port=pick_free_port(), rotation=Rotation(max_bytes=1),
        compact=False,
    )  # fmt: skip
    assert recorder.serve_uri is not None and recorder.serve_uri.startswith("rerun+http://127.0.0.1:")
    try:
        layout = start_service(recorder, "cave")
        ticks(recorder, layout, 0, 8)  # before any viewer: kept by the server for late viewers
        with saving_viewer(recorder.serve_uri, received):
            assert wait_for_ticks(received, [float(k) for k in range(8)]) == [float(k) for k in range(8)]
            ticks(recorder, layout, 8, 8)  # while it watches
            assert wait_for_ticks(received, [float(k) for k in range(16)]) == [float(k) for k in range(16)]
    finally:
        recorder.close()
    # one stream, never restarted by the rotations, and no tick twice (the copies go to the files only)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the viewer's file may lack its footer
        assert scalar_series(received, "metrics/tick") == [float(k) for k in range(16)]
        assert LAYOUT_ENTITIES | {"world/agents/r1", "world/segments"} <= entity_paths(received)
        assert "3D" in blueprint_views(received).values()
    assert len(recorder.files) >= 3  # meanwhile the file rotated
    for path in recorder.files:
        assert LAYOUT_ENTITIES <= entity_paths(path)


def test_connect_streams_to_a_running_viewer(tmp_path: Path) -> None:
    port = pick_free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    viewer = rerun("--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), log=tmp_path / "viewer.log")
    received = tmp_path / "received.rrd"
    try:
        wait_listening(port, viewer)
        with Recorder(tmp_path / "host.rrd", pf=PFParams(), connect_url=url, compact=False) as recorder:
            layout = start_service(recorder, "random_grid")
            ticks(recorder, layout, 0, 6)
        with saving_viewer(url, received):  # what the viewer holds, read from it
            assert wait_for_ticks(received, [float(k) for k in range(6)]) == [float(k) for k in range(6)]
    finally:
        viewer.terminate()
        viewer.wait(timeout=10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the viewer's file may lack its footer
        assert LAYOUT_ENTITIES <= entity_paths(received)
    assert scalar_series(tmp_path / "host.rrd", "metrics/tick") == [float(k) for k in range(6)]  # and the file


def test_a_viewer_that_goes_away_is_dropped_and_the_file_goes_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    port = pick_free_port()
    viewer = rerun("--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), log=tmp_path / "viewer.log")
    try:
        wait_listening(port, viewer)
        with Recorder(tmp_path / "host.rrd", pf=PFParams(), connect_url=f"rerun+http://127.0.0.1:{port}/proxy",
                      compact=False) as recorder:  # fmt: skip
            layout = start_service(recorder, "cave")
            ticks(recorder, layout, 0, 5)
            assert recorder.rec.live
            viewer.kill()  # the user closes the viewer
            viewer.wait(timeout=10)
            deadline = time.monotonic() + 30
            k = 5
            with caplog.at_level(logging.WARNING, logger="corridor.host.record_sinks"):
                while recorder.rec.live and time.monotonic() < deadline:
                    ticks(recorder, layout, k, 1)  # flushes: the severed stream fails there
                    k += 1
                    time.sleep(0.1)
            assert not recorder.rec.live, "the failed live stream was not dropped"
            ticks(recorder, layout, k, 5)  # the host goes on
    finally:
        if viewer.poll() is None:
            viewer.kill()
            viewer.wait()
    assert any("live streaming" in r.message and "file recording goes on" in r.message for r in caplog.records)
    assert scalar_series(tmp_path / "host.rrd", "metrics/tick") == [float(i) for i in range(k + 5)]


def test_the_web_viewer_serves_on_loopback_and_stops_with_the_recorder() -> None:
    web_port = pick_free_port()
    recorder = Recorder(None, serve_port=pick_free_port(), web_port=web_port)
    try:
        assert recorder.web_url is not None and recorder.serve_uri is not None
        assert recorder.web_url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A")
        with urllib.request.urlopen(recorder.web_url, timeout=10) as page:
            html = page.read().decode()
        assert page.status == 200 and "rerun" in html.lower()
        assert recorder.web is not None
        listening = subprocess.run(["ss", "-ltnH", f"sport = :{web_port}"], capture_output=True, text=True)
        if listening.returncode == 0:  # iproute2 present: bound to loopback only
            assert listening.stdout.strip() and "127.0.0.1" in listening.stdout, listening.stdout
    finally:
        recorder.close()
    assert recorder.web is not None and recorder.web.process.returncode is not None
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", web_port), timeout=1).close()


def test_a_port_taken_after_the_check_is_a_recorder_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(RecorderError, match="live recording cannot start"):
            Recorder(None, serve_port=taken.getsockname()[1])


# -- the CLI ------------------------------------------------------------------------------------------
def usage_error(*flags: str, command: str = "host") -> str:
    done = corridor(command, "--agents", "1", "--missions", "0", *flags)
    assert done.returncode == 2, (flags, done.returncode, done.stderr[-2000:])
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"corridor {command}: error:"), done.stderr
    return lines[0]


def test_a_serve_port_in_use_is_a_clear_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert "in use" in usage_error("--rerun-serve", str(port))
        assert "in use" in usage_error("--rerun-serve", str(pick_free_port()), "--rerun-web-port", str(port))


def test_an_unreachable_viewer_is_a_clear_error() -> None:
    port = pick_free_port()  # nothing listens there
    line = usage_error("--rerun-connect", f"rerun+http://127.0.0.1:{port}/proxy", command="up")
    assert f"no viewer listens at 127.0.0.1:{port}" in line


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (("--record-keep", "3", "--record", "x.rrd"), "needs rotation"),
        (("--record-rotate-mb", "5"), "needs --record"),
        (("--record-rotate-mb", "0", "--record", "x.rrd"), "positive"),
        (("--record-rotate-min", "-1", "--record", "x.rrd"), "positive"),
        (("--record-rotate-mb", "5", "--record", "x.rrd", "--record-keep", "0"), "at least 1"),
        (("--rerun-serve", "--rerun-serve-memory", "lots"), "512MiB"),
        (("--rerun-serve", "9911", "--rerun-web-port", "9911"), "is the --rerun-serve port"),
        (("--rerun-connect", "rerun+http://127.0.0.1/proxy"), "no viewer listens"),
        (("--rerun-connect", "rerun+http://127.0.0.1:9876/other"), "must look like"),
    ],
)  # fmt: skip
def test_bad_recording_flags_are_usage_errors(flags: tuple[str, ...], says: str, tmp_path: Path) -> None:
    flags = tuple(str(tmp_path / f) if f.endswith(".rrd") else f for f in flags)
    assert says in usage_error(*flags)


def test_up_without_a_file_cannot_rotate() -> None:
    assert "needs --record" in usage_error("--no-record", "--record-rotate-min", "5", command="up")


def test_up_serves_live_to_a_viewer_and_rotates_its_file(tmp_path: Path) -> None:
    """The whole chain: `corridor up` with a viewer attached mid-run; it still ends by itself."""
    serve_port, web_port = pick_free_port(), pick_free_port()
    base, received = tmp_path / "up.rrd", tmp_path / "viewer.rrd"
    command = [sys.executable, "-m", "corridor.cli.main", "up", "--agents", "2", "--missions", "1",
               "--time-scale", "20", "--min-round", "0.2", "--record", str(base), "--record-rotate-min", "0.01",
               "--record-keep", "3", "--rerun-serve", str(serve_port), "--rerun-web-port", str(web_port)]  # fmt: skip
    up = subprocess.Popen(
        command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=RERUN_ENV
    )  # fmt: skip
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(up.stderr.readline, "")), daemon=True)  # type: ignore[union-attr]
    reader.start()
    uri = f"rerun+http://127.0.0.1:{serve_port}/proxy"
    try:
        deadline = time.monotonic() + 120
        while not any("serving the recording live" in line for line in lines):
            assert up.poll() is None, "".join(lines)[-3000:]
            assert time.monotonic() < deadline, "".join(lines)[-3000:]
            time.sleep(0.2)
        with saving_viewer(uri, received):
            up.wait(timeout=300)  # not communicate(): the reader thread owns stderr (a race that closed it)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    reader.join(timeout=10)
    up.stderr.close()  # type: ignore[union-attr]
    text = "".join(lines)
    assert up.returncode == 0, text[-3000:]
    assert f"rerun: serving the recording live at {uri}" in text
    assert f"rerun: web viewer: open http://127.0.0.1:{web_port}/?url=" in text
    # a new file at a flush once a file holds as much new data as its copy of the static parts:
    # at least one rotation in a run of several seconds (how many depends on the machine's load);
    # the 3 newest are kept
    written = re.search(r"the recording is in (\d+) files", text)
    assert written is not None and int(written.group(1)) >= 2, text[-2000:]
    n = int(written.group(1))
    files = recording_files(base)
    assert len(files) == min(n, 3) and files[-1] == rotated_path(base, n - 1), files
    assert ("older ones deleted" in text) == (n > 3)
    for path in files:  # each opens on its own: blueprint, map, the explored map so far
        assert {"world/truth", "world/pf", "world/free", "legend"} <= entity_paths(path), path.name
        assert "3D" in blueprint_views(path).values(), path.name
    assert LAYOUT_ENTITIES | {"world/agents/r1", "world/segments"} <= entity_paths(files[-1])  # the missions' file
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the viewer's file may lack its footer
        live = entity_paths(received)
    assert {"world/truth", "world/lanes", "world/agents/r1", "world/agents/r2", "world/segments"} <= live
    with pytest.raises(OSError):  # the web viewer ended with the host
        socket.create_connection(("127.0.0.1", web_port), timeout=1).close()
