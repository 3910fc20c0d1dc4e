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
    """The JSON object of a `--json` run: stdout must hold that one object and nothing else."""
    lines = [line for line in stdout.splitlines() if line.strip()]
    assert len(lines) == 1, f"--json stdout must be one JSON object, got {len(lines)} lines: {stdout[:500]!r}"
    value = json.loads(lines[0])
    assert isinstance(value, dict)
    return value
