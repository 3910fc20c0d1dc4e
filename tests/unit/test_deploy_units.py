"""The shipped systemd unit of the host persists its state and restarts cleanly (issue 10)."""

from __future__ import annotations

import shlex
from pathlib import Path

from corridor.cli.main import build_parser

UNIT = Path(__file__).resolve().parents[2] / "deploy" / "systemd" / "corridor-host.service"


def service_entries() -> dict[str, str]:
    entries: dict[str, str] = {}
    section = ""
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line.strip("[]")
        elif line and not line.startswith("#") and "=" in line:
            key, _, value = line.partition("=")
            entries[f"{section}.{key}"] = value
    return entries


def test_host_unit_persists_state_and_does_not_restart_into_a_bad_one() -> None:
    entries = service_entries()
    command = shlex.split(entries["Service.ExecStart"].replace("$CORRIDOR_HOST_ARGS", ""))
    assert command[1:3] == ["host", "--zenoh"]
    args = build_parser().parse_args(command[1:])  # the flags are the CLI's own
    assert args.state == "/var/lib/corridor/state"
    assert entries["Service.StateDirectory"] == "corridor"
    assert entries["Service.Restart"] == "on-failure"
    assert entries["Service.RestartPreventExitStatus"] == "2"
    assert "/var/lib/corridor" in entries["Service.ReadWritePaths"]
