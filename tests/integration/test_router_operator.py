"""The operator identity through a real secured `corridor router` (usrpwd and mutual TLS).

deploy/make_acl.py `--operators NAME` grants an operator the task and fleet interface
(protocol/keys.py: task_submit, task_cancel, task_query, fleet_command; the task_events stream,
host_status and host_reservations) and nothing else; agents get none of host/task/** or
host/fleet/**. A stand-in host (real zenoh queryables, declared with the host identity) answers
on those keys. The operator's queries are answered; the same queries with an agent's identity
never reach the host; an agent's subscription to the task events gets nothing; neither an agent
nor an operator can pose as the host (a queryable on the interface), fake a task event, or
command a robot. "Never reached" is a fact, not a timeout: every refusal is followed on the same
link by an allowed message whose arrival proves the refused one would have arrived first. The
same scenario through a router with the access control off shows every refusal would otherwise
pass: the test can fail.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from corridor.protocol.codec import decode, encode
from corridor.protocol.keys import Keys
from corridor.protocol.messages import TaskReply, TaskSubmit
from corridor.protocol.transport import Bus, Inbox, Received, load_config, open_bus
from tests.integration.router_util import (
    DEPLOY,
    RouterProcess,
    client_config,
    load_make_acl,
    pick_free_port,
)

SHIPPED = Keys("default")
AGENT_QUERY_TIMEOUT_S = 1.0  # the refused queries: what they did not get is proved on the host's side


def _submit(seq: int) -> bytes:
    return encode(
        TaskSubmit(
            agent_id="operator", seq=seq, stamp_ns=time.time_ns(), stops=("dock:3", "dock:7"),
            earliest_start_s=0.0, request_id=f"req-{seq}",
        )
    )  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class OperatorTraffic:
    operator_submit: tuple[bytes, ...]  # replies to the operator's first submit
    operator_other: dict[str, tuple[bytes, ...]]  # replies to its cancel, query, fleet command, reservations
    agent_replies: dict[str, tuple[bytes, ...]]  # replies to r1's queries on the operator interface
    reached_host: tuple[tuple[str, bytes], ...]  # (key, payload) of every query the host's queryables got
    operator_events: tuple[bytes, ...]  # on host/task/events, at the operator (its own puts excluded)
    agent_events: tuple[bytes, ...]  # on host/task/events, at r1 (its own puts excluded)
    host_events: tuple[bytes, ...]  # on host/task/events, at the host (from others)
    agent_cmds: tuple[bytes, ...]  # on agent/r1/cmd, at r1
    agent_status: tuple[bytes, ...]  # on host/status, at r1
    second_submit: tuple[bytes, ...]  # the operator's submit to every queryable, after r1 posed as the host
    host_cancel_all: tuple[bytes, ...]  # the host's cancel to every queryable, after the operator posed as it


async def _until(inbox: Inbox[Received], payload: bytes) -> list[Received]:
    seen: list[Received] = []
    while True:
        sample = await inbox.get()
        seen.append(sample)
        if sample.payload == payload:
            return seen


async def _put_until(bus: Bus, key: str, payload: bytes, inbox: Inbox[Received]) -> list[Received]:
    """Publish until the first copy arrives (routes through the router take a moment to form)."""
    waiter = asyncio.ensure_future(_until(inbox, payload))
    try:
        while not waiter.done():
            bus.put(key, payload)
            await asyncio.wait({waiter}, timeout=0.05)
        return await waiter
    finally:
        waiter.cancel()


def _drain(inbox: Inbox[Received], seen: list[Received]) -> list[bytes]:
    while (sample := inbox.get_nowait()) is not None:
        seen.append(sample)
    return [s.payload for s in seen]


async def _query_all(bus: Bus, key: str, payload: bytes, timeout_s: float = 5.0) -> tuple[bytes, ...]:
    """Every queryable's reply (target ALL, no consolidation): who answers, not only the best one."""

    def get() -> tuple[bytes, ...]:
        replies = bus.session.get(
            key, payload=payload, target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s,
        )  # fmt: skip
        return tuple(r.ok.payload.to_bytes() for r in replies if r.ok is not None)

    return await asyncio.to_thread(get)


