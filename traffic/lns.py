"""Large-neighbourhood search on a grid MAPF solution (after Li et al., IJCAI 2021, "Anytime
Multi-Agent Path Finding via Large Neighborhood Search"): repeatedly take a group of agents out of
the occupancy table, re-plan them one after the other with SIPP against everybody else's
reservations (`_grid_kernel.plan_agents`, goal held for ever), and keep the new paths when the
group's sum of costs fell; otherwise put the old ones back. The solution stays conflict-free at
every iteration, so the search can stop at any time.

Neighbourhoods (alternating): agent-based — the agent with a large delay (drawn with probability
proportional to cost − its shortest distance), plus the agents holding windows on the cells of
one of its shortest paths (those in its way); and random — agents drawn uniformly. Group size
`group_size` (default 4). The budget is `iterations` (deterministic for a seed) and
`time_limit_s` (a safety net), whichever ends first.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from corridor.traffic.grid import _Buffers

IntArray = NDArray[np.int32]


@dataclass(frozen=True, slots=True, kw_only=True)
class LnsReport:
    iterations: int
    accepted: int
    initial_cost: int
    final_cost: int
    runtime_s: float


def _shortest_path_cells(start: int, h: IntArray, nbr: IntArray, rng: np.random.Generator) -> IntArray:
    cells = [start]
    c = start
    while h[c] > 0:
        options = [int(v) for v in nbr[c] if v >= 0 and h[v] == h[c] - 1]
        c = options[int(rng.integers(len(options)))]
        cells.append(c)
    return np.array(cells, dtype=np.int32)


def improve(
    buffers: _Buffers,
    starts: IntArray,
    goals: IntArray,
    nbr: IntArray,
    h_row_of: IntArray,
    *,
    search_base: int,
    weight: int,
    seed: int,
    iterations: int,
    time_limit_s: float,
    group_size: int = 4,
    node_cap: int = 1 << 16,
    clock: Callable[[], float] = time.perf_counter,
) -> tuple[LnsReport, int]:
    """Improves the paths held in `buffers` (path_start/path_len per agent, all reserved in its
    table) in place; returns the report and the next free search id."""
    from corridor.traffic import _grid_kernel as grid_kernel
    from corridor.traffic import _pibt_kernel as kernel

    started = clock()
    n = int(len(starts))
    rng = np.random.default_rng(seed)
    if buffers.pool != node_cap:  # the same node pool whatever the SIPP phase grew it to: repeatable
        buffers.pool = node_cap
        buffers._alloc_nodes()
    lower = buffers.h_rows[h_row_of, starts].astype(np.int64)

    def cost(agent: int) -> int:
        return int(buffers.path_time[buffers.path_start[agent] + buffers.path_len[agent] - 1])

    costs = np.array([cost(a) for a in range(n)], dtype=np.int64)
    initial = int(costs.sum())
    fill = int((buffers.path_start + buffers.path_len).max()) if n else 0
    mark = np.zeros(n, dtype=np.int32)
    agent_bound = np.full(n, grid_kernel.INF, dtype=np.int32)  # only the group's sum is bounded
    found = np.empty(max(4 * group_size, 64), dtype=np.int32)
    accepted = 0
    done = 0
    k = min(group_size, n)
    if n < 2:
        return LnsReport(iterations=0, accepted=0, initial_cost=initial, final_cost=initial, runtime_s=0.0), search_base
    while done < iterations and clock() - started < time_limit_s:
        done += 1
        delay = (costs - lower).astype(np.float64)
        if done % 2 == 1 and delay.sum() > 0:
            seed_agent = int(rng.choice(n, p=delay / delay.sum()))
            path = _shortest_path_cells(int(starts[seed_agent]), buffers.h_rows[h_row_of[seed_agent]], nbr, rng)
            count = kernel.agents_on_cells(
                path, int(costs[seed_agent]), buffers.off, buffers.cnt, buffers.p_in, buffers.p_agent, mark, found
            )
            others = [int(a) for a in found[:count] if a != seed_agent]
            rng.shuffle(others)
            # First those that pass the seed's goal after it could have settled there: they make
            # it wait (the SIPP goal interval starts after the last of them).
            goal_cell = np.array([goals[seed_agent]], dtype=np.int32)
            count = kernel.agents_on_cells(
                goal_cell, int(grid_kernel.INF), buffers.off, buffers.cnt, buffers.p_in, buffers.p_agent, mark, found
            )
            late = [int(a) for a in found[:count] if a != seed_agent]
            rng.shuffle(late)
            late_set = set(late)
            others = [*late, *(a for a in others if a not in late_set)]
            group = [seed_agent, *others[: k - 1]]
            while len(group) < k:
                extra = int(rng.integers(n))
                if extra not in group:
                    group.append(extra)
        else:
            group = [int(a) for a in rng.choice(n, size=k, replace=False)]
        old_start = buffers.path_start[np.array(group)].copy()
        old_len = buffers.path_len[np.array(group)].copy()
        old_cost = int(costs[group].sum())
        members = np.array(group, dtype=np.int32)
        kernel.remove_paths(
            members, buffers.path_start, buffers.path_len, buffers.path_cell, buffers.path_time,
            buffers.off, buffers.cnt, buffers.p_in, buffers.p_out, buffers.p_agent,
        )  # fmt: skip
        order = members.copy()
        rng.shuffle(order)
        position = 0
        while True:
            # accept only a strictly lower sum of costs (after a pool growth: what is left of it)
            budget = old_cost - 1 - sum(cost(int(a)) for a in order[:position])
            status, reached, fill = grid_kernel.plan_agents(
                order, position, len(order), starts, goals, nbr, *buffers.table,
                search_base, buffers.h_rows, h_row_of,
                buffers.node_cell, buffers.node_iv, buffers.node_g, buffers.node_parent,
                buffers.heap_key, buffers.heap_node,
                buffers.path_cell, buffers.path_time, buffers.path_start, buffers.path_len, fill,
                buffers.lower, buffers.scratch, buffers.counters, weight, budget, agent_bound,
            )  # fmt: skip
            search_base += len(order) + 1
            position = int(reached)
            if status == grid_kernel.GROW_TABLE:
                buffers.grow_table()
            elif status == grid_kernel.GROW_NODES and buffers.pool < node_cap:
                buffers.grow_nodes()
            elif status == grid_kernel.GROW_PATHS:
                buffers.grow_paths()
            else:
                break
        new_cost = sum(cost(int(a)) for a in order[:position]) if status == grid_kernel.OK else old_cost + 1
        keep = status == grid_kernel.OK and new_cost < old_cost
        if not keep:
            kernel.remove_paths(
                order[:position], buffers.path_start, buffers.path_len, buffers.path_cell, buffers.path_time,
                buffers.off, buffers.cnt, buffers.p_in, buffers.p_out, buffers.p_agent,
            )  # fmt: skip
            buffers.path_start[members] = old_start
            buffers.path_len[members] = old_len
            rest = members
            while len(rest):
                done_count = kernel.insert_paths(
                    rest, buffers.path_start, buffers.path_len, buffers.path_cell, buffers.path_time,
                    *buffers.table, buffers.scratch,
                )  # fmt: skip
                rest = rest[done_count:]
                if len(rest):
                    buffers.grow_table()
        else:
            accepted += 1
            for agent in group:
                costs[agent] = cost(agent)
    report = LnsReport(
        iterations=done,
        accepted=accepted,
        initial_cost=initial,
        final_cost=int(costs.sum()),
        runtime_s=clock() - started,
    )
    return report, search_base
