#!/usr/bin/env python3
"""Write the Zenoh configs of a secured corridor fleet: one router, one host, N agents.

    python deploy/make_acl.py --fleet default --agents r1,r2,r3 --out deploy
    python deploy/make_acl.py --agents r1,r2 --auth tls --cert-dir deploy/certs --out deploy/tls
    python deploy/make_acl.py --group sim=r1,r2,r3 --out /tmp/fleet   # one identity, 3 agents
    python deploy/make_acl.py --agents r1,r2 --operators alice,wms --out deploy   # + 2 operators

Output in OUT:
    router.json5          the router: listen endpoints, authentication, access control
    host.json5            the host's client config (user `host` and/or certificate CN=host)
    agents/<id>.json5     one client config per agent (user <id> and/or certificate CN=<id>),
                          and agents/<group>.json5 per --group (user/CN <group>)
    operators/<name>.json5  one client config per --operators name (user/CN <name>): the
                          identity of a person or a warehouse system that submits tasks
    credentials.txt       (usrpwd) the router's user:password dictionary, kept and extended on
                          re-runs so adding an agent does not change the others' passwords

Authentication (`--auth`): `usrpwd` (Zenoh user/password, challenge-response; the link itself is
plain TCP), `tls` (TLS with mutual authentication: the router checks each client's certificate
against the CA and the ACL matches its common name), `both` (mTLS and user/password: a subject
needs both the right certificate AND the right user).

Access control (router-side, `default_permission: deny`; Zenoh's priority is explicit deny >
explicit allow > default). Keys from protocol/keys.py, F = the fleet:
    host   every message type, both directions, on corridor/F/**
    agent rX, ingress (what rX may send):
        put/delete     corridor/F/agent/rX/**   (scan, state) but never */cmd (explicit deny)
        token          corridor/F/alive/agent/rX
        subscribe      corridor/F/agent/rX/cmd, corridor/F/host/status
        query          corridor/F/host/plan, corridor/F/host/reservations
        liveliness     subscribe/query corridor/F/alive/host (to see the host come and go)
    agent rX, egress (what the router forwards to rX):
        put/delete     corridor/F/agent/rX/cmd, corridor/F/host/status
        reply          corridor/F/host/plan, corridor/F/host/reservations
        token          corridor/F/alive/host
        declarations   the host's subscribers (agent/*/scan, agent/*/state), rX's own space and
                       host/status, host/plan, host/reservations (so rX's publishers and queries
                       know somebody listens); never another agent's
    every agent, both ways, every message type: explicit deny on the operator interface
        corridor/F/host/task/** and corridor/F/host/fleet/** (no submitting, cancelling, listing,
        dismissing, no task events, no queryable that would pose as the host's)
    operator NAME, ingress:
        query          corridor/F/host/task/** (submit, cancel, query), corridor/F/host/fleet/command,
                       corridor/F/host/reservations
        subscribe      corridor/F/host/status, corridor/F/host/task/events
    operator NAME, egress:
        reply          the keys it may query
        put            corridor/F/host/status, corridor/F/host/task/events
    An operator sends nothing else: no put (no fake task events, no commands, no scans), no
    queryable (it cannot pose as the host), no liveliness token; it never sees the agents' spaces.
A message is allowed only if its key is *included in* a rule's key expression (a subscription to
`corridor/F/**` is a superset of `corridor/F/agent/rX/**` and is refused).

What the access control does not do: it sees key expressions and message types, never payloads.
Every operator may submit, cancel and dismiss anything (per-operator ownership of tasks is the
host's business), and the host does not learn *which* operator sent a query: the `agent_id` field
of a TaskSubmit is what the sender wrote, not its authenticated identity. It does not limit rates.

Passwords are random (`secrets.token_urlsafe`) unless `--demo-passwords` writes `<user>-demo`
ones, which the committed example under deploy/ uses: never deploy those.
"""

from __future__ import annotations

import argparse
import json
import re
import secrets
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

ROOT = "corridor"  # protocol/keys.py ROOT; deploy/ is a stand-alone script, so spelled here too
ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
RESERVED_IDS = frozenset({"host", "router", "ca"})
OPERATORS_DIR = "operators"  # OUT/operators/<name>.json5
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
Auth = Literal["usrpwd", "tls", "both"]
AUTH_CHOICES: tuple[Auth, ...] = ("usrpwd", "tls", "both")
HOST_USER = "host"
HEADER = "// Generated by deploy/make_acl.py: edit the generator's arguments, not this file.\n"


