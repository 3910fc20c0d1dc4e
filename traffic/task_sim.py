"""The task service run in-process by perfect agents (no processes, no Zenoh): issue 11's yardstick.

The same `traffic.controller.TrafficController` the host runs, in serving mode, fed on a simulated
clock: a seeded task generator submits tasks (`TaskSubmitted`, Poisson arrivals at `rate_per_min`,
stops drawn from the docks), every agent drives its dispatched trajectory exactly and reports its
state every `report_s` (mode "parked" once its plan has ended), and the core ticks every `tick_s`.
Afterwards the core's own verdict (independent validator, separation margin) is reported with the
throughput (tasks done per sim-hour and per agent-hour), the task latency (submit → done) and the
assignment's cost (SIPP arrival estimates).

It compares assignment rules and traffic-density weights on equal terms (same layout, same task
stream) far faster than the real fleet; `corridor bench lifelong` runs the real host and agents.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import networkx as nx
import numpy as np

from corridor.traffic.controller import Layout, TrafficController
from corridor.traffic.dispatcher import MissionParams, late_on_arrival_s
from corridor.traffic.events import (
    MissionStarted,
    PlansWithheld,
    PlanToSend,
    PlanWithheld,
    RollingVerdict,
    StateArrived,
    TaskAnswer,
    TaskChanged,
    TaskSubmitted,
    Tick,
)
from corridor.traffic.execution import start_offset_s
from corridor.traffic.motion import motion_start_s
from corridor.traffic.tasks import TaskState

STALL_S = 1200.0  # mission seconds without a task done while tasks wait: the service has stalled


@dataclass(frozen=True, slots=True, kw_only=True)
class ServiceRun:
    agents: int
    sim_s: float
    submitted: int
    done: int
    failed: int
    refused: int
    conflicts: int
    min_separation_margin_m: float
    tasks_per_hour: float
    tasks_per_agent_hour: float
    latency_p50_s: float
    latency_p95_s: float
    assign_estimates: int
    replans: int
    agents_stuck: tuple[str, ...]
    longest_stall_s: float = 0.0  # the longest stretch without a task done while tasks were waiting
    stopped_off_plan: int = 0  # agents that stopped off a plan they could not join (plans delivered late)

    @property
    def failure(self) -> str | None:
        if self.conflicts:
            return f"{self.conflicts} conflict(s)"
        if self.min_separation_margin_m < 0:
            return f"separation margin {self.min_separation_margin_m:.3f} m"
        if self.agents_stuck:
            return f"stuck: {', '.join(self.agents_stuck)}"
        if self.longest_stall_s > STALL_S:
            return f"stalled: no task done for {self.longest_stall_s:.0f} s with tasks waiting"
        return None


def main_part(layout: Layout) -> set[str]:
    """The segments of the largest strongly connected part of the lane graph that holds docks (a
    map's lanes may fall apart into pieces; agents and task stops are drawn from this one)."""
    graph = nx.DiGraph()
    for segment in layout.lanes.segments:
        graph.add_node(segment)
        graph.add_edges_from((segment, nxt) for nxt in layout.lanes.successor_ids(segment))
    docks = set(layout.docks)
    parts = [set(p) for p in nx.strongly_connected_components(graph)]
    return max(parts, key=lambda p: (len(p & docks), len(p)))


def start_positions(layout: Layout, n_agents: int, seed: int) -> dict[str, tuple[float, float]]:
    """Distinct lane segments' midpoints of the main part (`main_part`), seeded."""
    lanes = layout.lanes
    part = main_part(layout)
    ids = sorted(s for s, seg in lanes.segments.items() if seg.kind == "lane" and s in part)
    if len(ids) < n_agents:
        raise ValueError(f"the layout has {len(ids)} lane segments, fewer than {n_agents} agents")
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(ids), size=n_agents, replace=False)
    return {f"r{i + 1}": lanes.midpoint(ids[int(k)]) for i, k in enumerate(chosen)}


def _position(times: np.ndarray, points: np.ndarray, t: float) -> tuple[float, float]:
    if t <= times[0]:
        return float(points[0, 0]), float(points[0, 1])
    if t >= times[-1]:
        return float(points[-1, 0]), float(points[-1, 1])
    return float(np.interp(t, times, points[:, 0])), float(np.interp(t, times, points[:, 1]))


