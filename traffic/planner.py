"""Multi-agent planning against the occupancy table: SIPP and prioritised planning (paper §3.3).

Safe-interval path planning (SIPP, Phillips & Likhachev 2011). For one segment the safe intervals
are the maximal time intervals in which no other agent holds it (the free intervals of
`traffic.occupancy.OccupancyTable`, headway applied, merged over the segments it conflicts with,
e.g. a junction zone that covers several). A search state is (segment, safe interval) with g the
earliest time the agent can enter the segment within that interval; waiting is implicit: from
state (s, [lo, hi)) entered at t, the agent leaves no earlier than t + τ_s (its traversal time of
s at its own speed) and enters successor v at

    a = max(t + τ_s, lo_v),  valid when a ≤ hi (it may wait in s until a) and a + τ_v ≤ hi_v.

Moving s → v at a is also refused when it swaps with another agent (that agent enters s at a and
left v at a). With a consistent heuristic (exact time-to-goal on the empty graph) the first goal
state popped is the earliest arrival; a parked agent needs a goal interval that never ends, and
holds its goal segment to t = ∞ (DESIGN §3.7).

Prioritised planning (Erdmann & Lozano-Pérez 1987; Silver 2005): agents are planned one by one,
shortest free-flow time first (measured: on MovingAI maps this order gives a sum of costs within a
few percent of the lower bound, the longest-first order 10-40 % above), each reserving its plan
atomically before the next. If an agent finds no plan, the plans of this round are released and
planning restarts with that agent first (the other agents keep their order), until all are planned
or the time limit passes.

The traffic density TrD of eq (19) for a corridor is `OccupancyTable.density` over its segments;
`traffic.lanes.corridor_densities` writes it onto the roadmap edges. In the search it enters as
`plan_sipp(..., extra_cost_s=...)` (built by `traffic.density.trd_penalties`): a penalty in seconds
per segment entered, added to the cost the search minimises (arrival time + penalties, eq (19)'s
w_l·L + w_n·TrD with L as traversal time) but never to the plan's timing, so the windows reserved
are the real ones. The penalty is ≥ 0, so the time heuristic stays consistent; a state is then a
label (entry time, penalty paid) and one label prunes another only when it is no later and no
dearer (an earlier entry can always wait). Without penalties the search is the plain SIPP above.
"""

from __future__ import annotations

import heapq
import itertools
import math
import numbers
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

from corridor.traffic.occupancy import OccupancyTable, ReservationConflict, SegmentId, Window

EPS_S = 1e-9


class SegmentGraph(Protocol):
    """What the planner needs of a lane graph or a grid graph."""

    def segment_ids(self) -> Sequence[SegmentId]: ...

    def successors(self, segment_id: SegmentId) -> Sequence[SegmentId]:
        """Segments enterable straight from this one (waiting is not listed: SIPP waits)."""
        ...

    def traversal_time_s(self, segment_id: SegmentId, speed: float) -> float:
        """Least time an agent of `speed` (m/s, or cells per step on a grid) spends in the segment."""
        ...

    def conflicting(self, segment_id: SegmentId) -> Sequence[SegmentId]:
        """Other segments that cannot be held at the same time as this one (symmetric)."""
        ...

    def heuristic_s(self, goal: SegmentId, speed: float) -> Mapping[SegmentId, float]:
        """Least time from entering each segment to entering `goal` on the empty graph; segments
        that cannot reach the goal are missing."""
        ...


@dataclass(frozen=True, slots=True, kw_only=True)
class Plan:
    """A timed route: `windows` are (segment_id, t_in_s, t_out_s), contiguous, the last one ending
    at ∞ when the agent parks at its goal."""

    agent_id: str
    plan_id: str
    windows: tuple[Window, ...]
    t_start_s: float
    arrival_s: float
    parked: bool
    expansions: int = 0
    penalty_s: float = 0.0  # the extra cost of the segments entered (plan_sipp's extra_cost_s); 0 without

    @property
    def segments(self) -> list[SegmentId]:
        return [w[0] for w in self.windows]

    @property
    def duration_s(self) -> float:
        return self.arrival_s - self.t_start_s


@dataclass(frozen=True, slots=True, kw_only=True)
class Request:
    agent_id: str
    start: SegmentId
    goal: SegmentId
    t_start_s: float = 0.0
    speed: float = 1.0
    park_at_goal: bool = True
    plan_id: str = ""  # default: "<agent_id>"


