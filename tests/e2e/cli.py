"""Running the `corridor` command as a user does, for end-to-end tests."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]


def corridor(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "corridor.cli.main", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


def last_json(stdout: str) -> dict[str, Any]:
    """The JSON object on the last non-empty stdout line."""
    lines = [line for line in stdout.splitlines() if line.strip()]
    value = json.loads(lines[-1])
    assert isinstance(value, dict)
    return value