class PerfectFleet:
    """Agents that drive their dispatched trajectories exactly, around one core (for the service
    run below and for tests): `handle` feeds an input and keeps the plans it sends; `step(t)`
    reports every agent's state at `t` (mode "parked" once its plan has ended), then ticks."""

    def __init__(self, core: TrafficController) -> None:
        self.core = core
        self.plans: dict[str, PlanToSend] = {}
        self.outputs: list[object] = []  # everything the core said, in order

    def handle(self, event: object) -> list[object]:
        out = list(self.core.handle(event))  # type: ignore[arg-type]
        for o in out:
            if isinstance(o, PlanToSend):
                self.plans[o.dispatch.agent_id] = o
        self.outputs += out
        return out

    def position(self, agent_id: str, t: float) -> tuple[float, float]:
        d = self.plans[agent_id].dispatch
        return _position(d.times_s, d.points_m, t)

    def step(self, t: float, *, silent: frozenset[str] = frozenset()) -> list[object]:
        out: list[object] = []
        for agent_id, sent in list(self.plans.items()):
            if agent_id in silent:
                continue
            d = sent.dispatch
            x, y = _position(d.times_s, d.points_m, t)
            mode = "parked" if t >= float(d.times_s[-1]) else "executing"
            out += self.handle(
                StateArrived(agent_id=agent_id, t_s=t, now_s=t, x_m=x, y_m=y, mode=mode, plan_id=d.plan_id)
            )
        out += self.handle(Tick(now_s=t))
        out += self.handle(RollingVerdict(now_s=t))
        return out


class DelayedFleet(PerfectFleet):
    """Perfect agents behind a slow link: every plan reaches its agent a seeded random delay in
    [0, `max_delay_s`] (mission s) after the core made it. Until then the agent follows the plan
    it had; when it arrives, it goes on as the agent process does (`start_offset_s`: on the new
    plan's path, from where it is; else from the plan's motion start, late by the delay, when
    that is a short step from where it is; else it stops where it is until a plan it can join). The
    yardstick for lateness that the host's margins must absorb (a busy host at time scale 20)."""

    def __init__(self, core: TrafficController, *, max_delay_s: float, seed: int = 0, withhold: bool = False) -> None:
        super().__init__(core)
        self.withhold = withhold  # plans from rest that would arrive late are held back (as the host does)
        self.max_delay_s = max_delay_s
        self.rng = np.random.default_rng(seed)
        self.offsets: dict[str, float] = {}
        self.standing: dict[str, tuple[float, float]] = {}  # off a new plan's path: stopped there
        self.in_flight: list[tuple[float, PlanToSend]] = []
        self.last_arrival_s: dict[str, float] = {}
        self.sent: dict[str, str] = {}  # the plan last sent to each agent
        self.now_s = 0.0

    def handle(self, event: object) -> list[object]:
        out = list(self.core.handle(event))  # type: ignore[arg-type]
        self.outputs += out
        withheld: list[PlanWithheld] = []
        for o in list(out):
            if not isinstance(o, PlanToSend):
                continue
            d = o.dispatch
            # a link delivers in order (Zenoh, one publisher): never before the agent's previous plan
            drawn = self.now_s + float(self.rng.uniform(0.0, self.max_delay_s))
            arrives_s = max(drawn, self.last_arrival_s.get(d.agent_id, 0.0))
            # the host's rule (`host.fleet`): a plan sent before goes again as it is (the agent may be on it)
            late_s = 0.0 if self.sent.get(d.agent_id) == d.plan_id else late_on_arrival_s(d, arrives_s)
            if self.withhold and not o.as_is and late_s > 0:
                # the host's rule: a plan from rest that would arrive after its motion began stays back
                withheld.append(PlanWithheld(agent_id=d.agent_id, plan_id=d.plan_id, late_s=late_s, now_s=self.now_s))
                continue
            self.last_arrival_s[d.agent_id] = arrives_s
            self.sent[d.agent_id] = d.plan_id
            self.in_flight.append((arrives_s, o))
        if withheld:  # after the rest of the turn's plans are out, all at once, as the host does (`host.fleet`)
            out += self.handle(PlansWithheld(plans=tuple(withheld)))
        return out

    def _deliver(self, t: float) -> None:
        waiting: list[tuple[float, PlanToSend]] = []
        for arrives_s, sent in self.in_flight:
            d = sent.dispatch
            if arrives_s > t:
                waiting.append((arrives_s, sent))
                continue
            old = self.plans.get(d.agent_id)
            if old is not None and old.dispatch.plan_id == d.plan_id:
                continue  # a repeat of the plan it follows
            head = (float(d.points_m[0, 0]), float(d.points_m[0, 1]))
            here = self.position(d.agent_id, t) if old is not None else head
            start = motion_start_s(d.times_s, d.points_m)
            offset = start_offset_s(d.times_s, d.points_m, here, t, start)
            self.offsets[d.agent_id] = offset or 0.0
            if offset is None:
                self.standing[d.agent_id] = here
            else:
                self.standing.pop(d.agent_id, None)
            self.plans[d.agent_id] = sent
        self.in_flight = waiting

    def position(self, agent_id: str, t: float) -> tuple[float, float]:
        standing = self.standing.get(agent_id)
        if standing is not None:
            return standing
        return super().position(agent_id, t - self.offsets.get(agent_id, 0.0))

    def step(self, t: float, *, silent: frozenset[str] = frozenset()) -> list[object]:
        self.now_s = t
        self._deliver(t)
        out: list[object] = []
        for agent_id, sent in list(self.plans.items()):
            if agent_id in silent:
                continue
            d = sent.dispatch
            x, y = self.position(agent_id, t)
            ended = t - self.offsets.get(agent_id, 0.0) >= float(d.times_s[-1])
            mode = "parked" if ended and agent_id not in self.standing else "executing"
            out += self.handle(
                StateArrived(agent_id=agent_id, t_s=t, now_s=t, x_m=x, y_m=y, mode=mode, plan_id=d.plan_id)
            )
        out += self.handle(Tick(now_s=t))
        out += self.handle(RollingVerdict(now_s=t))
        return out