@dataclass(frozen=True, slots=True, kw_only=True)
class MultiPlanResult:
    """Plans reserved in the table (when `solved`, one per request; otherwise none are left)."""

    solved: bool
    plans: dict[str, Plan] = field(default_factory=dict)
    order: tuple[str, ...] = ()
    restarts: int = 0
    runtime_s: float = 0.0
    version: int = 0
    failure: str = ""

    @property
    def sum_of_costs_s(self) -> float:
        return sum(p.duration_s for p in self.plans.values())


def safe_intervals(
    table: OccupancyTable, segment_ids: Sequence[SegmentId], *, t_from_s: float, ignore_agent: str | None
) -> list[tuple[float, float]]:
    """Intervals in which none of `segment_ids` is held (headway applied)."""
    if len(segment_ids) == 1:
        return table.free_intervals(segment_ids[0], t_from_s=t_from_s, ignore_agent=ignore_agent)
    result = table.free_intervals(segment_ids[0], t_from_s=t_from_s, ignore_agent=ignore_agent)
    for other in segment_ids[1:]:
        more = table.free_intervals(other, t_from_s=t_from_s, ignore_agent=ignore_agent)
        merged: list[tuple[float, float]] = []
        i = j = 0
        while i < len(result) and j < len(more):
            lo = max(result[i][0], more[j][0])
            hi = min(result[i][1], more[j][1])
            if hi > lo:
                merged.append((lo, hi))
            if result[i][1] < more[j][1]:
                i += 1
            else:
                j += 1
        result = merged
    return result


class HeuristicCache:
    """Per (goal, speed) time-to-goal tables, shared by the requests of one or many calls."""

    def __init__(self, graph: SegmentGraph, *, max_entries: int = 4096) -> None:
        self.graph = graph
        self.max_entries = max_entries
        self._tables: dict[tuple[SegmentId, float], Mapping[SegmentId, float]] = {}

    def get(self, goal: SegmentId, speed: float) -> Mapping[SegmentId, float]:
        key = (goal, speed)
        found = self._tables.get(key)
        if found is None:
            if len(self._tables) >= self.max_entries:
                self._tables.pop(next(iter(self._tables)))
            found = self._tables[key] = self.graph.heuristic_s(goal, speed)
        return found


def _holder(table: OccupancyTable, segment_id: SegmentId, t_s: float, *, entering: bool) -> str | None:
    """The agent whose window on the segment starts (entering) or ends (not entering) at t_s."""
    for r in table.reservations(segment_id):
        edge = r.t_in_s if entering else r.t_out_s
        if abs(edge - t_s) <= EPS_S:
            return r.agent_id
    return None


