"""`corridor bench lifelong`: the task service under a steady stream of tasks (issue 11).

    corridor bench lifelong --agents 30 --tasks-per-min 40 --duration 120 --map warehouse [--compare] [--json]

Setup: this process runs the real host (`host.service.HostService`, what `corridor host` runs) as a
task service on a free loopback port, exploration skipped (the true map), with a state directory
(`--state`, default a temporary one); the agents run as `corridor agent --count C` processes. A
task generator in this process opens its own Zenoh session, as an operator would, and submits
tasks through the real task interface (`host/task/submit`): Poisson arrivals at `--tasks-per-min`
(per minute of mission time), each task `--stops` random docks. It follows the task event stream
(`host/task/events`) for the latencies.

Measured over `--duration` wall seconds (mission time = wall × `--time-scale`), one row per
assignment rule and TrD weight (`--compare`: the chosen rule with TrD, then without, then
first-idle without TrD as the baseline, on the same seed and task stream):
- tasks submitted / refused / done / failed; throughput per sim-hour and per agent-hour; a
  submission without a reply in 10 s is sent again as it was (up to 3 times: `resent`; the same
  request id makes one task), then counted `unanswered`;
- task latency p50/p95 (queued → done) and assignment time p50/p99 (queued → assigned), sim s;
- conflicts and the separation margin from the host's own validator; the host's loop lag p99;
- the host's memory (RSS, MB) and state-directory size (MB) at 25 % of the run and at its end, and
  a sample of both (with tasks done and waiting) every `--sample-every` wall seconds.

A soak run (issue 11's "memory and state directory flat over >= 10,000 tasks"): `--tasks N` ends
the row once N tasks are done (`--duration` is then the wall-time cap) and `--backlog K` keeps at
most K tasks waiting for an agent (the generator holds back while the queue is full), so the fleet
stays saturated and what grows is only what the service keeps per finished task:

    corridor bench lifelong --agents 30 --map warehouse --stops 1 --tasks 10000 --backlog 30 \
        --tasks-per-min 3000 --duration 5400 --json

(the arrival rate must exceed what the fleet does, or the backlog never fills: the README's soak).

Exit code 1 when a row has conflicts, a negative margin, stuck or lost agents, or has stalled: no
task done for 1200 mission seconds while tasks were waiting (`stalled` says what the agents were
doing).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from corridor.cli.bench_fleet import percentile
from corridor.cli.main import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--agents", type=int, default=6, help="agents in the fleet")
    parser.add_argument("--tasks-per-min", type=float, default=10.0, help="task arrivals per minute of mission time")
    parser.add_argument("--in-flight", type=int, default=IN_FLIGHT,
                        help="submissions awaiting their reply at once (default 64: a 300-agent grid row "
                             "keeps a queue of about 2,000 with it)")  # fmt: skip
    parser.add_argument("--duration", type=float, default=60.0, help="wall seconds of service per row")
    parser.add_argument(
        "--map", default="hall",
        help="built-in map name, a map file, gen-warehouse (3 m aisles, lanes) or warehouse-10-20-10-2-1 "
        "(MovingAI's one-cell aisles: a grid layout)",
    )  # fmt: skip
    parser.add_argument("--layout", dest="layout_kind", choices=("auto", "lanes", "grid"), default="auto")
    parser.add_argument("--resolution", type=float, default=None, help="metres per cell for image maps")
    parser.add_argument("--stops", type=int, default=2, help="stops per task")
    parser.add_argument("--assignment", choices=("arrival", "first-idle"), default="arrival")
    parser.add_argument("--trd-weight", type=float, default=1.0, help="eq (19)'s traffic-density weight")
    parser.add_argument(
        "--slack", type=float, default=0.5,
        help="lateness (sim s) that triggers a re-plan; the table keeps it between windows on top of the headway",
    )  # fmt: skip
    parser.add_argument(
        "--compare", action="store_true",
        help="also run the rule without TrD, and first-idle without TrD (the baseline), on the same seed",
    )  # fmt: skip
    parser.add_argument("--time-scale", type=float, default=20.0, help="simulated seconds per wall second")
    parser.add_argument("--agents-per-process", type=int, default=50, help="agents per agent process")
    parser.add_argument("--state", metavar="DIR", default=None, help="the host's state directory (default: temp)")
    parser.add_argument(
        "--tasks", type=int, default=None, metavar="N",
        help="end the row once N tasks are done (--duration is then the cap on wall seconds)",
    )  # fmt: skip
    parser.add_argument(
        "--backlog", type=int, default=None, metavar="K",
        help="keep at most K tasks waiting for an agent: the generator holds back while the queue is full",
    )  # fmt: skip
    parser.add_argument("--sample-every", type=float, default=60.0, help="wall seconds between memory samples")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")


GRID_WAREHOUSE = "warehouse-10-20-10-2-1"
log = logging.getLogger(__name__)


def write_movingai_warehouse() -> str:
    """MovingAI warehouse-10-20-10-2-1 (traffic.mapgen.movingai_warehouse, one-cell aisles) as a
    .map file in a temporary directory, for the host and the agent processes."""
    from corridor.traffic.mapgen import movingai_warehouse, to_movingai

    path = Path(tempfile.mkdtemp(prefix="corridor-bench-")) / f"{GRID_WAREHOUSE}.map"
    path.write_text(to_movingai(movingai_warehouse()))
    return str(path)


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as handle:
            pages = int(handle.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def _dir_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6


def _stall_report(core: Any, wall_s: float, waiting: int) -> str:
    """Why no task was done for a while with tasks waiting: the host core's agents by status."""
    from collections import Counter

    gone = core.dispatcher.disconnected
    agents = Counter(
        f"{a.status}{' with a task' if a.task_id else ''}{' (disconnected)' if a.agent_id in gone else ''}"
        for a in core.dispatcher.agents.values()
    )  # fmt: skip
    by_status = ", ".join(f"{n} {what}" for what, n in sorted(agents.items()))
    return f"stalled: no task done for {wall_s:.0f} s wall with {waiting} waiting; agents: {by_status}"


