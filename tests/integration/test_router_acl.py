"""`corridor router` with user/password authentication and access control, as a real process.

The shipped deploy/router.json5 (made by deploy/make_acl.py, demo passwords) runs on a free
loopback port; the host and agents r1, r2 connect with the shipped client configs. Legitimate
traffic flows; r2's forgeries (commands, a scan in r1's name, a foreign liveliness token, a
subscription to r1's commands) never arrive. The same scenario through a router whose access
control is off shows that every forgery would otherwise arrive: the test can fail.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from corridor.protocol.errors import TransportError
from corridor.protocol.keys import Keys
from corridor.protocol.transport import LivelinessEvent, load_config, open_bus
from tests.integration.procs import corridor, json_summary, reaped
from tests.integration.router_util import (
    DEPLOY,
    REPO,
    RouterProcess,
    assert_forgeries_refused,
    client_config,
    exchange_and_forge,
    load_make_acl,
    pick_free_port,
    run_router_cli,
)

SHIPPED = Keys("default")
SHIPPED_AGENTS = "r1,r2,r3,r4,r5,r6"
SHIPPED_OPERATORS = "operator"


@pytest.fixture(scope="module")
def shipped_router() -> Iterator[str]:
    """deploy/router.json5 in a `corridor router` process; yields the endpoint it listens on."""
    endpoint = f"tcp/127.0.0.1:{pick_free_port()}"
    with RouterProcess(["--config", "deploy/router.json5", "--listen", endpoint, "--watch", "default"]):
        yield endpoint


async def test_acl_passes_legitimate_traffic_and_refuses_forgeries(shipped_router: str) -> None:
    traffic = await exchange_and_forge(
        SHIPPED,
        host=client_config(DEPLOY / "host.json5", shipped_router),
        r1=client_config(DEPLOY / "agents" / "r1.json5", shipped_router),
        r2=client_config(DEPLOY / "agents" / "r2.json5", shipped_router),
    )
    assert_forgeries_refused(traffic, SHIPPED)


@pytest.mark.parametrize(
    ("user", "password"),
    [("r1", "not-r1s-password"), ("r1", "r2-demo"), ("intruder", "x"), (None, None)],
    ids=["wrong-password", "another-agents-password", "unknown-user", "no-credentials"],
)
async def test_bad_credentials_cannot_connect(
    shipped_router: str, user: str | None, password: str | None
) -> None:
    auth = {"user": user, "password": password} if user is not None else {"user": None, "password": None}
    config = client_config(
        DEPLOY / "agents" / "r1.json5", shipped_router, overrides={"transport/auth/usrpwd": auth}
    )
    with pytest.raises(TransportError, match="cannot open"):
        async with open_bus(config):
            pass


async def test_without_access_control_every_forgery_arrives(tmp_path: Path) -> None:
    """The control: a generated deployment (random passwords) with access control switched off."""
    make_acl = load_make_acl()
    keys = Keys("ctl")
    endpoint = f"tcp/127.0.0.1:{pick_free_port()}"
    deployment = make_acl.Deployment(
        fleet="ctl",
        agent_ids=("r1", "r2"),
        router_listen=(endpoint,),
        connect=(endpoint,),
        credentials_path=str(tmp_path / "credentials.txt"),
    )
    make_acl.write_deployment(deployment, tmp_path)
    passwords = make_acl.read_credentials(tmp_path / "credentials.txt")
    assert set(passwords) == {"host", "r1", "r2"} and len(set(passwords.values())) == 3
    assert all(len(pw) >= 20 and not pw.endswith("-demo") for pw in passwords.values())
    open_router = make_acl.router_config(deployment)
    open_router["access_control"]["enabled"] = False
    (tmp_path / "router-open.json5").write_text(json.dumps(open_router))
    with RouterProcess(["--config", str(tmp_path / "router-open.json5")]):
        traffic = await exchange_and_forge(
            keys,
            host=load_config(tmp_path / "host.json5"),
            r1=load_config(tmp_path / "agents" / "r1.json5"),
            r2=load_config(tmp_path / "agents" / "r2.json5"),
        )
    assert b"forged cmd to r1" in traffic.r1_cmds
    assert b"legit 2" in traffic.r1_cmds
    assert b"legit 2" in traffic.r2_spied
    assert (keys.agent_scan("r1"), b"forged scan of r1") in traffic.host_scans
    assert (keys.agent_cmd("r2"), b"forged cmd to r2") in traffic.host_cmds
    assert keys.alive_agent("r9") in traffic.alive


def test_shipped_configs_load_and_match_the_generator(tmp_path: Path) -> None:
    shipped = sorted(DEPLOY.rglob("*.json5"))
    assert len(shipped) >= 3 + 2 * 9  # plain trio, and router + host + 6 agents + 1 operator twice
    for path in shipped:
        zenoh.Config.from_file(str(path))  # raises on any unknown field or bad value
    runs = {
        "usrpwd": ["--out", str(tmp_path / "usrpwd"), "--credentials-path", "deploy/credentials.txt"],
        "tls": ["--out", str(tmp_path / "tls"), "--auth", "tls"],
    }
    extra = {"usrpwd": ["--demo-passwords", "--listen", "tcp/127.0.0.1:7447"], "tls": []}
    for name, args in runs.items():
        done = subprocess.run(
            [sys.executable, str(DEPLOY / "make_acl.py"), "--agents", SHIPPED_AGENTS, "--operators", SHIPPED_OPERATORS]
            + [*args, *extra[name]],
            capture_output=True,
            text=True,
            check=False,
            cwd=REPO,
        )
        assert done.returncode == 0, done.stderr
    pairs = [(tmp_path / "usrpwd", DEPLOY), (tmp_path / "tls", DEPLOY / "tls")]
    for generated, committed in pairs:
        for path in sorted(generated.rglob("*")):
            if path.is_file():
                relative = path.relative_to(generated)
                assert (committed / relative).read_text() == path.read_text(), (
                    f"{committed / relative} is stale"
                )


def test_make_acl_rejects_bad_ids(tmp_path: Path) -> None:
    for agents, problem in [("r1,r/2", "invalid agent id"), ("r1,host", "reserved"), ("r1,r1", "duplicate")]:
        done = subprocess.run(
            [sys.executable, str(DEPLOY / "make_acl.py"), "--agents", agents, "--out", str(tmp_path)],
            capture_output=True,
            text=True,
            check=False,
        )
        assert done.returncode == 2 and problem in done.stderr and "Traceback" not in done.stderr


def test_router_cli_bad_config_exits_2(tmp_path: Path) -> None:
    (tmp_path / "broken.json5").write_text(
        '{mode: "router", listen: {endpoints: ["tcp/127.0.0.1:1"]}, bogus: 1}'
    )
    (tmp_path / "client.json5").write_text('{mode: "client"}')
    cases = [
        (["--config", str(tmp_path / "missing.json5")], "does not exist"),
        (["--config", str(tmp_path / "broken.json5")], "unknown field `bogus`"),
        (["--config", str(tmp_path / "client.json5")], "needs 'router'"),
        (["--listen", "nonsense"], "is not a Zenoh endpoint"),
        (["--watch", "a/b"], "invalid fleet"),
        # run in tmp_path, where the relative deploy/certs/... do not exist
        (["--config", str(DEPLOY / "tls" / "router.json5")], "root_ca_certificate"),
    ]
    for args, problem in cases:
        done = run_router_cli(args, cwd=tmp_path)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2, done.stderr
        assert len(lines) == 1 and problem in lines[0], done.stderr


@pytest.mark.parametrize(
    "config", [["--config", "deploy/router-plain.json5"], []], ids=["plain-config", "no-config"]
)
async def test_plain_configs_exchange_through_the_router(config: list[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{pick_free_port()}"
    keys = Keys("plain")
    with RouterProcess([*config, "--listen", endpoint]):
        async with (
            open_bus(client_config(DEPLOY / "host-plain.json5", endpoint)) as host,
            open_bus(client_config(DEPLOY / "agent-plain.json5", endpoint)) as agent,
        ):
            scans = host.subscribe(keys.all_scans)
            async with asyncio.timeout(10):
                while scans.qsize() == 0:
                    agent.put(keys.agent_scan("r1"), b"hello")
                    await asyncio.sleep(0.05)
                sample = await scans.get()
    assert sample.key == keys.agent_scan("r1") and sample.payload == b"hello"


async def test_a_group_identity_acts_for_its_agents_only(tmp_path: Path) -> None:
    """`--group sim=r1,r3`: one session (corridor agent --count) speaks for r1 and r3, not for r2."""
    make_acl = load_make_acl()
    keys = Keys("grp")
    endpoint = f"tcp/127.0.0.1:{pick_free_port()}"
    deployment = make_acl.Deployment(
        fleet="grp",
        agent_ids=("r2",),
        groups=(("sim", ("r1", "r3")),),
        router_listen=(endpoint,),
        connect=(endpoint,),
        credentials_path=str(tmp_path / "credentials.txt"),
    )
    make_acl.write_deployment(deployment, tmp_path)
    assert sorted(p.name for p in (tmp_path / "agents").iterdir()) == ["r2.json5", "sim.json5"]
    with RouterProcess(["--config", str(tmp_path / "router.json5")]):
        traffic = await exchange_and_forge(
            keys,
            host=load_config(tmp_path / "host.json5"),
            r1=load_config(tmp_path / "agents" / "sim.json5"),
            r2=load_config(tmp_path / "agents" / "r2.json5"),
        )
        assert_forgeries_refused(traffic, keys)
        async with (
            open_bus(load_config(tmp_path / "host.json5")) as host,
            open_bus(load_config(tmp_path / "agents" / "sim.json5")) as sim,
        ):
            scans = host.subscribe(keys.all_scans)
            async with asyncio.timeout(10):
                while scans.qsize() == 0:
                    sim.put(keys.agent_scan("r3"), b"r3 scan")
                    await asyncio.sleep(0.05)
                sample = await scans.get()
    assert sample.key == keys.agent_scan("r3") and sample.payload == b"r3 scan"


async def test_clients_reconnect_after_a_router_restart() -> None:
    """Changing the ACL means restarting the router: clients come back and re-declare their token."""
    endpoint = f"tcp/127.0.0.1:{pick_free_port()}"
    router_args = ["--config", "deploy/router.json5", "--listen", endpoint]
    first = RouterProcess(router_args).__enter__()
    first_running = True
    try:
        async with (
            open_bus(client_config(DEPLOY / "host.json5", endpoint)) as host,
            open_bus(client_config(DEPLOY / "agents" / "r1.json5", endpoint)) as agent,
        ):
            alive = host.watch_liveliness(SHIPPED.alive_agents)
            scans = host.subscribe(SHIPPED.all_scans)
            agent.declare_token(SHIPPED.alive_agent("r1"))
            async with asyncio.timeout(10):
                assert await alive.get() == LivelinessEvent(SHIPPED.alive_agent("r1"), True)
            first_running = False
            first.__exit__(None, None, None)  # the router goes away under the open sessions
            async with asyncio.timeout(10):
                assert await alive.get() == LivelinessEvent(SHIPPED.alive_agent("r1"), False)
            with RouterProcess(router_args):
                async with asyncio.timeout(15):
                    assert await alive.get() == LivelinessEvent(SHIPPED.alive_agent("r1"), True)
                    while scans.qsize() == 0:
                        agent.put(SHIPPED.agent_scan("r1"), b"back")
                        await asyncio.sleep(0.05)
                    sample = await scans.get()
                assert sample.payload == b"back"
    finally:
        if first_running:
            first.__exit__(None, None, None)


def test_corridor_host_and_agents_run_through_the_secured_router(tmp_path: Path) -> None:
    """The real `corridor host` and `corridor agent` processes with the shipped secured configs."""
    endpoint = f"tcp/127.0.0.1:{pick_free_port()}"
    for name in ("host.json5", "agents/r1.json5", "agents/r2.json5"):
        text = (DEPLOY / name).read_text()
        assert "tcp/127.0.0.1:7447" in text
        (tmp_path / Path(name).name).write_text(text.replace("tcp/127.0.0.1:7447", endpoint))
    with RouterProcess(["--config", "deploy/router.json5", "--listen", endpoint]):
        agents = [
            corridor(
                "agent", "--id", agent_id, "--fleet-size", "2", "--zenoh", str(tmp_path / f"{agent_id}.json5")
            )
            for agent_id in ("r1", "r2")
        ]
        host_args = [
            "--missions",
            "0",
            "--agents",
            "2",
            "--steps",
            "4",
            "--json",
            "--round-timeout",
            "5",
            "--startup-timeout",
            "15",
        ]
        host = corridor("host", *host_args, "--zenoh", str(tmp_path / "host.json5"))
        with reaped(host, *agents):
            out, err = host.communicate(timeout=60)
            assert host.returncode == 0, err
            for agent in agents:
                agent.wait(timeout=15)  # dismissed by the host: the commands got through
    summary = json_summary(out)
    assert summary["agents"] == 2 and summary["failure"] is None
    assert summary["late_scans"] == 0 and summary["bad_messages"] == {}
    assert summary["scans"] >= 2 * 4  # every round heard both agents through the router
