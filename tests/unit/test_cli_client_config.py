"""`--zenoh/--port/--fleet` of the client commands (corridor.cli.common.zenoh_client_config)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from corridor.cli.common import add_zenoh_client_arguments, zenoh_client_config
from corridor.cli.main import UsageError

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_zenoh_client_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.parametrize(
    "path", [DEPLOY / "operators" / "operator.json5", DEPLOY / "tls" / "operators" / "operator.json5"]
)
def test_the_shipped_operator_configs_are_client_configs_of_the_operator(path: Path) -> None:
    config, keys = zenoh_client_config(_parse("--zenoh", str(path), "--fleet", "site2"))
    assert json.loads(config.get_json("mode")) == "client"
    assert keys.task_submit == "corridor/site2/host/task/submit"
    if "tls" in path.parts:
        tls = json.loads(config.get_json("transport/link/tls"))
        assert tls["connect_certificate"].endswith("/operator.pem") and tls["enable_mtls"] is True
    else:
        assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "operator"


def test_without_zenoh_it_connects_to_the_loopback_host() -> None:
    config, keys = zenoh_client_config(_parse("--port", "7555"))
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7555"]
    assert keys.fleet == "default"


@pytest.mark.parametrize(
    ("argv", "problem"),
    [
        (["--zenoh", "no/such/operator.json5"], "does not exist"),
        (["--fleet", "a/b"], "invalid fleet"),
        (["--port", "0"], "--port must be in 1..65535"),
    ],
)
def test_bad_client_flags_are_usage_errors(argv: list[str], problem: str) -> None:
    with pytest.raises(UsageError, match=problem):
        zenoh_client_config(_parse(*argv))


def test_an_invalid_config_file_is_a_usage_error(tmp_path: Path) -> None:
    (tmp_path / "bad.json5").write_text('{mode: "client", bogus: 1}')
    with pytest.raises(UsageError, match="is not valid"):
        zenoh_client_config(_parse("--zenoh", str(tmp_path / "bad.json5")))