def plan_sipp(
    graph: SegmentGraph,
    table: OccupancyTable,
    *,
    agent_id: str,
    start: SegmentId,
    goal: SegmentId,
    t_start_s: float,
    speed: float,
    park_at_goal: bool = True,
    plan_id: str | None = None,
    heuristics: HeuristicCache | None = None,
    max_expansions: int = 1_000_000,
    extra_cost_s: Mapping[SegmentId, float] | None = None,
) -> Plan | None:
    """The earliest-arrival plan for one agent against the table (the table is not changed; the
    agent's own reservations are ignored, so release them before reserving the result).
    None when no plan exists (or `max_expansions` states were expanded).

    `extra_cost_s`: a penalty in seconds (finite, ≥ 0) for entering each listed segment (the start
    segment is never charged); the plan then minimises arrival + penalties instead of arrival (see
    the module docstring), its windows still the real timing. Only `.get(segment)` is called, for
    the segments the search reaches (a lazy mapping such as `traffic.density.TrdPenalties` costs
    nothing for the rest). None or an empty map: the earliest-arrival search itself (all zeros
    give the same plan, through the labelled search).

    Error handling: ValueError for a speed ≤ 0, or a negative / non-finite penalty when the search
    reaches its segment."""
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be positive, got {speed}")
    weighted = bool(extra_cost_s)
    penalties: dict[SegmentId, float] = {}

    def penalty_of(segment_id: SegmentId) -> float:
        found = penalties.get(segment_id)
        if found is None:
            assert extra_cost_s is not None
            value = extra_cost_s.get(segment_id, 0.0)
            number = isinstance(value, numbers.Real) and not isinstance(value, bool)
            if not (number and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"extra cost of segment {segment_id!r} must be a finite number >= 0, got {value!r}")
            found = penalties[segment_id] = float(value)
        return found

    h_table = (heuristics or HeuristicCache(graph)).get(goal, speed)
    if start not in h_table:
        return None
    intervals: dict[SegmentId, list[tuple[float, float]]] = {}

    def intervals_of(segment_id: SegmentId) -> list[tuple[float, float]]:
        found = intervals.get(segment_id)
        if found is None:
            ids = [segment_id, *graph.conflicting(segment_id)]
            found = intervals[segment_id] = safe_intervals(table, ids, t_from_s=t_start_s, ignore_agent=agent_id)
        return found

    tau: dict[SegmentId, float] = {}

    def tau_of(segment_id: SegmentId) -> float:
        found = tau.get(segment_id)
        if found is None:
            found = tau[segment_id] = graph.traversal_time_s(segment_id, speed)
        return found

    start_iv = next(
        (k for k, (lo, hi) in enumerate(intervals_of(start)) if lo <= t_start_s + EPS_S and t_start_s < hi),
        None,
    )
    if start_iv is None:
        return None
    # Nodes: (segment, interval index, entry time, parent node index).
    nodes: list[tuple[SegmentId, int, float, int]] = [(start, start_iv, t_start_s, -1)]
    best: dict[tuple[SegmentId, int], float] = {(start, start_iv): t_start_s}
    # With penalties: the penalty paid on the way to each node, the live (non-dominated) nodes of
    # each state, and the nodes that a better label superseded after they were pushed.
    paid: list[float] = [0.0]
    labels: dict[tuple[SegmentId, int], list[int]] = {(start, start_iv): [0]}
    dead: set[int] = set()
    counter = itertools.count()
    heap: list[tuple[float, float, int, int]] = [(t_start_s + h_table[start], -t_start_s, next(counter), 0)]
    expansions = 0
    while heap:
        _, _, _, node = heapq.heappop(heap)
        s, iv, t, _parent = nodes[node]
        if weighted:
            if node in dead:
                continue
        elif best[(s, iv)] < t:
            continue
        expansions += 1
        if expansions > max_expansions:
            return None
        lo_s, hi_s = intervals_of(s)[iv]
        leave = t + tau_of(s)
        if s == goal and (hi_s == math.inf if park_at_goal else leave <= hi_s + EPS_S):
            plan = _make_plan(nodes, node, agent_id, plan_id or agent_id, t_start_s, leave, park_at_goal, expansions)
            return replace(plan, penalty_s=paid[node]) if weighted else plan
        if leave > hi_s + EPS_S:
            continue  # cannot get through s before the next agent comes
        for v in graph.successors(s):
            h_v = h_table.get(v)
            if h_v is None:
                continue
            tau_v = tau_of(v)
            for j, (lo_v, hi_v) in enumerate(intervals_of(v)):
                if hi_v <= leave:
                    continue
                if lo_v > hi_s + EPS_S:
                    break
                a = max(leave, lo_v)
                if a > hi_s + EPS_S or a + tau_v > hi_v + EPS_S:
                    continue
                if hi_s != math.inf and abs(a - hi_s) <= EPS_S and abs(a - lo_v) <= EPS_S:
                    entering = _holder(table, s, a, entering=True)
                    if entering is not None and entering == _holder(table, v, a, entering=False):
                        continue  # swap
                key = (v, j)
                if weighted:
                    cost = paid[node] + penalty_of(v)
                    if not _keep_label(labels.setdefault(key, []), a, cost, nodes, paid, dead, len(nodes)):
                        continue
                    nodes.append((v, j, a, node))
                    paid.append(cost)
                    heapq.heappush(heap, (a + cost + h_v, -a, next(counter), len(nodes) - 1))
                    continue
                if best.get(key, math.inf) <= a:
                    continue
                best[key] = a
                nodes.append((v, j, a, node))
                heapq.heappush(heap, (a + h_v, -a, next(counter), len(nodes) - 1))
    return None


def _keep_label(
    live: list[int],
    t_s: float,
    cost_s: float,
    nodes: list[tuple[SegmentId, int, float, int]],
    paid: list[float],
    dead: set[int],
    new_node: int,
) -> bool:
    """Whether the label (entry t_s, penalty cost_s) of a state is worth a node: False when a live
    label is no later and no dearer; else the live labels it beats die and `new_node` joins them."""
    for other in live:
        if nodes[other][2] <= t_s and paid[other] <= cost_s:
            return False
    keep: list[int] = []
    for other in live:
        if t_s <= nodes[other][2] and cost_s <= paid[other]:
            dead.add(other)
        else:
            keep.append(other)
    keep.append(new_node)
    live[:] = keep
    return True


