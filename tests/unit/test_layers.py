"""The layering is a checked contract: import-linter's contracts (pyproject.toml) hold, and
traffic/ opens no file (an `open()` call is not an import, so it is checked here by the AST)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def test_import_contracts_hold() -> None:
    done = subprocess.run([str(LINT_IMPORTS)], cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert "0 broken" in done.stdout


def test_import_contracts_bite(tmp_path: Path) -> None:
    """A traffic module that imports zenoh breaks the contracts (the table is not empty)."""
    probe = REPO / "traffic" / "_layer_probe.py"
    probe.write_text("import zenoh  # noqa: F401\n")
    try:
        done = subprocess.run([str(LINT_IMPORTS)], cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    finally:
        probe.unlink()
    assert done.returncode != 0
    assert "traffic is pure" in done.stdout and "BROKEN" in done.stdout


def test_traffic_opens_no_file() -> None:
    offenders = []
    for path in sorted((REPO / "traffic").glob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                name = node.func.id if isinstance(node.func, ast.Name) else getattr(node.func, "attr", "")
                if name in {"open", "read_text", "write_text", "read_bytes", "write_bytes"}:
                    offenders.append(f"{path.name}:{node.lineno} {name}()")
    assert offenders == []