def _sample(elapsed: float, done: int, waiting: int, state_dir: Path) -> dict[str, float]:
    return {
        "wall_s": round(elapsed, 1), "done": done, "waiting": waiting,
        "rss_mb": round(_rss_mb(), 1), "state_mb": round(_dir_mb(state_dir), 2),
    }  # fmt: skip


IN_FLIGHT = 64  # default `--in-flight`: submissions awaiting their reply at once
SUBMIT_TIMEOUT_S = 10.0  # wall seconds a submission waits for its reply ...
SUBMIT_ATTEMPTS = 3  # ... before it is sent again, as it was (its request id: one task); then unanswered


async def _generate(bus: Any, keys: Any, docks: list[str], args: argparse.Namespace, stop: asyncio.Event,
                    counts: dict[str, int], waiting: set[str]) -> None:  # fmt: skip
    """Poisson arrivals on the wall clock, each submitted in its own task (up to `--in-flight` await
    their reply at once), so a host slow to answer does not thin out the stream it is measured by."""
    import numpy as np

    from corridor.protocol.codec import decode, encode
    from corridor.protocol.messages import TaskReply, TaskSubmit

    rng = np.random.default_rng(args.seed + 7)
    wall_rate = args.tasks_per_min * args.time_scale / 60.0  # tasks per wall second
    slots = asyncio.Semaphore(args.in_flight)
    pending: set[asyncio.Task[None]] = set()

    async def submit(request: TaskSubmit) -> None:
        try:
            for attempt in range(SUBMIT_ATTEMPTS):  # the same request id: a busy host makes one task of it
                replies = await bus.query(keys.task_submit, encode(request), timeout_s=SUBMIT_TIMEOUT_S)
                if replies:
                    break
                counts["resent"] += attempt + 1 < SUBMIT_ATTEMPTS
            else:
                counts["unanswered"] += 1
                return
            reply = decode(replies[0], expect=TaskReply)
            counts["submitted" if not reply.error else "refused"] += 1
        finally:
            slots.release()

    seq = 0
    due = time.monotonic()
    try:
        while not stop.is_set():
            due += float(rng.exponential(1.0 / wall_rate))
            await asyncio.sleep(max(due - time.monotonic(), 0.0))
            while args.backlog is not None and len(waiting) + len(pending) >= args.backlog and not stop.is_set():
                await asyncio.sleep(0.05)  # the queue is full: hold back (a saturated fleet, a bounded queue)
                due = time.monotonic()
            await slots.acquire()
            chosen = rng.choice(len(docks), size=min(args.stops, len(docks)), replace=False)
            seq += 1
            request = TaskSubmit(
                agent_id="bench-operator", seq=seq, stamp_ns=time.time_ns(),
                stops=tuple(docks[int(k)] for k in chosen), earliest_start_s=0.0, request_id=f"q{seq}",
            )  # fmt: skip
            task = asyncio.create_task(submit(request))
            pending.add(task)
            task.add_done_callback(pending.discard)
    finally:
        for task in pending:
            task.cancel()


