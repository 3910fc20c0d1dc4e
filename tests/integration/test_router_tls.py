"""`corridor router` over TLS with certificates from deploy/make-test-certs.sh, as a real process.

One-way TLS: a client that trusts the test CA connects and exchanges messages; one that does not
(the default WebPKI roots) cannot. Mutual TLS with access control by certificate common name:
the shipped deploy/tls/ configs (relative paths deploy/certs/..., resolved in a temporary working
directory holding freshly made certificates) carry legitimate traffic and refuse r2's forgeries;
a client without a certificate, or with one from another CA, cannot connect.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
from pathlib import Path

import pytest

from corridor.protocol.errors import TransportError
from corridor.protocol.keys import Keys
from corridor.protocol.transport import load_config, open_bus
from tests.integration.router_util import (
    DEPLOY,
    RouterProcess,
    assert_forgeries_refused,
    client_config,
    exchange_and_forge,
    load_make_acl,
    pick_free_port,
)

pytestmark = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl is not installed: no test certificates"
)


def make_certs(out: Path, *agent_ids: str) -> Path:
    done = subprocess.run(
        ["bash", str(DEPLOY / "make-test-certs.sh"), str(out), *agent_ids],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A working directory with deploy/certs/ (CA, router, host, r1, r2) and other-ca/ (r1)."""
    root = tmp_path_factory.mktemp("tls")
    make_certs(root / "deploy" / "certs", "r1", "r2")
    make_certs(root / "other-ca", "r1")
    return root


def test_make_test_certs_rejects_bad_ids(tmp_path: Path) -> None:
    for agent_id in ("r/1", "host"):
        done = subprocess.run(
            ["bash", str(DEPLOY / "make-test-certs.sh"), str(tmp_path), agent_id],
            capture_output=True,
            text=True,
            check=False,
        )
        assert done.returncode == 2 and agent_id in done.stderr
    assert not list(tmp_path.iterdir())


def test_make_test_certs_adds_an_agent_under_the_same_ca(tmp_path: Path) -> None:
    make_certs(tmp_path, "r1")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    make_certs(tmp_path, "r1", "r7")
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert set(after) - set(before) == {"r7.pem", "r7-key.pem"}
    assert all(after[name] == content for name, content in before.items())  # nothing re-made
    done = subprocess.run(
        [
            "openssl",
            "verify",
            "-CAfile",
            str(tmp_path / "ca.pem"),
            str(tmp_path / "r7.pem"),
            str(tmp_path / "r1.pem"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    subject = subprocess.run(
        ["openssl", "x509", "-noout", "-subject", "-in", str(tmp_path / "r7.pem")],
        capture_output=True,
        text=True,
        check=True,
    )
    assert subject.stdout.strip().endswith("CN=r7") or subject.stdout.strip().endswith("CN = r7")


async def test_one_way_tls_with_the_test_ca(workdir: Path, tmp_path: Path) -> None:
    certs = workdir / "deploy" / "certs"
    endpoint = f"tls/127.0.0.1:{pick_free_port()}"
    router = {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "listen_private_key": str(certs / "router-key.pem"),
                    "listen_certificate": str(certs / "router.pem"),
                }
            }
        },
    }
    (tmp_path / "router.json5").write_text(json.dumps(router))
    trusting = {"transport/link/tls": {"root_ca_certificate": str(certs / "ca.pem")}}
    keys = Keys("tls")
    with RouterProcess(["--config", str(tmp_path / "router.json5")]):
        async with (
            open_bus(client_config(DEPLOY / "agent-plain.json5", endpoint, overrides=trusting)) as host,
            open_bus(client_config(DEPLOY / "agent-plain.json5", endpoint, overrides=trusting)) as agent,
        ):
            scans = host.subscribe(keys.all_scans)
            async with asyncio.timeout(10):
                while scans.qsize() == 0:
                    agent.put(keys.agent_scan("r1"), b"over tls")
                    await asyncio.sleep(0.05)
                sample = await scans.get()
            assert sample.key == keys.agent_scan("r1") and sample.payload == b"over tls"
        # a client that trusts only the default WebPKI roots refuses the test CA's router
        with pytest.raises(TransportError, match="cannot open"):
            async with open_bus(client_config(DEPLOY / "agent-plain.json5", endpoint)):
                pass


async def test_shipped_mtls_configs_with_access_control(
    workdir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(workdir)  # the shipped configs name deploy/certs/... relative to the working directory
    endpoint = f"tls/127.0.0.1:{pick_free_port()}"
    keys = Keys("default")
    with RouterProcess(["--config", str(DEPLOY / "tls" / "router.json5"), "--listen", endpoint], cwd=workdir):
        traffic = await exchange_and_forge(
            keys,
            host=client_config(DEPLOY / "tls" / "host.json5", endpoint),
            r1=client_config(DEPLOY / "tls" / "agents" / "r1.json5", endpoint),
            r2=client_config(DEPLOY / "tls" / "agents" / "r2.json5", endpoint),
        )
        assert_forgeries_refused(traffic, keys)
        no_certificate = {"transport/link/tls": {"root_ca_certificate": "deploy/certs/ca.pem"}}
        foreign_ca = {
            "transport/link/tls/connect_private_key": str(workdir / "other-ca" / "r1-key.pem"),
            "transport/link/tls/connect_certificate": str(workdir / "other-ca" / "r1.pem"),
        }
        for overrides in (no_certificate, foreign_ca):
            config = client_config(DEPLOY / "tls" / "agents" / "r1.json5", endpoint, overrides=overrides)
            with pytest.raises(TransportError, match="cannot open"):
                async with open_bus(config):
                    pass


async def test_mtls_and_password_together(workdir: Path, tmp_path: Path) -> None:
    """`--auth both`: the certificate and the password must both be right."""
    make_acl = load_make_acl()
    endpoint = f"tls/127.0.0.1:{pick_free_port()}"
    keys = Keys("both")
    deployment = make_acl.Deployment(
        fleet="both",
        agent_ids=("r1", "r2"),
        auth="both",
        router_listen=(endpoint,),
        connect=(endpoint,),
        credentials_path=str(tmp_path / "credentials.txt"),
        cert_dir=str(workdir / "deploy" / "certs"),
    )
    make_acl.write_deployment(deployment, tmp_path)
    with RouterProcess(["--config", str(tmp_path / "router.json5")]):
        traffic = await exchange_and_forge(
            keys,
            host=load_config(tmp_path / "host.json5"),
            r1=load_config(tmp_path / "agents" / "r1.json5"),
            r2=load_config(tmp_path / "agents" / "r2.json5"),
        )
        assert_forgeries_refused(traffic, keys)
        # r1's own certificate but not r1's password (another agent's): refused at connection
        r2_password = make_acl.read_credentials(tmp_path / "credentials.txt")["r2"]
        mixed = client_config(
            tmp_path / "agents" / "r1.json5",
            endpoint,
            overrides={"transport/auth/usrpwd": {"user": "r1", "password": r2_password}},
        )
        with pytest.raises(TransportError, match="cannot open"):
            async with open_bus(mixed):
                pass
