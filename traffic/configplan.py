"""The configuration-based fallback for any segment graph (lane graphs of the missions, grids):
LaCAM over joint configurations with PIBT as generator (see `traffic.lacam` for the grid kernel
version), for the requests that prioritised SIPP left without a plan in a dense fleet.

Time is cut into steps of T = the longest traversal time of any segment by any requesting agent
plus the table's headway, starting at t0 = the latest request start; an agent holds one segment per
step (its window [t0 + kT, t0 + (k+1)T)). A step moves an agent to a successor segment or keeps it
where it is, under the occupancy table's rules:
- no two agents on one segment, or on two segments that conflict (`SegmentGraph.conflicting`, e.g.
  a junction zone), in the same step;
- with a headway > 0, no entering a segment (or one conflicting with it) that another agent holds
  in the current step — windows of different agents then stay T apart, more than the headway; with
  headway 0 following is allowed (the MovingAI rule), swaps never;
- the windows of agents that are not requesting (already in the table) are obstacles: a step on a
  segment is allowed only when the window fits a free interval of the table (`free_intervals`).
PIBT pushes lower-priority agents out of the way (priority inheritance) where following is
allowed; LaCAM's lazy constraints make the search complete over configurations (the step index is
part of the search state until the last finite reservation of the others has passed).

Hook for the missions (`plan_prioritized` failed for some requests):

    result = plan_configurations(lanes, table, requests, time_limit_s=2.0)
    if result.solved: the plans are reserved in `table`, one per request (traffic.planner.Plan)

The plans are coarser than SIPP's (every segment held for a whole step T); re-planning them with
SIPP later, one at a time against the others, shortens them (as `traffic.lns` does on grids).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from corridor.traffic.occupancy import OccupancyTable, ReservationConflict, Window
from corridor.traffic.planner import MultiPlanResult, Plan, Request, SegmentGraph


@dataclass(slots=True, eq=False)
class _Node:
    config: tuple[int, ...]
    step: int
    parent: _Node | None
    priorities: list[float]
    order: list[int]
    tree: deque[tuple[tuple[int, ...], tuple[int, ...]]] = field(default_factory=deque)


def plan_configurations(
    graph: SegmentGraph,
    table: OccupancyTable,
    requests: Sequence[Request],
    *,
    time_limit_s: float = 5.0,
    node_limit: int = 200_000,
    seed: int = 0,
    clock: Callable[[], float] = time.perf_counter,
) -> MultiPlanResult:
    """Plans and reserves every request by LaCAM + PIBT (module docstring). On success every plan
    is in the table; on failure none of them (the requesting agents' earlier reservations are
    released first, as in `plan_prioritized`)."""
    started = clock()
    ids = [r.agent_id for r in requests]
    if len(set(ids)) != len(ids):
        raise ValueError("one request per agent")
    for request in requests:
        table.release_agent(request.agent_id)

    def failed(reason: str) -> MultiPlanResult:
        return MultiPlanResult(
            solved=False, runtime_s=clock() - started, version=table.version, failure=reason, order=tuple(ids)
        )

    if not requests:
        return MultiPlanResult(solved=True, runtime_s=0.0, version=table.version)
    segments = list(graph.segment_ids())
    index = {s: k for k, s in enumerate(segments)}
    succ = [[index[v] for v in graph.successors(s) if v in index] for s in segments]
    conflicts = [[index[v] for v in graph.conflicting(s) if v in index and v != s] for s in segments]
    n = len(requests)
    starts = [index[r.start] for r in requests]
    goals = [index[r.goal] for r in requests]
    t0 = max(r.t_start_s for r in requests)
    step_s = max(graph.traversal_time_s(s, r.speed) for s in segments for r in requests) + table.headway_s + 1e-6
    following = table.headway_s == 0.0
    # Distances in steps to each goal (BFS on the reversed successor graph).
    predecessors: list[list[int]] = [[] for _ in segments]
    for u, vs in enumerate(succ):
        for v in vs:
            predecessors[v].append(u)
    dist: dict[int, list[int]] = {}
    for goal in set(goals):
        d = [math.inf] * len(segments)
        d[goal] = 0
        queue = deque([goal])
        while queue:
            v = queue.popleft()
            for u in predecessors[v]:
                if d[u] == math.inf:
                    d[u] = d[v] + 1
                    queue.append(u)
        dist[goal] = [int(x) if x != math.inf else 1 << 30 for x in d]
    h = [dist[g] for g in goals]
    for agent in range(n):
        if h[agent][starts[agent]] >= 1 << 30:
            return failed(f"agent {ids[agent]!r}: its goal cannot be reached from its start")
    free = [table.free_intervals(s, t_from_s=t0) for s in segments]
    horizon = 0
    for intervals in free:
        finite = [hi for _, hi in intervals if hi != math.inf] + [lo for lo, _ in intervals if lo != math.inf]
        if finite:
            horizon = max(horizon, int(math.ceil((max(finite) - t0) / step_s)) + 1)
    fits_cache: dict[tuple[int, int], bool] = {}

    def fits(cell: int, step: int) -> bool:
        """The window of `step` on `cell` (and the cells conflicting with it) is free in the table."""
        if step > horizon:
            step = horizon  # beyond the others' last finite window nothing changes
        key = (cell, step)
        cached = fits_cache.get(key)
        if cached is not None:
            return cached
        t_in, t_out = t0 + step * step_s, t0 + (step + 1) * step_s
        ok = all(any(lo <= t_in + 1e-9 and t_out <= hi + 1e-9 for lo, hi in free[c]) for c in (cell, *conflicts[cell]))
        fits_cache[key] = ok
        return ok

    for agent in range(n):
        if not fits(starts[agent], 0):
            return failed(f"agent {ids[agent]!r}: its start is held by another agent's reservation")
        if not fits(goals[agent], horizon) and requests[agent].park_at_goal:
            return failed(f"agent {ids[agent]!r}: its goal is held for ever by another agent")
    rng = np.random.default_rng(seed)

    def pibt(
        q_from: tuple[int, ...], step: int, who: tuple[int, ...], where: tuple[int, ...], order: list[int]
    ) -> tuple[int, ...] | None:
        q_to = [-1] * n
        now: dict[int, int] = {c: a for a, c in enumerate(q_from)}
        taken: dict[int, int] = {}  # cell -> agent holding it (or a cell conflicting with it) next step

        def blocked_next(cell: int, agent: int) -> bool:
            if cell in taken and taken[cell] != agent:
                return True
            return any(c in taken and taken[c] != agent for c in conflicts[cell])

        def blocked_now(cell: int, agent: int) -> bool:
            """Entering a cell held now (or conflicting with one held now) by another agent."""
            if following:
                return False
            holder = now.get(cell)
            if holder is not None and holder != agent:
                return True
            return any(now.get(c, agent) != agent for c in conflicts[cell])

        def take(agent: int, cell: int) -> None:
            q_to[agent] = cell
            taken[cell] = agent

        def push(agent: int) -> bool:
            here = q_from[agent]
            options = [here, *succ[here]]
            keys = [h[agent][c] + float(rng.random()) * 0.5 for c in options]
            for _, cell in sorted(zip(keys, options, strict=True)):
                if blocked_next(cell, agent) or not fits(cell, step + 1):
                    continue
                if cell != here and blocked_now(cell, agent):
                    continue
                other = now.get(cell)
                if other is not None and other != agent and q_to[other] == here:
                    continue  # swap
                take(agent, cell)
                if other is not None and other != agent and q_to[other] == -1 and not push(other):
                    q_to[agent] = -1  # `other` stays on `cell` (it took it back): try the next one
                    continue
                return True
            q_to[agent] = -1
            if not blocked_next(here, agent) and fits(here, step + 1):
                take(agent, here)
            return False

        for agent, cell in zip(who, where, strict=True):
            if blocked_next(cell, agent) or not fits(cell, step + 1):
                return None
            if cell != q_from[agent] and blocked_now(cell, agent):
                return None
            other = now.get(cell)
            if other is not None and other != agent and q_to[other] == q_from[agent]:
                return None
            take(agent, cell)
        for agent in order:
            if q_to[agent] == -1 and not push(agent):
                if q_to[agent] == -1:
                    return None
        if any(c < 0 for c in q_to):
            return None
        return tuple(q_to)

    def make(config: tuple[int, ...], step: int, parent: _Node | None) -> _Node:
        if parent is None:
            priorities = [h[a][config[a]] / n for a in range(n)]
        else:
            priorities = [
                p - math.floor(p) if config[a] == goals[a] else p + 1.0 for a, p in enumerate(parent.priorities)
            ]
        order = sorted(range(n), key=lambda a: -priorities[a])
        node = _Node(config=config, step=step, parent=parent, priorities=priorities, order=order)
        node.tree.append(((), ()))
        return node

    def key_of(config: tuple[int, ...], step: int) -> tuple[tuple[int, ...], int]:
        return config, min(step, horizon)

    goal_config = tuple(goals)
    root = make(tuple(starts), 0, None)
    explored: dict[tuple[tuple[int, ...], int], _Node] = {key_of(root.config, 0): root}
    stack = [root]
    expansions = 0
    final: _Node | None = None
    while stack:
        node = stack[-1]
        if node.config == goal_config and node.step >= horizon - 1:
            final = node  # all on their goals, and the others' finite windows are over
            break
        expansions += 1
        if expansions > node_limit or clock() - started > time_limit_s:
            return failed(f"configuration search budget ({node_limit} expansions or {time_limit_s:g} s) reached")
        if not node.tree:
            stack.pop()
            continue
        who, where = node.tree.popleft()
        depth = len(who)
        if depth < n:
            agent = node.order[depth]
            here = node.config[agent]
            options = [here, *succ[here]]
            rng.shuffle(options)
            for cell in options:
                node.tree.append(((*who, agent), (*where, cell)))
        q_to = pibt(node.config, node.step, who, where, node.order)
        if q_to is None:
            continue
        key = key_of(q_to, node.step + 1)
        known = explored.get(key)
        if known is not None:
            stack.append(known)
            continue
        child = make(q_to, node.step + 1, node)
        explored[key] = child
        stack.append(child)
    if final is None:
        return failed("the configuration search found no solution")
    configs: list[tuple[int, ...]] = []
    walk: _Node | None = final
    while walk is not None:
        configs.append(walk.config)
        walk = walk.parent
    configs.reverse()
    plans: dict[str, Plan] = {}
    for agent, request in enumerate(requests):
        column = [config[agent] for config in configs]
        away = [k for k, c in enumerate(column) if c != goals[agent]]
        end = (away[-1] + 2) if away else 1
        column = column[:end]
        windows: list[Window] = []
        for k, cell in enumerate(column):
            t_in = t0 + k * step_s
            if windows and windows[-1][0] == segments[cell]:
                continue
            if windows:
                windows[-1] = (windows[-1][0], windows[-1][1], t_in)
            windows.append((segments[cell], t_in, math.inf))
        arrival = windows[-1][1]
        if not request.park_at_goal:
            windows[-1] = (windows[-1][0], arrival, arrival + step_s)
        if request.t_start_s < t0:  # hold the start from the request's own start time on
            first = windows[0]
            windows[0] = (first[0], request.t_start_s, first[2])
        plans[request.agent_id] = Plan(
            agent_id=request.agent_id,
            plan_id=request.plan_id or request.agent_id,
            windows=tuple(windows),
            t_start_s=request.t_start_s,
            arrival_s=arrival,
            parked=request.park_at_goal,
            expansions=expansions,
        )
    reserved: list[str] = []
    try:
        for plan in plans.values():
            table.reserve_plan(plan.agent_id, plan.plan_id, plan.windows)
            reserved.append(plan.plan_id)
    except ReservationConflict as error:
        for plan_id in reserved:
            table.release_plan(plan_id)
        return failed(f"the configuration plan conflicts with the table: {error}")
    return MultiPlanResult(
        solved=True, plans=plans, order=tuple(ids), runtime_s=clock() - started, version=table.version
    )
