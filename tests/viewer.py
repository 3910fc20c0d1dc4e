"""Opening a recording as a person would: Rerun's web viewer under headless Chromium.

`rerun --web-viewer --bind 127.0.0.1 FILE.rrd` serves the viewer (HTTP) and the data (gRPC) on
loopback; Chromium (Debian's `chromium`, software rasteriser) loads the page, and the screenshots
come over the DevTools protocol through a minimal RFC 6455 websocket client written on the
standard library (the protocol needs text frames and nothing else).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def chromium_binary() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


class WebSocket:
    """A blocking websocket client: enough of RFC 6455 for the DevTools protocol."""

    def __init__(self, url: str, *, timeout_s: float = 30.0) -> None:
        assert url.startswith("ws://"), url
        host_port, _, path = url[len("ws://") :].partition("/")
        host, _, port = host_port.partition(":")
        self.sock = socket.create_connection((host, int(port)), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        request = (
            f"GET /{path} HTTP/1.1\r\nHost: {host_port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        self.sock.sendall(request.encode())
        response = b""
        while b"\r\n\r\n" not in response:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("websocket handshake: connection closed")
            response += chunk
        head, _, self._buffer = response.partition(b"\r\n\r\n")
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"websocket handshake refused: {head[:200]!r}")
        self._next_id = 0

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()

    def _send_text(self, text: str) -> None:
        payload = text.encode()
        header = bytearray([0x81])
        n = len(payload)
        if n < 126:
            header.append(0x80 | n)
        elif n < 1 << 16:
            header.append(0x80 | 126)
            header += struct.pack("!H", n)
        else:
            header.append(0x80 | 127)
            header += struct.pack("!Q", n)
        mask = os.urandom(4)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(bytes(header) + mask + masked)

    def _read_exact(self, n: int) -> bytes:
        while len(self._buffer) < n:
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                raise ConnectionError("websocket closed")
            self._buffer += chunk
        data, self._buffer = self._buffer[:n], self._buffer[n:]
        return data

    def _read_message(self) -> str:
        parts: list[bytes] = []
        while True:
            b0, b1 = self._read_exact(2)
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack("!H", self._read_exact(2))
            elif n == 127:
                (n,) = struct.unpack("!Q", self._read_exact(8))
            payload = self._read_exact(n)
            opcode = b0 & 0x0F
            if opcode == 0x8:
                raise ConnectionError("websocket closed by the browser")
            if opcode in (0x9, 0xA):  # ping/pong: DevTools does not send them; ignore
                continue
            parts.append(payload)
            if b0 & 0x80:
                return b"".join(parts).decode()

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """One DevTools command; events arriving meanwhile are skipped."""
        self._next_id += 1
        ident = self._next_id
        self._send_text(json.dumps({"id": ident, "method": method, "params": params}))
        while True:
            message = json.loads(self._read_message())
            if message.get("id") == ident:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                result: dict[str, Any] = message.get("result", {})
                return result


def _wait_http(url: str, deadline: float) -> bytes:
    last: Exception | None = None
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=5) as response:
                return bytes(response.read())
        except OSError as error:
            last = error
            time.sleep(0.3)
    raise TimeoutError(f"{url} did not answer: {last}")


def _stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=10)


@contextlib.contextmanager
def web_viewer(recording: Path, *, log_dir: Path) -> Iterator[str]:
    """Serve `recording` with Rerun's web viewer on loopback; yields the page URL."""
    web_port, grpc_port = free_port(), free_port()
    rerun = Path(sys.executable).with_name("rerun")
    command = [
        str(rerun), "--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
        "--port", str(grpc_port), str(recording),
    ]  # fmt: skip
    env = dict(os.environ, RERUN_ANALYTICS="0")
    with open(log_dir / "rerun.log", "wb") as log:
        process = subprocess.Popen(
            command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True
        )
    try:
        _wait_http(f"http://127.0.0.1:{web_port}/", time.monotonic() + 60)
        url = f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
        yield url
    finally:
        _stop(process)


@contextlib.contextmanager
def headless_chromium(*, width: int = 1600, height: int = 1000, log_dir: Path) -> Iterator[WebSocket]:
    """A headless Chromium with the software rasteriser; yields a DevTools connection to its page."""
    binary = chromium_binary()
    if binary is None:
        raise FileNotFoundError("no chromium on PATH (apt-get install -y chromium)")
    port = free_port()
    profile = tempfile.mkdtemp(prefix="corridor-chromium-")
    command = [
        binary, "--headless=new", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader", "--disable-gpu-sandbox", "--no-first-run", "--no-default-browser-check",
        "--disable-dev-shm-usage", f"--window-size={width},{height}", f"--remote-debugging-port={port}",
        "--remote-debugging-address=127.0.0.1", f"--user-data-dir={profile}", "about:blank",
    ]  # fmt: skip
    with open(log_dir / "chromium.log", "wb") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    ws: WebSocket | None = None
    try:
        deadline = time.monotonic() + 60
        targets: list[dict[str, Any]] = []
        while time.monotonic() < deadline:
            listed = json.loads(_wait_http(f"http://127.0.0.1:{port}/json", deadline))
            targets = [t for t in listed if t["type"] == "page"]
            if targets:
                break
            time.sleep(0.3)
        if not targets:
            raise TimeoutError("chromium opened no page")
        ws = WebSocket(targets[0]["webSocketDebuggerUrl"], timeout_s=120)
        ws.call("Page.enable")
        ws.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        yield ws
    finally:
        if ws is not None:
            ws.close()
        _stop(process)
        shutil.rmtree(profile, ignore_errors=True)


def screenshot_png(ws: WebSocket) -> bytes:
    return base64.b64decode(ws.call("Page.captureScreenshot", format="png")["data"])


def poll_screenshots(
    ws: WebSocket, url: str, accept: Callable[[bytes], bool], *, timeout_s: float, every_s: float = 5.0
) -> tuple[bytes, bool]:
    """Navigate to `url` and take screenshots until `accept(png)` or the timeout; returns the last
    screenshot and whether it was accepted."""
    ws.call("Page.navigate", url=url)
    deadline = time.monotonic() + timeout_s
    png = b""
    while True:
        time.sleep(every_s)
        png = screenshot_png(ws)
        if accept(png):
            return png, True
        if time.monotonic() > deadline:
            return png, False
