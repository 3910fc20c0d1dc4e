"""Checks of flags and paths that run before any work or process starts (exit 2 on failure).

An output path is checked by creating it (and removing it again when it did not exist): the only
test that answers for /proc, read-only mounts, a parent that is a file, or a missing directory.
No directory is created here, so a typo never leaves `/nonexistent/dir` behind.
"""

from __future__ import annotations

import errno
import math
import os
import re
import socket
import urllib.parse
from pathlib import Path

from corridor.cli.main import UsageError

ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream|unixpipe|serial|vsock)/\S+$")


def check_output_file(path: str | Path, *, flag: str, suffix: str | None = None) -> Path:
    """`path` can be written: its directory exists and accepts a new file (or the file is
    writable). Raises UsageError naming the flag."""
    target = Path(path)
    if suffix is not None and target.suffix != suffix:
        raise UsageError(f"{flag} expects a {suffix} path, got {str(target)!r}")
    if target.is_dir():
        raise UsageError(f"{flag} {str(target)!r} is a directory")
    parent = target.parent
    if not parent.exists():
        raise UsageError(f"{flag} {str(target)!r}: directory {str(parent)!r} does not exist")
    if not parent.is_dir():
        raise UsageError(f"{flag} {str(target)!r}: {str(parent)!r} is not a directory")
    existed = target.exists()
    try:
        with open(target, "ab"):
            pass
    except OSError as error:
        reason = os.strerror(error.errno) if error.errno else str(error)
        raise UsageError(f"{flag} {str(target)!r} cannot be written: {reason}") from None
    if not existed:
        try:
            target.unlink()
        except OSError as error:  # pragma: no cover - a file we just created
            if error.errno != errno.ENOENT:
                raise
    return target


def check_positive(value: float, *, flag: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise UsageError(f"{flag} must be a positive number, got {value}")
    return value


def check_non_negative(value: float, *, flag: str) -> float:
    if not (math.isfinite(value) and value >= 0):
        raise UsageError(f"{flag} must be >= 0, got {value}")
    return value


def check_port(port: int, *, flag: str = "--port", allow_zero: bool = False) -> int:
    low = 0 if allow_zero else 1
    if not low <= port <= 65535:
        raise UsageError(f"{flag} must be a TCP port in {low}..65535, got {port}")
    return port


def check_endpoint(endpoint: str, *, flag: str) -> str:
    """A Zenoh locator `<protocol>/<address>` (e.g. tcp/127.0.0.1:7447)."""
    if not ENDPOINT.match(endpoint):
        raise UsageError(f"{flag} {endpoint!r} is not a Zenoh endpoint like tcp/127.0.0.1:7447")
    return endpoint


def check_free_port(port: int, *, flag: str, host: str = "127.0.0.1") -> int:
    """Nothing listens on host:port yet (bound and released again, as the server will bind it)."""
    check_port(port, flag=flag)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers do: TIME_WAIT is no conflict
        try:
            sock.bind((host, port))
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                problem = "is in use (another viewer or host?); pick another port"
            else:
                problem = f"cannot be listened on: {os.strerror(error.errno or 0)}"
            raise UsageError(f"{flag} {port}: {host}:{port} {problem}") from None
    return port


VIEWER_SCHEMES = {"rerun": 443, "rerun+http": 80, "rerun+https": 443}


def check_viewer_url(url: str, *, flag: str, timeout_s: float = 3.0) -> str:
    """A Rerun gRPC URL (`rerun+http://HOST:PORT/proxy`) with something listening at HOST:PORT."""
    parsed = urllib.parse.urlsplit(url)
    try:
        port = parsed.port
    except ValueError:
        port = -1
    if parsed.scheme not in VIEWER_SCHEMES or parsed.path != "/proxy" or not parsed.hostname or port == -1:
        raise UsageError(f"{flag} must look like rerun+http://HOST:PORT/proxy, got {url!r}")
    port = port if port is not None else VIEWER_SCHEMES[parsed.scheme]
    try:
        socket.create_connection((parsed.hostname, port), timeout=timeout_s).close()
    except OSError as error:
        reason = "connection refused" if isinstance(error, ConnectionRefusedError) else str(error) or "timed out"
        raise UsageError(
            f"{flag} {url}: no viewer listens at {parsed.hostname}:{port} ({reason}); start one first "
            f"(`rerun --port {port}`, or without a display `rerun --serve-web --bind 127.0.0.1 --port {port}`)"
        ) from None
    return url


MEMORY_LIMIT = re.compile(r"^\s*(\d+(\.\d+)?\s*(B|kB|MB|GB|TB|KiB|MiB|GiB|TiB)|\d+(\.\d+)?%)\s*$")


def check_memory_limit(text: str, *, flag: str) -> str:
    """A Rerun memory limit: bytes with a unit (512MiB, 2GB) or a share of the RAM (10%)."""
    match = MEMORY_LIMIT.match(text)
    if match is None or (text.strip().endswith("%") and float(text.strip()[:-1]) > 100):
        raise UsageError(f"{flag} must be an amount like 512MiB, 2GB or 10% (of the RAM), got {text!r}")
    return text


FAULT_KINDS = ("delay",)


def parse_fault(spec: str, *, flag: str = "--fault") -> tuple[str, float, float]:
    """`KIND:AT_S:DURATION_S` (mission time, seconds) -> (kind, at_s, duration_s)."""
    parts = spec.split(":")
    try:
        if len(parts) != 3 or parts[0] not in FAULT_KINDS:
            raise ValueError
        at_s, duration_s = float(parts[1]), float(parts[2])
        if not (math.isfinite(at_s) and at_s >= 0 and math.isfinite(duration_s) and duration_s > 0):
            raise ValueError
    except ValueError:
        kinds = "|".join(FAULT_KINDS)
        raise UsageError(f"{flag} {spec!r}: expected {kinds}:AT_S:DURATION_S (AT_S >= 0, DURATION_S > 0)") from None
    return parts[0], at_s, duration_s