def run_service(
    layout: Layout,
    *,
    n_agents: int,
    rate_per_min: float,
    duration_s: float,
    stops_per_task: int = 2,
    assignment: str = "arrival",
    seed: int = 0,
    speed_mps: float = 1.0,
    robot_radius_m: float = 0.25,
    step_s: float = 1.0,
    docks: Sequence[str] | None = None,
    trd_weight: float = 0.0,
    delivery_delay_s: float = 0.0,
    withhold: bool = False,
    backlog: int | None = None,
) -> ServiceRun:
    """Run the service for `duration_s` simulated seconds (module docstring). With `backlog`, the
    generator is closed-loop instead of Poisson: it keeps `backlog` tasks ready every step (a
    saturated fleet whose queue stays bounded, as `corridor bench lifelong --backlog`)."""
    ids = [f"r{i + 1}" for i in range(n_agents)]
    core = TrafficController(
        layout=layout, agent_ids=ids, robot_radius_m=robot_radius_m, assignment=assignment,
        params=MissionParams(missions_per_agent=0, speed_mps=speed_mps, seed=seed, trd_weight=trd_weight),
    )  # fmt: skip
    fleet: PerfectFleet = (
        DelayedFleet(core, max_delay_s=delivery_delay_s, seed=seed, withhold=withhold)
        if delivery_delay_s > 0 else PerfectFleet(core)
    )  # fmt: skip
    latencies: list[float] = []
    refused = 0
    rng = np.random.default_rng(seed + 1)
    part = main_part(layout)
    stop_pool = [d for d in (docks if docks is not None else layout.docks) if d in part]

    def done_in(outputs: list[object]) -> None:
        for o in outputs:
            if isinstance(o, TaskChanged) and o.task.state == TaskState.DONE:
                latencies.append(o.t_s - o.task.submitted_s)

    done_in(fleet.handle(MissionStarted(positions=start_positions(layout, n_agents, seed), now_s=0.0)))

    def submit(now_s: float) -> None:
        nonlocal refused
        chosen = rng.choice(len(stop_pool), size=min(stops_per_task, len(stop_pool)), replace=False)
        outputs = fleet.handle(TaskSubmitted(stops=tuple(stop_pool[int(k)] for k in chosen), now_s=now_s))
        refused += sum(1 for o in outputs if isinstance(o, TaskAnswer) and o.error)
        done_in(outputs)

    next_task = float(rng.exponential(60.0 / rate_per_min)) if rate_per_min > 0 and backlog is None else math.inf
    t, last_done_s, longest_stall_s = 0.0, 0.0, 0.0
    while t < duration_s:
        t = round(t + step_s, 9)
        while next_task <= t:
            submit(next_task)
            next_task += float(rng.exponential(60.0 / rate_per_min))
        if backlog is not None:
            for _ in range(backlog - len(core.book.ready(t))):
                submit(t)
        before = len(latencies)
        done_in(fleet.step(t))
        if len(latencies) > before or not core.book.ready(t):
            last_done_s = t
        longest_stall_s = max(longest_stall_s, t - last_done_s)
    summary = core.summary(t)
    counts = core.book.counts
    done = counts[str(TaskState.DONE)]
    hours = duration_s / 3600.0
    lat = np.asarray(latencies) if latencies else np.asarray([math.nan])
    return ServiceRun(
        agents=n_agents, sim_s=duration_s, submitted=core.book.serial, done=done,
        failed=counts[str(TaskState.FAILED)], refused=refused, conflicts=summary.conflicts,
        min_separation_margin_m=summary.min_separation_margin_m, tasks_per_hour=done / hours,
        tasks_per_agent_hour=done / hours / n_agents, latency_p50_s=float(np.nanpercentile(lat, 50)),
        latency_p95_s=float(np.nanpercentile(lat, 95)), assign_estimates=core.assign_estimates,
        replans=summary.replans, agents_stuck=summary.agents_stuck, longest_stall_s=longest_stall_s,
        stopped_off_plan=core.stopped_off,
    )  # fmt: skip