async def operator_scenario(
    keys: Keys, *, host: zenoh.Config, operator: zenoh.Config, agent: zenoh.Config, timeout_s: float = 30.0
) -> OperatorTraffic:
    """The host serves the operator interface; the operator uses it; agent r1 tries to."""
    async with open_bus(host) as h, open_bus(operator) as op, open_bus(agent) as r1:
        reached: list[tuple[str, bytes]] = []
        submitted = 0

        async def answer_submit(payload: bytes | None) -> bytes:
            nonlocal submitted
            reached.append((keys.task_submit, payload or b""))
            request = decode(payload or b"", expect=TaskSubmit)  # a real TaskSubmit, or the query fails
            submitted += 1
            reply = TaskReply(
                agent_id="host", seq=submitted, stamp_ns=time.time_ns(), task_id=f"t{submitted}", error=""
            )
            assert request.stops == ("dock:3", "dock:7")
            return encode(reply)

        def answer(key: str) -> object:
            async def handler(payload: bytes | None) -> bytes:
                reached.append((key, payload or b""))
                return b"host answers " + key.removeprefix(f"{keys.prefix}/host/").encode()

            return handler

        h.serve(keys.task_submit, answer_submit)
        for key in (keys.task_cancel, keys.task_query, keys.fleet_command, keys.host_reservations, keys.host_plan):
            h.serve(key, answer(key))  # type: ignore[arg-type]
        host_events = h.subscribe(keys.task_events)
        op_events = op.subscribe(keys.task_events)
        op_status = op.subscribe(keys.host_status)
        r1_events = r1.subscribe(keys.task_events)
        r1_status = r1.subscribe(keys.host_status)
        r1_cmd = r1.subscribe(keys.agent_cmd("r1"))
        async with asyncio.timeout(timeout_s):
            # The host's queryables were declared before these puts on its link: once the status
            # reaches both clients, the router knows the queryables and both subscriptions.
            await _put_until(h, keys.host_status, b"status 1", op_status)
            seen_status = await _put_until(h, keys.host_status, b"status 2", r1_status)

            operator_submit = tuple(await op.query(keys.task_submit, _submit(1)))
            operator_other = {
                "cancel": tuple(await op.query(keys.task_cancel, b"op cancel")),
                "query": tuple(await op.query(keys.task_query, b"op query")),
                "fleet": tuple(await op.query(keys.fleet_command, b"op dismiss r1")),
                "reservations": tuple(await op.query(keys.host_reservations, b"op reservations")),
            }

            # r1 tries the operator interface, poses as the host, fakes an event ...
            agent_keys = {
                "submit": keys.task_submit,
                "cancel": keys.task_cancel,
                "query": keys.task_query,
                "fleet": keys.fleet_command,
            }
            answers = await asyncio.gather(
                *(
                    r1.query(key, b"agent " + name.encode(), timeout_s=AGENT_QUERY_TIMEOUT_S)
                    for name, key in agent_keys.items()
                )
            )
            agent_replies = {name: tuple(got) for name, got in zip(agent_keys, answers, strict=True)}

            async def forged(payload: bytes | None) -> bytes:
                return b"forged reply"

            r1.serve(keys.task_submit, forged)
            r1.put(keys.task_events, b"forged event by r1")
            # ... and so does the operator, with commands and status on top
            op.serve(keys.task_cancel, forged)
            op.put(keys.task_events, b"forged event by operator")
            op.put(keys.agent_cmd("r1"), b"forged cmd by operator")
            op.put(keys.host_status, b"forged status by operator")

            # Barriers: r1's allowed query leaves r1's link after its refused ones; the operator's
            # after its own. Their replies prove that what was refused would have reached the host.
            plan = await r1.query(keys.host_plan, b"r1 plan")
            assert plan, "r1's allowed query got no reply"
            listed = await op.query(keys.task_query, b"op query after")
            assert listed, "the operator's allowed query got no reply"
            # The host's own messages leave the router after anything the forgeries caused.
            got_op_events = await _put_until(h, keys.task_events, b"event 1", op_events)
            got_cmds = await _put_until(h, keys.agent_cmd("r1"), b"legit cmd", r1_cmd)
            seen_status += await _put_until(h, keys.host_status, b"status 3", r1_status)
            second_submit = await _query_all(op, keys.task_submit, _submit(2))
            host_cancel_all = await _query_all(h, keys.task_cancel, b"host cancel")
        host_got = _drain(host_events, [])
        r1_got = _drain(r1_events, [])
        op_got = _drain(op_events, got_op_events)
        cmds = _drain(r1_cmd, got_cmds)
        status = _drain(r1_status, seen_status)
    return OperatorTraffic(
        operator_submit=operator_submit,
        operator_other=operator_other,
        agent_replies=agent_replies,
        reached_host=tuple(reached),
        operator_events=tuple(p for p in op_got if p != b"forged event by operator"),  # local delivery
        agent_events=tuple(p for p in r1_got if p != b"forged event by r1"),  # local delivery
        host_events=tuple(p for p in host_got if p != b"event 1"),  # its own, delivered locally
        agent_cmds=tuple(cmds),
        agent_status=tuple(status),
        second_submit=second_submit,
        host_cancel_all=host_cancel_all,
    )


