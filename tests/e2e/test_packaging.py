"""corridor installs under one namespace: next to another distribution's `traffic` package, both
import (the air-traffic toolbox on the package index is called `traffic`)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_installs_beside_a_foreign_traffic_package(tmp_path: Path) -> None:
    wheels = tmp_path / "wheels"
    pip = [sys.executable, "-m", "pip"]
    # Build from a copy: setuptools writes build/ and *.egg-info next to the sources.
    junk = shutil.ignore_patterns(".git", ".venv", "build", "runs", "*.egg-info", "__pycache__", ".*_cache")
    source = shutil.copytree(REPO, tmp_path / "src", symlinks=True, ignore=junk)
    subprocess.run([*pip, "wheel", "-q", "--no-deps", "-w", str(wheels), str(source)], check=True, timeout=300)
    (wheel,) = wheels.glob("corridor-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()
    )  # fmt: skip
    foreign = site / "traffic"
    foreign.mkdir(parents=True)
    (foreign / "__init__.py").write_text('WHO = "someone else\'s traffic"\n')
    subprocess.run([*pip, "--python", str(python), "install", "-q", "--no-deps", str(wheel)], check=True, timeout=300)
    # corridor's dependencies come from the test's own environment (appended after the venv's own).
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    probe = (
        "import traffic, corridor, corridor.traffic.world as w; "
        "print(traffic.WHO); print(w.__file__); print(corridor.load_workspace('hall').name)"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}  # only the venv
    done = subprocess.run(
        [str(python), "-c", probe], capture_output=True, text=True, cwd=tmp_path, timeout=120, env=env
    )
    assert done.returncode == 0, done.stderr
    who, world_file, name = done.stdout.split("\n")[:3]
    assert who == "someone else's traffic"
    assert world_file.startswith(str(site / "corridor" / "traffic"))
    assert name == "hall"
    assert not (site / "host").exists() and not (site / "cli").exists() and not (site / "protocol").exists()
