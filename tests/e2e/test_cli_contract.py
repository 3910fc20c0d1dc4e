"""The CLI contract (README "Exit codes"): bad input is one line on stderr and exit 2 before any
work or process starts, nothing is created that was not asked for, `--json` stdout is one JSON
object, `--version`, `-v` on either side of the subcommand, the subcommand's own usage."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.e2e.cli import corridor, last_json

BAD_INPUT: list[tuple[str, ...]] = [
    ("up", "--missions", "-1"),
    ("up", "--time-scale", "0"),
    ("up", "--speed", "-1"),
    ("up", "--port", "99999"),
    ("up", "--fleet", "a/b*"),
    ("up", "--agent-fault", "r1=explode:1:2"),
    ("up", "--agent-fault", "r9=delay:1:2"),
    ("up", "--agents", "0"),
    ("up", "--record", "/proc/x.rrd"),
    ("up", "--record", "/etc/hostname/x.rrd"),
    ("up", "--zenoh", "deploy/host.json5"),
    ("up", "--map", "no-such-map"),
    ("host", "--mission-timeout", "0"),
    ("host", "--round-timeout", "-1"),
    ("host", "--zenoh", "no-such-config.json5"),
    ("explore", "--steps", "-1"),
    ("explore", "--record", "/proc/x.rrd"),
    ("explore", "--record", "x.txt"),
    ("plan", "--start", "3;4"),
    ("plan", "--map", "no-such-map"),
    ("router", "--listen", "foo/bar"),
    ("router", "--config", "no-such-router.json5"),
    ("mapf", "--map", "no-such.map", "--scen", "no-such.scen", "--agents", "2"),
    ("mapf", "--map", "no-such.map"),
    ("bench", "no-such-bench"),
    ("explore", "--agents", "many"),
]


def _one_error_line(stderr: str, command: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert lines, "no message on stderr"
    assert "Traceback" not in stderr
    assert lines[-1].startswith(f"corridor {command}"), stderr
    assert ": error: " in lines[-1], stderr
    return lines[-1]


@pytest.mark.parametrize("args", BAD_INPUT, ids=lambda a: " ".join(a))
def test_bad_input_is_one_line_exit_2_and_nothing_starts(args: tuple[str, ...]) -> None:
    done = corridor(*args, timeout_s=60)
    assert done.returncode == 2, (done.returncode, done.stderr[-800:])
    line = _one_error_line(done.stderr, args[0])
    assert len([x for x in done.stderr.splitlines() if x.strip()]) == 1, done.stderr
    assert "starting" not in done.stderr  # no agent process was started
    assert line.count("\n") == 0


def test_no_directory_is_created_for_a_bad_output(tmp_path: Path) -> None:
    missing = tmp_path / "nonexistent" / "dir"
    for args in (
        ("up", "--record", str(missing / "x.rrd")),
        ("explore", "--record", str(missing / "x.rrd")),
        ("plan", "--record", str(missing / "x.rrd")),
    ):
        done = corridor(*args, timeout_s=60)
        assert done.returncode == 2, (args, done.stderr)
        assert "does not exist" in _one_error_line(done.stderr, args[0])
    assert not (tmp_path / "nonexistent").exists()


def test_unknown_argument_shows_the_subcommand_usage() -> None:
    done = corridor("explore", "--no-such-flag")
    assert done.returncode == 2
    assert done.stderr.startswith("corridor explore: error: unrecognized arguments: --no-such-flag")
    assert "corridor explore --help" in done.stderr


def test_version_and_verbose_on_either_side() -> None:
    done = corridor("--version")
    assert done.returncode == 0 and done.stdout.startswith("corridor ")
    for args in (("-v", "explore", "--steps", "1", "--agents", "2", "--json"),
                 ("explore", "-v", "--steps", "1", "--agents", "2", "--json")):  # fmt: skip
        done = corridor(*args)
        assert done.returncode == 0, done.stderr
        assert last_json(done.stdout)["steps"] <= 1


def test_help_lines_show_defaults() -> None:
    done = corridor("up", "--help")
    assert done.returncode == 0
    text = " ".join(done.stdout.split())
    for fragment in ("(default: 6)", "(default: hall)", "(default: 10.0)", "(default: 1)"):
        assert fragment in text, fragment


def test_json_stdout_is_one_object_with_the_common_names() -> None:
    done = corridor("explore", "--steps", "2", "--agents", "2", "--json")
    assert done.returncode == 0, done.stderr
    summary = last_json(done.stdout)
    assert {"coverage", "pf_rms_error", "free_space_iou", "wall_s"} <= summary.keys()
    assert "step" in done.stderr  # progress went to stderr
    plan = corridor("plan", "--json")
    assert plan.returncode == 0, plan.stderr
    assert isinstance(json.loads(plan.stdout), dict)