def assert_operator_only(traffic: OperatorTraffic, keys: Keys) -> None:
    """The operator's requests are answered; nothing of r1 reaches the interface; no forgery lands."""
    assert len(traffic.operator_submit) == 1
    reply = decode(traffic.operator_submit[0], expect=TaskReply)
    assert reply.task_id == "t1" and reply.error == ""
    assert traffic.operator_other == {
        "cancel": (b"host answers task/cancel",),
        "query": (b"host answers task/query",),
        "fleet": (b"host answers fleet/command",),
        "reservations": (b"host answers reservations",),
    }
    assert traffic.agent_replies == {"submit": (), "cancel": (), "query": (), "fleet": ()}
    reached = [payload for _, payload in traffic.reached_host]
    assert not [p for p in reached if p.startswith(b"agent ")], traffic.reached_host
    assert (keys.host_plan, b"r1 plan") in traffic.reached_host  # the barrier itself got through
    assert traffic.agent_events == ()  # r1's subscription to the task events was refused
    assert traffic.operator_events and set(traffic.operator_events) == {b"event 1"}  # no forged one
    assert traffic.host_events == ()
    assert set(traffic.agent_cmds) == {b"legit cmd"}
    assert b"forged status by operator" not in traffic.agent_status and b"status 3" in traffic.agent_status
    assert len(traffic.second_submit) == 1 and decode(traffic.second_submit[0], expect=TaskReply).task_id == "t2"
    assert traffic.host_cancel_all == (b"host answers task/cancel",)


async def test_operator_may_use_the_task_interface_agents_may_not(tmp_path: Path) -> None:
    """The shipped deploy/ configs (user/password, demo passwords) on a free loopback port."""
    endpoint = f"tcp/127.0.0.1:{pick_free_port()}"
    with RouterProcess(["--config", "deploy/router.json5", "--listen", endpoint]):
        traffic = await operator_scenario(
            SHIPPED,
            host=client_config(DEPLOY / "host.json5", endpoint),
            operator=client_config(DEPLOY / "operators" / "operator.json5", endpoint),
            agent=client_config(DEPLOY / "agents" / "r1.json5", endpoint),
        )
    assert_operator_only(traffic, SHIPPED)


async def test_without_access_control_the_agent_reaches_the_task_interface(tmp_path: Path) -> None:
    """The control: a generated deployment (random passwords) with the access control switched off."""
    make_acl = load_make_acl()
    keys = Keys("ctl")
    endpoint = f"tcp/127.0.0.1:{pick_free_port()}"
    deployment = make_acl.Deployment(
        fleet="ctl",
        agent_ids=("r1",),
        operator_ids=("wms",),
        router_listen=(endpoint,),
        connect=(endpoint,),
        credentials_path=str(tmp_path / "credentials.txt"),
    )
    make_acl.write_deployment(deployment, tmp_path)
    assert set(make_acl.read_credentials(tmp_path / "credentials.txt")) == {"host", "r1", "wms"}
    open_router = make_acl.router_config(deployment)
    open_router["access_control"]["enabled"] = False
    (tmp_path / "router-open.json5").write_text(json.dumps(open_router))
    with RouterProcess(["--config", str(tmp_path / "router-open.json5")]):
        traffic = await operator_scenario(
            keys,
            host=load_config(tmp_path / "host.json5"),
            operator=load_config(tmp_path / "operators" / "wms.json5"),
            agent=load_config(tmp_path / "agents" / "r1.json5"),
        )
    assert traffic.agent_replies["cancel"] == (b"host answers task/cancel",)
    assert traffic.agent_replies["fleet"] == (b"host answers fleet/command",)
    assert (keys.task_cancel, b"agent cancel") in traffic.reached_host
    assert b"event 1" in traffic.agent_events
    assert b"forged event by r1" in traffic.host_events and b"forged event by operator" in traffic.host_events
    assert b"forged event by r1" in traffic.operator_events
    assert b"forged cmd by operator" in traffic.agent_cmds
    assert b"forged status by operator" in traffic.agent_status
    assert b"forged reply" in traffic.second_submit
    assert b"forged reply" in traffic.host_cancel_all