class DeployError(ValueError):
    """Bad arguments for a deployment (an invalid id, a reserved name, a missing option)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Deployment:
    """What to generate. Paths are written into the configs verbatim: relative paths resolve
    against the working directory of the process that loads the config."""

    fleet: str
    agent_ids: tuple[str, ...]  # agents with an identity (user, certificate) each
    # Shared identities: (name, agent ids) for K simulated agents in one process
    # (`corridor agent --count K` opens one session): subject `name` may act as any of its ids.
    groups: tuple[tuple[str, tuple[str, ...]], ...] = ()
    # Operator identities (people, warehouse systems): the task and fleet interface, no agent's space.
    operator_ids: tuple[str, ...] = ()
    auth: Auth = "usrpwd"
    router_listen: tuple[str, ...] = ("tcp/0.0.0.0:7447",)
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    credentials_path: str = "deploy/credentials.txt"
    cert_dir: str = "deploy/certs"
    lease_ms: int = 2000

    def __post_init__(self) -> None:
        check_id("fleet", self.fleet)
        everyone = [agent_id for _, ids in self.principals for agent_id in ids]
        if not everyone:
            raise DeployError("no agents: give --agents r1,r2,... or --group NAME=r1,r2,...")
        for kind, name in [("agent id", a) for a in everyone] + [("group name", g) for g, _ in self.groups]:
            check_id(kind, name)
            if name in RESERVED_IDS:
                raise DeployError(f"{kind} {name!r} is reserved ({', '.join(sorted(RESERVED_IDS))})")
        if len(set(everyone)) != len(everyone):
            raise DeployError("duplicate agent ids (an id may appear once, in --agents or in one group)")
        names = [name for name, _ in self.principals]
        if len(set(names)) != len(names):
            raise DeployError("a group name equals an agent id or another group's name")
        if any(not ids for _, ids in self.groups):
            raise DeployError("a group without agents")
        for name in self.operator_ids:
            check_id("operator name", name)
            if name in RESERVED_IDS:
                raise DeployError(f"operator name {name!r} is reserved ({', '.join(sorted(RESERVED_IDS))})")
        if len(set(self.operator_ids)) != len(self.operator_ids):
            raise DeployError("duplicate operator names")
        clash = sorted(set(self.operator_ids) & (set(everyone) | set(names)))
        if clash:
            raise DeployError(
                f"operator name {clash[0]!r} is also an agent id or a group name: an identity is one or the other"
            )
        if self.auth not in AUTH_CHOICES:
            raise DeployError(f"auth {self.auth!r}: use one of {', '.join(AUTH_CHOICES)}")
        if not self.router_listen or not self.connect:
            raise DeployError("router listen and client connect endpoints must not be empty")
        if self.lease_ms < 500:
            raise DeployError(f"lease {self.lease_ms} ms is too short (at least 500 ms)")

    @property
    def principals(self) -> tuple[tuple[str, tuple[str, ...]], ...]:
        """(identity, agent ids it may act as): each single agent, then each group."""
        return tuple((agent_id, (agent_id,)) for agent_id in self.agent_ids) + self.groups

    @property
    def identities(self) -> tuple[str, ...]:
        """Every user / certificate common name: the host, agents and groups, operators."""
        return (HOST_USER, *(name for name, _ in self.principals), *self.operator_ids)

    @property
    def uses_password(self) -> bool:
        return self.auth in ("usrpwd", "both")

    @property
    def uses_tls(self) -> bool:
        return self.auth in ("tls", "both")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.fleet}"


def check_id(kind: str, value: str) -> str:
    if not ID_PATTERN.fullmatch(value):
        raise DeployError(f"invalid {kind} {value!r}: use 1-64 of A-Z a-z 0-9 _ . -")
    return value


def _rule(
    rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str], *, allow: bool = True
) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow" if allow else "deny",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }


def agent_rules(d: Deployment, agent_id: str) -> list[dict[str, Any]]:
    """The allow rules of one agent (see the module docstring for the policy)."""
    p = d.prefix
    own = f"{p}/agent/{agent_id}"
    queries = [f"{p}/host/plan", f"{p}/host/reservations"]
    return [
        _rule(f"{agent_id}/in/publish-own", "ingress", ["put", "delete"], [f"{own}/**"]),
        _rule(f"{agent_id}/in/token", "ingress", ["liveliness_token"], [f"{p}/alive/agent/{agent_id}"]),
        _rule(f"{agent_id}/in/subscribe", "ingress", ["declare_subscriber"], [f"{own}/cmd", f"{p}/host/status"]),
        _rule(f"{agent_id}/in/query", "ingress", ["query"], queries),
        _rule(
            f"{agent_id}/in/watch-host",
            "ingress",
            ["declare_liveliness_subscriber", "liveliness_query"],
            [f"{p}/alive/host"],
        ),
        _rule(f"{agent_id}/out/data", "egress", ["put", "delete"], [f"{own}/cmd", f"{p}/host/status"]),
        _rule(f"{agent_id}/out/reply", "egress", ["reply"], queries),
        _rule(f"{agent_id}/out/host-token", "egress", ["liveliness_token"], [f"{p}/alive/host"]),
        _rule(
            f"{agent_id}/out/declarations",
            "egress",
            ["declare_subscriber", "declare_queryable"],
            [f"{p}/agent/*/scan", f"{p}/agent/*/state", f"{own}/**", f"{p}/host/status", *queries],
        ),
    ]


def operator_interface(d: Deployment) -> list[str]:
    """The key expressions of the task and fleet interface (protocol/keys.py task_*, fleet_command)."""
    return [f"{d.prefix}/host/task/**", f"{d.prefix}/host/fleet/**"]


def operator_rules(d: Deployment, name: str) -> list[dict[str, Any]]:
    """The allow rules of one operator identity (see the module docstring for the policy)."""
    p = d.prefix
    queries = [f"{p}/host/task/**", f"{p}/host/fleet/command", f"{p}/host/reservations"]
    streams = [f"{p}/host/status", f"{p}/host/task/events"]
    return [
        _rule(f"{name}/in/query", "ingress", ["query"], queries),
        _rule(f"{name}/in/subscribe", "ingress", ["declare_subscriber"], streams),
        _rule(f"{name}/out/reply", "egress", ["reply"], queries),
        _rule(f"{name}/out/data", "egress", ["put"], streams),
    ]


def access_control(d: Deployment) -> dict[str, Any]:
    """The router's `access_control` section: one subject and one policy per principal."""
    p = d.prefix
    deny_cmd = _rule("agents/in/no-commands", "ingress", ["put", "delete"], [f"{p}/agent/*/cmd"], allow=False)
    deny_ops = {
        "id": "agents/no-operator-interface",
        "permission": "deny",
        "flows": ["ingress", "egress"],
        "messages": list(ALL_MESSAGES),
        "key_exprs": operator_interface(d),
    }
    host_rules = [
        _rule("host/in/all", "ingress", ALL_MESSAGES, [f"{p}/**"]),
        _rule("host/out/all", "egress", ALL_MESSAGES, [f"{p}/**"]),
    ]
    rules: list[dict[str, Any]] = [*host_rules, deny_cmd, deny_ops]
    subjects = [_subject(d, HOST_USER)]
    policies: list[dict[str, Any]] = [
        {"id": "host", "subjects": [HOST_USER], "rules": [r["id"] for r in host_rules]},
    ]
    for name, agent_ids in d.principals:
        own_rules = [rule for agent_id in agent_ids for rule in agent_rules(d, agent_id)]
        rules.extend(own_rules)
        subjects.append(_subject(d, name))
        policies.append(
            {"id": name, "subjects": [name], "rules": [r["id"] for r in own_rules] + [deny_cmd["id"], deny_ops["id"]]}
        )
    for name in d.operator_ids:
        own_rules = operator_rules(d, name)
        rules.extend(own_rules)
        subjects.append(_subject(d, name))
        policies.append({"id": name, "subjects": [name], "rules": [r["id"] for r in own_rules]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _subject(d: Deployment, name: str) -> dict[str, Any]:
    subject: dict[str, Any] = {"id": name}
    if d.uses_password:
        subject["usernames"] = [name]
    if d.uses_tls:
        subject["cert_common_names"] = [name]
    return subject


def _common(d: Deployment, mode: str) -> dict[str, Any]:
    return {
        "mode": mode,
        # No discovery: every node is told where the router is.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        # A short lease: a frozen or cut-off node's liveliness token goes within ~2 s.
        "transport": {"link": {"tx": {"lease": d.lease_ms}}},
    }


def router_config(d: Deployment) -> dict[str, Any]:
    config = _common(d, "router")
    config["listen"] = {"endpoints": list(d.router_listen)}
    transport = config["transport"]
    if d.uses_password:
        transport["auth"] = {"usrpwd": {"dictionary_file": d.credentials_path}}
    if d.uses_tls:
        transport["link"]["tls"] = {
            "root_ca_certificate": f"{d.cert_dir}/ca.pem",
            "listen_private_key": f"{d.cert_dir}/router-key.pem",
            "listen_certificate": f"{d.cert_dir}/router.pem",
            "enable_mtls": True,
        }
    config["access_control"] = access_control(d)
    return config


def client_config(d: Deployment, name: str, password: str | None) -> dict[str, Any]:
    """The client config of the host (name 'host'), of one agent (name = its id) or operator."""
    config = _common(d, "client")
    config["connect"] = {"endpoints": list(d.connect)}
    transport = config["transport"]
    if d.uses_password:
        if password is None:
            raise DeployError(f"no password for {name!r}")
        transport["auth"] = {"usrpwd": {"user": name, "password": password}}
    if d.uses_tls:
        transport["link"]["tls"] = {
            "root_ca_certificate": f"{d.cert_dir}/ca.pem",
            "enable_mtls": True,
            "connect_private_key": f"{d.cert_dir}/{name}-key.pem",
            "connect_certificate": f"{d.cert_dir}/{name}.pem",
        }
    return config


def read_credentials(path: Path) -> dict[str, str]:
    """The `user:password` lines of a Zenoh dictionary file ({} if it does not exist).

    Error handling: raises DeployError naming the line that has no ':'.
    """
    if not path.is_file():
        return {}
    out: dict[str, str] = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user:
            raise DeployError(f"{path}:{number}: expected user:password")
        out[user] = password
    return out


def complete_credentials(existing: Mapping[str, str], users: Sequence[str], *, demo: bool) -> dict[str, str]:
    """Existing passwords kept; a new one for each user that has none."""
    out = dict(existing)
    for user in users:
        if user not in out:
            out[user] = f"{user}-demo" if demo else secrets.token_urlsafe(18)
    return out


def render(config: Mapping[str, Any], comment: str) -> str:
    """JSON5 text: a comment header, then the config with every value that fits on a line kept
    on one line (one rule, subject or policy per line)."""
    lines = "".join(f"// {line}\n" for line in comment.splitlines())
    return HEADER + lines + _compact(config, 0) + "\n"


def _compact(value: Any, indent: int, lead: int = 0, width: int = 170) -> str:
    """`value` on one line if it fits after `lead` characters at `indent` (lists of strings always),
    else one item a line."""
    flat = json.dumps(value, separators=(", ", ": "))
    scalars = isinstance(value, list) and not any(isinstance(v, dict | list) for v in value)
    if indent + lead + len(flat) <= width or not isinstance(value, dict | list) or not value or scalars:
        return flat
    pad = " " * (indent + 2)
    if isinstance(value, dict):
        items = [
            f"{pad}{json.dumps(k)}: {_compact(v, indent + 2, len(k) + 4, width)}" for k, v in value.items()
        ]
        return "{\n" + ",\n".join(items) + "\n" + " " * indent + "}"
    items = [pad + _compact(v, indent + 2, 0, width) for v in value]
    return "[\n" + ",\n".join(items) + "\n" + " " * indent + "]"


def write_deployment(d: Deployment, out_dir: Path, *, demo_passwords: bool = False) -> list[Path]:
    """Write router.json5, host.json5, agents/<id>.json5, operators/<name>.json5 (and
    credentials.txt) into out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "agents").mkdir(exist_ok=True)
    if d.operator_ids:
        (out_dir / OPERATORS_DIR).mkdir(exist_ok=True)
    written: list[Path] = []
    passwords: dict[str, str] = {}
    if d.uses_password:
        credentials = out_dir / "credentials.txt"
        passwords = complete_credentials(
            read_credentials(credentials),
            d.identities,
            demo=demo_passwords,
        )
        _write_secret(credentials, "".join(f"{user}:{pw}\n" for user, pw in passwords.items()))
        written.append(credentials)
    agents = " ".join(name if ids == (name,) else f"{name}={','.join(ids)}" for name, ids in d.principals)
    if d.operator_ids:
        agents += f", operators {' '.join(d.operator_ids)}"
    router = out_dir / "router.json5"
    router.write_text(
        render(
            router_config(d),
            f"corridor router, fleet {d.fleet!r}, agents {agents}, auth {d.auth}.\n"
            "Run: corridor router --config <this file> [--listen ENDPOINT]",
        )
    )
    written.append(router)
    roles = {HOST_USER: "host"} | {
        name: f"agent {name}" if ids == (name,) else f"agents {','.join(ids)} (one process, --count)"
        for name, ids in d.principals
    }
    roles |= {name: f"operator {name} (task and fleet interface)" for name in d.operator_ids}
    for name, role in roles.items():
        if name == HOST_USER:
            path = out_dir / "host.json5"
        elif name in d.operator_ids:
            path = out_dir / OPERATORS_DIR / f"{name}.json5"
        else:
            path = out_dir / "agents" / f"{name}.json5"
        text = render(
            client_config(d, name, passwords.get(name)),
            f"corridor {role}, fleet {d.fleet!r}: a client of the router.",
        )
        if d.uses_password:
            _write_secret(path, text)
        else:
            path.write_text(text)
        written.append(path)
    return written


def _write_secret(path: Path, text: str) -> None:
    path.write_text(text)
    path.chmod(0o600)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="make_acl.py", description=__doc__.splitlines()[0])
    parser.add_argument("--fleet", default="default", help="fleet name (key space corridor/<fleet>/...)")
    parser.add_argument(
        "--agents", default="", help="comma-separated agent ids, each its own identity: r1,r2,r3"
    )
    parser.add_argument(
        "--group",
        action="append",
        default=[],
        metavar="NAME=IDS",
        help="a shared identity for agents run in one process, e.g. sim=r1,r2,r3 (repeatable)",
    )
    parser.add_argument(
        "--operators",
        default="",
        metavar="NAMES",
        help="comma-separated operator identities (task submit/cancel/query, fleet commands): alice,wms",
    )
    parser.add_argument("--out", type=Path, default=Path("deploy"), help="output directory (default: deploy)")
    parser.add_argument(
        "--auth", choices=AUTH_CHOICES, default="usrpwd", help="authentication (default: usrpwd)"
    )
    parser.add_argument(
        "--listen",
        action="append",
        help="router listen endpoint, repeatable (default tcp/0.0.0.0:7447, tls/... for tls)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        help="endpoint clients connect to, repeatable (default tcp/127.0.0.1:7447)",
    )
    parser.add_argument(
        "--credentials-path", help="dictionary path as written in router.json5 (default OUT/credentials.txt)"
    )
    parser.add_argument(
        "--cert-dir", default="deploy/certs", help="certificate directory as written in the configs"
    )
    parser.add_argument("--lease-ms", type=int, default=2000, help="link lease in ms (default 2000)")
    parser.add_argument(
        "--demo-passwords", action="store_true", help="predictable <user>-demo passwords (examples only)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    scheme = "tcp" if args.auth == "usrpwd" else "tls"
    try:
        groups = []
        for spec in args.group:
            name, sep, ids = spec.partition("=")
            if not sep:
                raise DeployError(f"--group {spec!r}: expected NAME=ID,ID,...")
            groups.append((name.strip(), _split(ids)))
        deployment = Deployment(
            fleet=args.fleet,
            agent_ids=_split(args.agents),
            groups=tuple(groups),
            operator_ids=_split(args.operators),
            auth=args.auth,
            router_listen=tuple(args.listen or [f"{scheme}/0.0.0.0:7447"]),
            connect=tuple(args.connect or [f"{scheme}/127.0.0.1:7447"]),
            credentials_path=args.credentials_path or str(args.out / "credentials.txt"),
            cert_dir=args.cert_dir,
            lease_ms=args.lease_ms,
        )
        written = write_deployment(deployment, args.out, demo_passwords=args.demo_passwords)
    except (DeployError, OSError) as error:
        print(f"make_acl.py: error: {error}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0


def _split(ids: str) -> tuple[str, ...]:
    return tuple(a.strip() for a in ids.split(",") if a.strip())


if __name__ == "__main__":
    sys.exit(main())