async def _row(
    args: argparse.Namespace, assignment: str, trd_weight: float, workspace: Any, state_dir: Path
) -> dict[str, Any]:
    from corridor.cli.bench_fleet import free_port, spawn_agents, until_executing
    from corridor.cli.up import stop_processes
    from corridor.host.config import HostConfig
    from corridor.host.fleet import FleetConfig
    from corridor.host.service import HostService
    from corridor.protocol.codec import decode
    from corridor.protocol.errors import ProtocolError
    from corridor.protocol.messages import TaskEvent
    from corridor.protocol.transport import loopback_agent_config, loopback_host_config, open_bus
    from corridor.traffic.exploration import ExplorationConfig
    from corridor.traffic.task_sim import STALL_S, main_part

    port = free_port()
    config = HostConfig(
        fleet="bench", expected_agents=args.agents,
        exploration=ExplorationConfig(n_agents=args.agents, steps=0, seed=args.seed),
        round_timeout_s=60.0, startup_timeout_s=max(180.0, 2.0 * args.agents),  # 300 agents start slowly on 2 cores
        missions=FleetConfig(
            time_scale=args.time_scale, seed=args.seed, serve=True, assignment=assignment, trd_weight=trd_weight,
            layout_kind=args.layout_kind, slack_s=args.slack,
        ),
        map_source="truth", state_dir=str(state_dir),
    )  # fmt: skip
    per = max(1, args.agents_per_process)
    processes: dict[str, asyncio.subprocess.Process] = {}
    stop = asyncio.Event()
    counts = {"submitted": 0, "refused": 0, "unanswered": 0, "resent": 0}
    queued_at: dict[str, float] = {}
    latency: list[float] = []
    assign_time: list[float] = []
    finals = {"done": 0, "failed": 0, "cancelled": 0}
    waiting: set[str] = set()  # queued, not yet assigned (from the event stream, in the host's order)
    samples: list[dict[str, float]] = []
    stalled = ""
    async with open_bus(loopback_host_config(port)) as bus:
        service = HostService(bus=bus, workspace=workspace, config=config)
        host = asyncio.create_task(service.run(stop))
        try:
            processes.update(await spawn_agents(args, port, per))
            await until_executing(service, host, timeout_s=600.0, processes=processes)
            fleet = service.fleet
            assert fleet.layout is not None
            part = main_part(fleet.layout)
            docks = [d for d in fleet.layout.docks if d in part]
            async with open_bus(loopback_agent_config(port)) as operator:  # the operator's own session
                events = operator.subscribe(service.keys.task_events, maxsize=65536)
                gen_stop = asyncio.Event()
                generator = asyncio.create_task(
                    _generate(operator, service.keys, docks, args, gen_stop, counts, waiting)
                )
                started = time.monotonic()
                lag0 = fleet.metrics.lag_samples
                early: tuple[float, float] | None = None
                next_sample = 0.0
                last_done, last_done_at = 0, 0.0
                while (elapsed := time.monotonic() - started) < args.duration:
                    if args.tasks is not None and finals["done"] >= args.tasks:
                        break
                    if finals["done"] != last_done or not waiting:
                        last_done, last_done_at = finals["done"], elapsed
                    elif (elapsed - last_done_at) * args.time_scale > STALL_S:
                        stalled = _stall_report(fleet.core, elapsed - last_done_at, len(waiting))
                        log.error("%s", stalled)
                        break
                    if early is None and (
                        elapsed >= 0.25 * args.duration if args.tasks is None else finals["done"] >= 0.25 * args.tasks
                    ):
                        early = (_rss_mb(), _dir_mb(state_dir))
                    if elapsed >= next_sample:
                        next_sample += args.sample_every
                        samples.append(_sample(elapsed, finals["done"], len(waiting), state_dir))
                        if args.tasks is not None:
                            print(f"  {samples[-1]}", file=sys.stderr, flush=True)  # progress of a long run
                    try:
                        async with asyncio.timeout(0.5):
                            received = await events.get()
                    except TimeoutError:
                        continue
                    try:
                        event = decode(received.payload, expect=TaskEvent)
                    except ProtocolError:
                        continue
                    if event.state == "queued" and event.task_id not in queued_at:
                        queued_at[event.task_id] = event.sim_time_s
                        waiting.add(event.task_id)
                    elif event.state == "assigned" and event.task_id in queued_at and event.stop_index == 0:
                        assign_time.append(event.sim_time_s - queued_at[event.task_id])
                        waiting.discard(event.task_id)
                    elif event.state in finals:
                        finals[event.state] += 1
                        waiting.discard(event.task_id)
                        queued = queued_at.pop(event.task_id, None)  # (a long run keeps no ended task)
                        if event.state == "done" and queued is not None:
                            latency.append(event.sim_time_s - queued)
                gen_stop.set()
                generator.cancel()
                elapsed = time.monotonic() - started
                if not stalled and finals["done"] == 0 and counts["submitted"]:
                    stalled = f"stalled: no task done in {elapsed:.0f} s wall ({counts['submitted']} submitted)"
                    log.error("%s", stalled)
            late = (_rss_mb(), _dir_mb(state_dir))
            samples.append(_sample(elapsed, finals["done"], len(waiting), state_dir))
            lag_ms = fleet.metrics.loop_lag_ms.newest(fleet.metrics.lag_samples - lag0)  # after: it allocates
        finally:
            stop.set()
            summary = await host
            await stop_processes(processes, 5.0)
    sim_hours = elapsed * args.time_scale / 3600.0
    early = early or late
    return {
        "map": Path(args.map).name, "agents": args.agents, "assignment": assignment, "trd_weight": trd_weight,
        "tasks_per_min": args.tasks_per_min,
        "wall_s": round(elapsed, 1), "sim_s": round(elapsed * args.time_scale, 1),
        "submitted": counts["submitted"], "refused": counts["refused"], "unanswered": counts["unanswered"],
        "resent": counts["resent"],
        "done": finals["done"], "failed": finals["failed"],
        "tasks_per_sim_hour": finals["done"] / sim_hours,
        "tasks_per_agent_hour": finals["done"] / sim_hours / args.agents,
        "latency_p50_s": percentile(latency, 50), "latency_p95_s": percentile(latency, 95),
        "assign_p50_s": percentile(assign_time, 50), "assign_p99_s": percentile(assign_time, 99),
        "stalled": stalled, "conflicts": summary.conflicts, "min_separation_margin_m": summary.min_separation_margin_m,
        "agents_stuck": list(summary.agents_stuck), "agents_lost": list(summary.agents_lost),
        "replans": summary.replans, "plans_withheld": summary.plans_withheld,
        "stopped_off_plan": summary.stopped_off_plan, "start_margin_s": summary.start_margin_s,
        "loop_lag_p99_ms": percentile(lag_ms, 99), "failure": summary.failure,
        "rss_mb_at_25pct": round(early[0], 1), "rss_mb_end": round(late[0], 1),
        "state_mb_at_25pct": round(early[1], 2), "state_mb_end": round(late[1], 2),
        "samples": samples,
    }  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from corridor.cli.bench_fleet import GENERATED, write_generated_warehouse
    from corridor.cli.common import emit_json, load_workspace_or_exit

    if args.agents < 1 or args.tasks_per_min <= 0 or args.duration <= 0 or args.stops < 1:
        raise UsageError("--agents, --tasks-per-min, --duration and --stops must be positive")
    if not args.time_scale > 0 or args.agents_per_process < 1:
        raise UsageError("--time-scale and --agents-per-process must be positive")
    if args.map == GENERATED:
        args.map, args.resolution = write_generated_warehouse(args.seed, args.agents), 1.0
    elif args.map == GRID_WAREHOUSE:
        args.map, args.resolution = write_movingai_warehouse(), 1.0
    workspace = load_workspace_or_exit(args.map, args.resolution)
    if (args.tasks is not None and args.tasks < 1) or (args.backlog is not None and args.backlog < 1):
        raise UsageError("--tasks and --backlog must be positive")
    if args.in_flight < 1:
        raise UsageError(f"--in-flight must be positive, got {args.in_flight}")
    if not args.sample_every > 0:
        raise UsageError("--sample-every must be positive")
    if not (math.isfinite(args.trd_weight) and args.trd_weight >= 0):
        raise UsageError(f"--trd-weight must be >= 0, got {args.trd_weight}")
    rules = [(args.assignment, args.trd_weight)]
    if args.compare:
        rules += [(args.assignment, 0.0), ("first-idle", 0.0)]
    rows = []
    for rule, weight in rules:
        print(
            f"bench lifelong: {args.agents} agents on {Path(args.map).name}, {args.tasks_per_min:g} tasks/min, "
            f"{args.duration:g} s wall x{args.time_scale:g}, assignment {rule}, TrD weight {weight:g}",
            file=sys.stderr, flush=True,
        )  # fmt: skip
        with tempfile.TemporaryDirectory(prefix="corridor-lifelong-") as temp:
            state = Path(args.state) / f"{rule}-{weight:g}" if args.state else Path(temp) / "state"
            try:
                row = asyncio.run(_row(args, rule, weight, workspace, state))
            except (RuntimeError, TimeoutError) as error:  # the fleet never began: say why, exit 1
                print(f"corridor bench lifelong: {error or 'the fleet did not start in time'}", file=sys.stderr)
                return 1
        rows.append(row)
        out = sys.stderr if args.json else sys.stdout
        for key, value in row.items():
            print(f"  {key:<24} {value:.3f}" if isinstance(value, float) else f"  {key:<24} {value}", file=out)
    result: dict[str, Any] = {"rows": rows}
    if len(rows) == 3 and rows[2]["tasks_per_sim_hour"] > 0:
        base = rows[2]["tasks_per_sim_hour"]
        result["throughput_vs_first_idle"] = rows[0]["tasks_per_sim_hour"] / base
        result["throughput_without_trd_vs_first_idle"] = rows[1]["tasks_per_sim_hour"] / base
        with_trd, alone = result["throughput_vs_first_idle"], result["throughput_without_trd_vs_first_idle"]
        print(f"  throughput vs first-idle without TrD: {args.assignment} + TrD {with_trd:.2f}x, "
              f"{args.assignment} alone {alone:.2f}x", file=sys.stderr if args.json else sys.stdout)  # fmt: skip
    if args.json:
        emit_json(result)
    bad = [r for r in rows if r["failure"] or r["stalled"] or r["conflicts"] or r["min_separation_margin_m"] < 0]
    return 1 if bad else 0