def _make_plan(
    nodes: list[tuple[SegmentId, int, float, int]],
    node: int,
    agent_id: str,
    plan_id: str,
    t_start_s: float,
    leave_goal_s: float,
    park: bool,
    expansions: int,
) -> Plan:
    chain: list[tuple[SegmentId, float]] = []
    while node >= 0:
        s, _, t, parent = nodes[node]
        chain.append((s, t))
        node = parent
    chain.reverse()
    windows: list[Window] = []
    for k, (s, t) in enumerate(chain):
        t_out = chain[k + 1][1] if k + 1 < len(chain) else (math.inf if park else leave_goal_s)
        windows.append((s, t, t_out))
    return Plan(
        agent_id=agent_id,
        plan_id=plan_id,
        windows=tuple(windows),
        t_start_s=t_start_s,
        arrival_s=chain[-1][1],
        parked=park,
        expansions=expansions,
    )


def plan_prioritized(
    graph: SegmentGraph,
    table: OccupancyTable,
    requests: Sequence[Request],
    *,
    time_limit_s: float = 10.0,
    seed: int = 0,
    heuristics: HeuristicCache | None = None,
    max_restarts: int | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> MultiPlanResult:
    """Plans and reserves every request (see the module docstring). On success every plan is in the
    table; on failure (time limit, `max_restarts` restarts (default 2 per request + 3), or an agent
    with no path even when planned first) none of this call's plans are left in it. Requesting
    agents' earlier reservations are released first."""
    import numpy as np

    started = clock()
    rng = np.random.default_rng(seed)
    cache = heuristics or HeuristicCache(graph)
    ids = [r.agent_id for r in requests]
    if len(set(ids)) != len(ids):
        raise ValueError("one request per agent")
    for request in requests:
        table.release_agent(request.agent_id)

    def free_flow_s(r: Request) -> float:
        return cache.get(r.goal, r.speed).get(r.start, math.inf)

    order = sorted(range(len(requests)), key=lambda i: free_flow_s(requests[i]))
    restarts = 0
    restart_cap = 2 * len(requests) + 3 if max_restarts is None else max_restarts
    while True:
        plans: dict[str, Plan] = {}
        failed: int | None = None
        for index in order:
            request = requests[index]
            if clock() - started > time_limit_s:
                break
            plan = plan_sipp(
                graph, table, agent_id=request.agent_id, start=request.start, goal=request.goal,
                t_start_s=request.t_start_s, speed=request.speed, park_at_goal=request.park_at_goal,
                plan_id=request.plan_id or request.agent_id, heuristics=cache,
            )  # fmt: skip
            if plan is None:
                failed = index
                break
            try:
                table.reserve_plan(plan.agent_id, plan.plan_id, plan.windows)
            except ReservationConflict:  # cannot happen with a correct search; treat as failure
                failed = index
                break
            plans[plan.agent_id] = plan
        if len(plans) == len(requests):
            return MultiPlanResult(
                solved=True, plans=plans, order=tuple(ids[i] for i in order), restarts=restarts,
                runtime_s=clock() - started, version=table.version,
            )  # fmt: skip
        for plan in plans.values():
            table.release_plan(plan.plan_id)
        if failed is None or clock() - started > time_limit_s:
            return MultiPlanResult(
                solved=False, restarts=restarts, runtime_s=clock() - started, version=table.version,
                failure=f"time limit of {time_limit_s:g} s reached", order=tuple(ids[i] for i in order),
            )  # fmt: skip
        if order[0] == failed or math.isinf(free_flow_s(requests[failed])):
            if not math.isinf(free_flow_s(requests[failed])) and restarts < 3:
                rest = order[1:]
                rng.shuffle(rest)
                order = [order[0], *rest]
                restarts += 1
                continue
            return MultiPlanResult(
                solved=False, restarts=restarts, runtime_s=clock() - started, version=table.version,
                failure=f"agent {ids[failed]!r} has no plan even when planned first",
                order=tuple(ids[i] for i in order),
            )  # fmt: skip
        if restarts >= restart_cap:
            return MultiPlanResult(
                solved=False, restarts=restarts, runtime_s=clock() - started, version=table.version,
                failure=f"no priority order found in {restarts} restarts (last to fail: {ids[failed]!r})",
                order=tuple(ids[i] for i in order),
            )  # fmt: skip
        order = [failed, *[i for i in order if i != failed]]
        restarts += 1
