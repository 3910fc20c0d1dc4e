"""`corridor bench faults`: a fixed, seeded fault campaign against the real host (issue 10).

One row per seed. Every row runs a `corridor router`, a `corridor host` (client of the router,
`--state` in a temporary directory) and one `corridor agent` process per robot, all over Zenoh on
loopback, and then, once the missions run:

1. the host is killed (SIGKILL) and restarted on the same `--state`: it resumes the mission;
2. against the restarted host, `--hostile` messages of every kind below, on the agents' own keys
   (what an agent may send with its own credentials), plus a flood of `--flood` junk states on
   one agent's key:
   scans: coordinates of 1e300, a pose outside the map, a sequence jump of 10^6, an incarnation
   in the future, a newer incarnation never announced, 15 sensors, garbage bytes;
   states: a mission time of 1e9 s, a clock skewed by two months, a seq of 10^12, an incarnation
   in the future, a pose outside the map, a speed of 1000 m/s, "parked" at the end of the agent's
   plan in its own incarnation (a forged arrival);
   commands: a move for round 999999 to every agent (in the real host's incarnation);
3. one agent frozen for 3 s (SIGSTOP / SIGCONT);
4. the router restarted (every link goes for about a second);
5. with `--agent-kill`, one agent SIGKILLed (never restarted: a wreck, so the row fails honestly).

Per row: faults (each injected fault with the host's phase at that moment: "executing" means
mid-mission), host_up (the restarted host ran to its end and exited by itself with 0 or 1, no
traceback), missions_completed / missions, conflicts, min_separation_margin_m, hostile_sent
(messages to the host), dropped_total and dropped_by_reason (the host's summary), uncounted =
Σ over agents of max(0, hostile messages sent on its keys − drops the host counted for it)
(target 0), other_dropped (drops beyond the hostile ones: real messages of flooded keys),
host RSS at the start of the campaign, its maximum and the growth, failure, wall_s. A row fails
when missions are undone, conflicts > 0, uncounted > 0, the host did not stay up, or the host
reported a failure. Progress on stderr; `--json` prints one JSON object (`rows`, `failed_rows`)
as the last line. Exit code 1 when any row failed.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from corridor.cli.main import UsageError

SCAN_KINDS = (
    "huge_coordinates", "outside_map", "seq_jump", "future_incarnation", "unannounced_incarnation", "sensor_count",
    "garbage",
)  # fmt: skip
STATE_KINDS = (
    "day_clock", "skewed_clock", "seq_jump", "future_incarnation", "outside_map", "speed", "forged_parked",
)  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--agents", type=int, default=3, help="robots (default: %(default)s)")
    parser.add_argument("--missions", type=int, default=3, help="missions per agent (default: %(default)s)")
    parser.add_argument("--seeds", default="0", help="seeds, one row each, e.g. 0,1 (default: %(default)s)")
    parser.add_argument("--hostile", type=int, default=1000, help="messages of every kind (default: %(default)s)")
    parser.add_argument("--flood", type=int, default=20_000, help="junk states on one key (default: %(default)s)")
    parser.add_argument("--time-scale", type=float, default=10.0, help="sim s per wall s (default: %(default)s)")
    parser.add_argument(
        "--map-source", choices=("explored", "truth"), default="truth",
        help="see `corridor host` (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument("--agent-kill", action="store_true", help="also SIGKILL one agent (default: %(default)s)")
    parser.add_argument("--row-timeout", type=float, default=600.0, help="wall seconds per row (default: %(default)s)")
    parser.add_argument("--log-dir", default=None, help="keep the hosts' logs here (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _corridor(*args: str, stdout: Any = subprocess.DEVNULL) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "corridor.cli.main", *args], stdout=stdout, stderr=subprocess.PIPE, text=True
    )


class _Drain:
    """Read a process's stderr on a thread (a full pipe would block it); keep the text."""

    def __init__(self, process: subprocess.Popen[str], on_line: Callable[[str], None] | None = None) -> None:
        self.lines: list[str] = []
        self._on_line = on_line
        self._thread = threading.Thread(target=self._read, args=(process,), daemon=True)
        self._thread.start()

    def _read(self, process: subprocess.Popen[str]) -> None:
        assert process.stderr is not None
        for line in process.stderr:
            self.lines.append(line)
            if self._on_line is not None:
                self._on_line(line)

    def text(self) -> str:
        self._thread.join(timeout=5)
        return "".join(self.lines)


