"""The task service with real processes over Zenoh (issue 11): submit, refuse, cancel, list; a
submission sent again with its request id makes one task; an agent that joins and takes tasks;
one dismissed mid-task that finishes and leaves; the host SIGKILLed with queued and active tasks,
restarted, and every task still there and done."""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

from tests.integration.router_util import pick_free_port

FAST = ("--time-scale", "20")


@contextmanager
def process(args: list[str], log: Path) -> Iterator[subprocess.Popen[str]]:
    """A corridor process whose output goes to files (a long-running service fills no pipe)."""
    with open(log.with_suffix(".out"), "w") as out, open(log.with_suffix(".err"), "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "corridor.cli.main", *args], stdout=out, stderr=err, text=True)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)


def cli(*args: str, port: int) -> tuple[int, Any, str]:
    """Run a client command with --json; (exit code, the JSON object, stderr)."""
    done = subprocess.run(
        [sys.executable, "-m", "corridor.cli.main", *args, "--port", str(port), "--json"],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    lines = [line for line in done.stdout.splitlines() if line.strip()]
    return done.returncode, json.loads(lines[-1]) if lines else None, done.stderr


def tasks(port: int) -> dict[str, dict[str, Any]]:
    code, listed, err = cli("task", "list", "--limit", "200", port=port)
    assert code == 0, err
    return {row["task_id"]: row for row in listed["tasks"]}


def wait_for(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(1.0)
    raise AssertionError(f"timed out waiting for {what}")


def submit_with_id(port: int, stops: str, *, request_id: str) -> str:
    """A submission with a request id of our choosing, from this process over Zenoh (the CLI
    makes a new one each run); the task id of the reply."""
    from corridor.cli.client import add_client_arguments, ask, header
    from corridor.protocol.messages import TaskReply, TaskSubmit

    parser = argparse.ArgumentParser()
    add_client_arguments(parser)
    args = parser.parse_args(["--port", str(port), "--timeout", "20"])
    request = TaskSubmit(**header(args), stops=tuple(stops.split(",")), earliest_start_s=0.0, request_id=request_id)
    reply = ask(args, "task_submit", request, TaskReply)
    assert not reply.error and reply.task_id, reply.error
    return reply.task_id


def serving(port: int) -> bool:
    return cli("task", "list", "--timeout", "2", port=port)[0] == 0


def test_the_service_takes_tasks_admits_dismisses_and_survives_a_host_kill(tmp_path: Path) -> None:
    port = pick_free_port()
    state = tmp_path / "state"
    host_args = ["host", "--agents", "3", "--map-source", "truth", "--port", str(port), "--state", str(state),
                 "--json", *FAST]  # fmt: skip

    def agent(agent_id: str, index: int) -> list[str]:
        return ["agent", "--id", agent_id, "--index", str(index), "--fleet-size", "4", "--port", str(port)]

    with ExitStack() as stack:
        host = stack.enter_context(process(host_args, tmp_path / "host1"))
        agents = {f"r{i}": stack.enter_context(process(agent(f"r{i}", i - 1), tmp_path / f"r{i}")) for i in (1, 2, 3)}
        wait_for(lambda: serving(port), 90, "the service to answer")

        # refusals name their reason; nothing is queued for them
        code, reply, err = cli("task", "submit", "--stops", "dock:999", port=port)
        assert code == 1 and "unknown stop" in reply["error"], err
        code, reply, _ = cli("task", "submit", "--stops", "xy:5000,5000", port=port)
        assert code == 1 and "no dock within" in reply["error"]
        code, reply, _ = cli("task", "submit", "--stops", "dock:1", "--agent", "r9", port=port)
        assert code == 1 and "no agent 'r9'" in reply["error"]

        submitted = []
        for stops in ("dock:1,dock:4", "dock:2", "dock:5,dock:0"):
            code, reply, err = cli("task", "submit", "--stops", stops, port=port)
            assert code == 0 and reply["task_id"], err
            submitted.append(reply["task_id"])
        # a submission sent again with its request id (its reply lost, or late) makes no second task
        twice = [submit_with_id(port, "dock:2", request_id="again-1") for _ in range(2)]
        assert twice[0] == twice[1] and twice[0] in tasks(port) and twice[0] not in submitted
        code, later, _ = cli("task", "submit", "--stops", "dock:3", "--after", "1000000", port=port)
        assert code == 0
        code, reply, _ = cli("task", "cancel", later["task_id"], port=port)
        assert code == 0 and reply["error"] is None
        assert tasks(port)[later["task_id"]]["state"] == "cancelled"
        code, reply, _ = cli("task", "cancel", later["task_id"], port=port)
        assert code == 1 and "cancelled already" in reply["error"]

        # an agent joins the running service and takes a task pinned to it
        agents["r4"] = stack.enter_context(process(agent("r4", 3), tmp_path / "r4"))
        wait_for(lambda: cli("task", "submit", "--stops", "dock:6", "--agent", "r4", port=port)[0] == 0, 60,
                 "r4 to be admitted")  # fmt: skip

        # r2 dismissed with a task: it finishes it, parks and its process ends
        code, pinned, _ = cli("task", "submit", "--stops", "dock:7", "--agent", "r2", port=port)
        assert code == 0
        code, reply, _ = cli("fleet", "dismiss", "r2", port=port)
        assert code == 0 and reply["error"] is None
        wait_for(lambda: agents["r2"].poll() is not None, 150, "r2 to leave after its task")
        assert agents["r2"].returncode == 0
        assert tasks(port)[pinned["task_id"]]["state"] == "done"

        # the host dies with queued and active tasks; a new one on the same state finishes them
        for stops in ("dock:3,dock:1", "dock:4", "dock:0,dock:2"):
            assert cli("task", "submit", "--stops", stops, port=port)[0] == 0
        before = tasks(port)
        assert any(row["state"] in ("queued", "assigned", "active") for row in before.values()), before
        host.send_signal(signal.SIGKILL)
        host.wait(timeout=10)
        host = stack.enter_context(process(host_args, tmp_path / "host2"))
        wait_for(lambda: serving(port), 90, "the restarted service to answer")
        after = tasks(port)
        assert set(after) == set(before)
        assert submit_with_id(port, "dock:2", request_id="again-1") == twice[0]  # remembered through the kill
        wait_for(lambda: all(row["state"] in ("done", "cancelled") for row in tasks(port).values()), 240,
                 "every task to be done after the restart")  # fmt: skip
        code, status, _ = cli("status", port=port)
        assert code == 0 and status["tasks"]["done"] == len(after) - 1 and status["reservations"]["rows"] >= 3
        host.send_signal(signal.SIGTERM)  # a service stopped is not a failed run
        assert host.wait(timeout=60) == 0, (tmp_path / "host2.err").read_text()[-3000:]
        summary = json.loads((tmp_path / "host2.out").read_text().strip().splitlines()[-1])
        assert summary["failure"] is None and summary["conflicts"] == 0
        assert summary["min_separation_margin_m"] is None or summary["min_separation_margin_m"] >= 0
        assert summary["tasks"]["done"] == len(after) - 1
        for agent_id, proc in agents.items():  # the robots keep running through a host restart or stop
            assert agent_id == "r2" or proc.poll() is None, agent_id