async def test_the_explicit_deny_holds_when_agent_rules_are_widened(tmp_path: Path) -> None:
    """Two layers keep agents off the interface: their allow rules name host/status, host/plan and
    host/reservations only, and an explicit deny covers host/task/** and host/fleet/** (deny wins in
    Zenoh). With the allow rules widened back to host/** the deny alone still refuses all of it."""
    make_acl = load_make_acl()
    keys = Keys("wide")
    endpoint = f"tcp/127.0.0.1:{pick_free_port()}"
    deployment = make_acl.Deployment(
        fleet="wide",
        agent_ids=("r1",),
        operator_ids=("wms",),
        router_listen=(endpoint,),
        connect=(endpoint,),
        credentials_path=str(tmp_path / "credentials.txt"),
    )
    make_acl.write_deployment(deployment, tmp_path)
    router = make_acl.router_config(deployment)
    widened = 0
    for rule in router["access_control"]["rules"]:
        if rule["id"].startswith("r1/"):
            before = list(rule["key_exprs"])
            rule["key_exprs"] = [
                f"{keys.prefix}/host/**" if k.startswith(f"{keys.prefix}/host/") else k for k in before
            ]
            widened += rule["key_exprs"] != before
    assert widened >= 3  # subscribe, data, declarations (and query, reply)
    (tmp_path / "router-wide.json5").write_text(json.dumps(router))
    with RouterProcess(["--config", str(tmp_path / "router-wide.json5")]):
        traffic = await operator_scenario(
            keys,
            host=load_config(tmp_path / "host.json5"),
            operator=load_config(tmp_path / "operators" / "wms.json5"),
            agent=load_config(tmp_path / "agents" / "r1.json5"),
        )
    assert_operator_only(traffic, keys)


def test_make_acl_rejects_bad_operator_names(tmp_path: Path) -> None:
    cases = [
        (["--agents", "r1", "--operators", "ops/1"], "invalid operator name"),
        (["--agents", "r1", "--operators", "host"], "reserved"),
        (["--agents", "r1", "--operators", "r1"], "also an agent id"),
        (["--agents", "r2", "--group", "sim=r1", "--operators", "sim"], "also an agent id or a group name"),
        (["--agents", "r1", "--operators", "a,a"], "duplicate operator"),
    ]
    for args, problem in cases:
        done = subprocess.run(
            ["python3", str(DEPLOY / "make_acl.py"), *args, "--out", str(tmp_path / "out")],
            capture_output=True,
            text=True,
            check=False,
        )
        assert done.returncode == 2 and problem in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed: no test certificates")
async def test_operator_over_mutual_tls(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """deploy/tls/ (certificate common names): the operator's certificate from make-test-certs.sh."""
    done = subprocess.run(
        ["bash", str(DEPLOY / "make-test-certs.sh"), str(tmp_path / "deploy" / "certs"), "r1", "operator"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    monkeypatch.chdir(tmp_path)  # the shipped configs name deploy/certs/... relative to the working directory
    endpoint = f"tls/127.0.0.1:{pick_free_port()}"
    with RouterProcess(["--config", str(DEPLOY / "tls" / "router.json5"), "--listen", endpoint], cwd=tmp_path):
        traffic = await operator_scenario(
            SHIPPED,
            host=client_config(DEPLOY / "tls" / "host.json5", endpoint),
            operator=client_config(DEPLOY / "tls" / "operators" / "operator.json5", endpoint),
            agent=client_config(DEPLOY / "tls" / "agents" / "r1.json5", endpoint),
        )
    assert_operator_only(traffic, SHIPPED)