class _Router:
    def __init__(self, port: int) -> None:
        self.port = port
        self.process: subprocess.Popen[str] | None = None

    def start(self) -> None:
        ready = threading.Event()
        process = _corridor("router", "--listen", f"tcp/127.0.0.1:{self.port}")
        _Drain(process, lambda line: ready.set() if line.startswith("router listening on") else None)
        if not ready.wait(20):
            process.kill()
            raise RuntimeError("the router did not start")
        self.process = process

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.process = None


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


async def _campaign(args: argparse.Namespace, seed: int, work: Path) -> dict[str, Any]:
    import msgpack

    from corridor.protocol.codec import decode, encode
    from corridor.protocol.keys import Keys
    from corridor.protocol.messages import AgentState, HostStatus, Message, MoveCommand, PlanCommand, Scan
    from corridor.protocol.transport import Received, load_config, open_bus

    rng = random.Random(seed)
    keys = Keys("default")
    port = _free_port()
    config = work / "client.json5"
    config.write_text(json.dumps({
        "mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": 2000}}},
    }))  # fmt: skip
    ids = [f"r{i}" for i in range(1, args.agents + 1)]
    host_args = [
        "host", "--agents", str(args.agents), "--missions", str(args.missions), "--zenoh", str(config),
        "--state", str(work / "state"), "--json", "--time-scale", f"{args.time_scale:g}", "--seed", str(seed),
        "--map-source", args.map_source, "--mission-timeout", str(args.row_timeout),
    ]  # fmt: skip
    router = _Router(port)
    router.start()
    started = time.monotonic()
    processes: list[subprocess.Popen[str]] = []
    row: dict[str, Any] = {"seed": seed, "agents": args.agents, "missions": args.agents * args.missions}
    try:
        first = _corridor(*host_args, stdout=subprocess.PIPE)
        processes.append(first)
        first_err = _Drain(first)
        agents = [
            _corridor("agent", "--id", a, "--zenoh", str(config), "--fleet-size", str(args.agents), "--seed", str(seed))
            for a in ids
        ]
        processes += agents
        for agent_process in agents:
            _Drain(agent_process)
        async with open_bus(load_config(config)) as bus:
            status = bus.subscribe(keys.host_status)
            plans: dict[str, PlanCommand] = {}
            last_state: dict[str, AgentState] = {}
            cmds = bus.subscribe(keys.all_cmds)
            states = bus.subscribe(keys.all_states, maxsize=100_000)

            def watch(received: Received) -> None:
                try:
                    message: Message = decode(received.payload)
                except ValueError:
                    return
                if isinstance(message, PlanCommand):
                    plans[message.agent_id] = message
                elif isinstance(message, AgentState) and message.incarnation > 0:
                    last_state[message.agent_id] = message

            async def pump() -> None:
                while True:
                    for inbox in (cmds, states):
                        while (item := inbox.get_nowait()) is not None:
                            watch(item)
                    await asyncio.sleep(0.02)

            pumper = asyncio.create_task(pump())
            faults: dict[str, str] = {}  # fault → the host's phase and progress when it was injected
            latest: list[HostStatus] = []

            def phase_now() -> str:
                while (item := status.get_nowait()) is not None:
                    latest[:] = [decode(item.payload, expect=HostStatus)]
                return latest[0].phase if latest else "?"

            async def host_status(
                predicate: Callable[[HostStatus], bool], timeout_s: float, process: subprocess.Popen[str], err: _Drain
            ) -> HostStatus:
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    if process.poll() is not None:
                        raise RuntimeError(f"the host exited ({process.returncode}): {err.text()[-500:]}")
                    try:
                        async with asyncio.timeout(0.5):
                            message = decode((await status.get()).payload, expect=HostStatus)
                    except TimeoutError:
                        continue
                    if predicate(message):
                        return message
                raise TimeoutError(f"no host status as expected within {timeout_s:.0f} s")

            seen = await host_status(lambda m: m.phase == "executing", args.row_timeout, first, first_err)
            await asyncio.sleep(1.0)
            _say(f"seed {seed}: missions running; SIGKILL the host and restart it on the same --state")
            faults["host_sigkill_restart"] = seen.phase
            first.kill()
            first.wait()
            first_err.text()
            host = _corridor(*host_args, stdout=subprocess.PIPE)
            processes.append(host)
            host_err = _Drain(host)
            resumed = await host_status(
                lambda m: m.incarnation != seen.incarnation and m.phase == "executing", 120, host, host_err
            )
            await asyncio.sleep(1.0)
            rss: list[float] = []
            stop_sampling = asyncio.Event()

            async def sample() -> None:
                while not stop_sampling.is_set():
                    value = _rss_mb(host.pid)
                    if value is not None:
                        rss.append(value)
                    await asyncio.sleep(0.5)

            sampler = asyncio.create_task(sample())
            await asyncio.sleep(0.6)
            sent: dict[str, int] = {}
            now = time.time_ns()

            sent_to: dict[str, int] = {}  # hostile messages per agent key

            def put(kind: str, key: str, payload: bytes) -> None:
                bus.put(key, payload)
                sent[kind] = sent.get(kind, 0) + 1
                agent_id = keys.agent_id_of(key)
                sent_to[agent_id] = sent_to.get(agent_id, 0) + 1

            base_scan = Scan(
                agent_id="r1", seq=1, stamp_ns=now, step=0, x_m=5.0, y_m=5.0, heading_rad=0.0, n_sensors=16,
                max_range_m=10.0, ranges_m=(1.0,) * 16, contact=False, travelled_m=0.0,
            )  # fmt: skip
            for i in range(args.hostile):
                agent = ids[i % len(ids)]
                key = keys.agent_scan(agent)
                scan = msgpack.unpackb(encode(base_scan))
                scan["agent_id"] = agent
                put("scan/huge_coordinates", key, msgpack.packb({**scan, "x_m": 1e300 * (1 + rng.random())}))
                put("scan/outside_map", key, msgpack.packb({**scan, "x_m": 1e3 + 1e4 * rng.random()}))
                put("scan/seq_jump", key, msgpack.packb({**scan, "seq": 10**6 + i, "incarnation": now - 10**9}))
                put("scan/future_incarnation", key, msgpack.packb({**scan, "incarnation": now + 3600 * 10**9}))
                put("scan/unannounced_incarnation", key, msgpack.packb({**scan, "incarnation": now + i}))
                put("scan/sensor_count", key, msgpack.packb({**scan, "n_sensors": 15, "ranges_m": [1.0] * 15}))
                put("scan/garbage", key, rng.randbytes(rng.randint(1, 400)))
            _say(f"seed {seed}: {sum(sent.values())} hostile scans sent")
            for agent in ids:
                for _ in range(args.hostile // len(ids) + 1):
                    move = MoveCommand(
                        agent_id=agent, seq=10**9, stamp_ns=time.time_ns(), incarnation=resumed.incarnation,
                        step=999_999, direction_rad=0.0, distance_m=1.0,
                    )  # fmt: skip
                    bus.put(keys.agent_cmd(agent), encode(move))
            real = {a: s for a, s in last_state.items()}
            for i in range(args.hostile):
                agent = ids[i % len(ids)]
                key = keys.agent_state(agent)
                template = real.get(agent)
                incarnation = template.incarnation if template is not None else now - 10**9
                seq = template.seq if template is not None else 1
                t_s = template.sim_time_s if template is not None else 1.0
                state = dict(
                    schema=1, type="agent_state", agent_id=agent, seq=seq + 10 + i, stamp_ns=time.time_ns(),
                    incarnation=incarnation, mode="executing", x_m=5.0, y_m=5.0, heading_rad=0.0, speed_mps=1.0,
                    sim_time_s=t_s, plan_id=template.plan_id if template is not None else "", progress=0.5, note="",
                )  # fmt: skip
                put("state/day_clock", key, msgpack.packb({**state, "sim_time_s": 1e9}))
                put("state/skewed_clock", key, msgpack.packb({**state, "sim_time_s": t_s + 5e6}))
                put("state/seq_jump", key, msgpack.packb({**state, "seq": 10**12 + i}))
                put("state/future_incarnation", key, msgpack.packb({**state, "incarnation": now + 3600 * 10**9}))
                put("state/outside_map", key, msgpack.packb({**state, "x_m": 500.0 + 1e4 * rng.random()}))
                put("state/speed", key, msgpack.packb({**state, "speed_mps": 1000.0}))
                plan = plans.get(agent)
                end = (plan.xs_m[-1], plan.ys_m[-1]) if plan is not None else (5.0, 5.0)
                parked = {**state, "mode": "parked", "x_m": end[0], "y_m": end[1], "speed_mps": 0.0, "progress": 1.0}
                if plan is not None:
                    parked["plan_id"] = plan.plan_id
                put("state/forged_parked", key, msgpack.packb(parked))
            flood_key = keys.agent_state(ids[-1])
            for i in range(args.flood):
                put("state/flood", flood_key, b"flood %d" % i)
            hostile_sent = sum(sent.values())
            _say(f"seed {seed}: {hostile_sent} hostile messages sent to the host")
            _say(f"seed {seed}: freeze {ids[0]} for 3 s")
            faults["agent_freeze_3s"] = phase_now()
            agents[0].send_signal(signal.SIGSTOP)
            await asyncio.sleep(3.0)
            agents[0].send_signal(signal.SIGCONT)
            await asyncio.sleep(2.0)
            _say(f"seed {seed}: restart the router")
            faults["router_restart"] = phase_now()
            router.stop()
            await asyncio.sleep(1.0)
            router.start()
            if args.agent_kill:
                await asyncio.sleep(2.0)
                _say(f"seed {seed}: SIGKILL {ids[-1]}")
                faults["agent_sigkill"] = phase_now()
                agents[-1].kill()
            out, _ = await asyncio.to_thread(host.communicate, timeout=args.row_timeout)
            stop_sampling.set()
            await sampler
            pumper.cancel()
        err = host_err.text()
        if args.log_dir is not None:
            Path(args.log_dir).mkdir(parents=True, exist_ok=True)
            (Path(args.log_dir) / f"host-seed{seed}.log").write_text(err)
        lines = [line for line in out.strip().splitlines() if line.strip()]
        summary: dict[str, Any] = json.loads(lines[-1]) if lines else {}
        dropped: dict[str, dict[str, int]] = summary.get("dropped", {})
        by_reason: dict[str, int] = {}
        for reasons in dropped.values():
            for reason, n in reasons.items():
                by_reason[reason] = by_reason.get(reason, 0) + n
        dropped_total = sum(by_reason.values())
        host_up = host.returncode in (0, 1) and "Traceback" not in err and bool(summary)
        row.update(
            host_up=host_up, host_exit=host.returncode, resumed=summary.get("resumed"),
            missions_completed=summary.get("missions_completed", 0), missions=summary.get("missions", row["missions"]),
            conflicts=summary.get("conflicts"), min_separation_margin_m=summary.get("min_separation_margin_m"),
            agents_lost=summary.get("agents_lost"), agents_stuck=summary.get("agents_stuck"),
            rejoined=summary.get("rejoined"), faults=faults, hostile_sent=hostile_sent,
            hostile_by_kind=dict(sorted(sent.items())),
            dropped_total=dropped_total, dropped_by_reason=dict(sorted(by_reason.items())),
            uncounted=sum(max(0, n - sum(dropped.get(a, {}).values())) for a, n in sent_to.items()),
            other_dropped=max(0, dropped_total - hostile_sent),
            rss_start_mb=round(rss[0], 1) if rss else None, rss_max_mb=round(max(rss), 1) if rss else None,
            rss_growth_mb=round(max(rss) - rss[0], 1) if rss else None, failure=summary.get("failure"),
            wall_s=round(time.monotonic() - started, 1),
        )  # fmt: skip
        return row
    finally:
        for process in processes:
            if process.poll() is None:
                process.send_signal(signal.SIGCONT)
                process.kill()
            process.wait(timeout=10)
        router.stop()


def _failed(row: dict[str, Any]) -> bool:
    return bool(
        not row.get("host_up")
        or row.get("missions_completed") != row.get("missions")
        or row.get("conflicts") != 0
        or row.get("uncounted") != 0
        or row.get("failure") is not None
    )


def run(args: argparse.Namespace) -> int:
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        raise UsageError(f"--seeds {args.seeds!r}: expected integers separated by commas") from None
    if args.agents < 2 or args.missions < 1 or args.hostile < 0 or args.flood < 0:
        raise UsageError("--agents must be >= 2, --missions >= 1, --hostile and --flood >= 0")
    if not args.time_scale > 0:
        raise UsageError("--time-scale must be positive")
    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory(prefix="corridor-faults-") as tmp:
            try:
                row = asyncio.run(_campaign(args, seed, Path(tmp)))
            except (RuntimeError, TimeoutError, subprocess.TimeoutExpired) as error:
                row = {"seed": seed, "host_up": False, "failure": f"campaign aborted: {type(error).__name__}: {error}"}
        row["failed"] = _failed(row)
        rows.append(row)
        _say(f"seed {seed}: " + ", ".join(f"{k}={v}" for k, v in row.items() if k not in ("hostile_by_kind",)))
    failed = sum(1 for r in rows if r["failed"])
    if args.json:
        print(json.dumps({"rows": rows, "failed_rows": failed}))
    else:
        for r in rows:
            print(json.dumps(r, indent=2))
    return 1 if failed else 0
