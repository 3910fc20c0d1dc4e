"""LaCAM: lazy constraints addition search over configurations, PIBT as its generator
(Okumura, AAAI 2023 "LaCAM: Search-Based Algorithm for Quick Multi-Agent Pathfinding").

A configuration is the cell of every agent at one step. The high level is a depth-first search
over configurations: a node holds its configuration, the agents' priorities and a queue of
low-level constraints (pins "agent i is at cell v next", added lazily, one agent deeper per
expansion, in the node's priority order). Each time a node is visited its next constraint is
taken and PIBT (`_pibt_kernel.pibt_step`) generates the successor configuration obeying it; a new
configuration becomes a node on top of the stack, a known one is pushed again (LaCAM*'s re-visit,
which keeps the search moving out of dead ends). A node whose constraints are exhausted is
popped. The search is complete: it returns a solution when one exists (given time), and reports
none when every node is exhausted.

Priorities (as in LaCAM): initially the agent's distance to its goal over the number of agents;
each step +1 for agents not on their goal, reset to the fractional part on it; the order is by
decreasing priority. Costs of the result are the step each agent reaches its goal for the last
time (sum of costs).

`lacam` works on the compact arrays of `traffic.grid.GridGraph` (cells, `nbr`) and the BFS tables
`h_rows` of the agents; `traffic.grid.solve_grid_mapf` calls it when prioritised SIPP does not
finish within its share of the budget.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

IntArray = NDArray[np.int32]


@dataclass(slots=True, eq=False)
class _Node:
    config: IntArray
    parent: _Node | None
    priorities: NDArray[np.float64]
    order: IntArray
    tree: deque[tuple[tuple[int, ...], tuple[int, ...]]] = field(default_factory=deque)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class LacamResult:
    """`configs[t, i]` the cell of agent i at step t (t = 0 .. makespan), None when unsolved."""

    configs: IntArray | None
    nodes: int
    generated: int
    runtime_s: float
    failure: str = ""


def lacam(
    starts: IntArray,
    goals: IntArray,
    nbr: IntArray,
    h_rows: IntArray,
    row_of: IntArray,
    *,
    seed: int = 0,
    time_limit_s: float = 60.0,
    node_limit: int = 10_000_000,
    clock: Callable[[], float] = time.perf_counter,
) -> LacamResult:
    """A solution from `starts` to `goals` (see the module docstring). The budget is both
    `node_limit` high-level expansions (deterministic) and `time_limit_s` (a safety net)."""
    from corridor.traffic import _pibt_kernel as kernel

    started = clock()
    n = int(len(starts))
    n_cells = int(nbr.shape[0])
    kernel.seed_random(seed)
    rng = np.random.default_rng(seed)
    occ_now = np.full(n_cells, -1, dtype=np.int32)
    occ_next = np.full(n_cells, -1, dtype=np.int32)
    agents = np.arange(n)
    goals = np.ascontiguousarray(goals, dtype=np.int32)

    def make_node(config: IntArray, parent: _Node | None) -> _Node:
        at_goal = config == goals
        if parent is None:
            priorities = h_rows[row_of, config].astype(np.float64) / max(n, 1)
        else:
            priorities = np.where(at_goal, parent.priorities - np.floor(parent.priorities), parent.priorities + 1.0)
        order = np.argsort(-priorities, kind="stable").astype(np.int32)
        node = _Node(config=config, parent=parent, priorities=priorities, order=order)
        node.tree.append(((), ()))
        return node

    root = make_node(np.ascontiguousarray(starts, dtype=np.int32), None)
    explored: dict[bytes, _Node] = {root.config.tobytes(): root}
    stack: list[_Node] = [root]
    q_to = np.empty(n, dtype=np.int32)
    expansions = 0
    generated = 0
    del agents
    while stack:
        node = stack[-1]
        if np.array_equal(node.config, goals):
            configs: list[IntArray] = []
            walk: _Node | None = node
            while walk is not None:
                configs.append(walk.config)
                walk = walk.parent
            return LacamResult(
                configs=np.stack(configs[::-1]).astype(np.int32),
                nodes=len(explored),
                generated=generated,
                runtime_s=clock() - started,
            )
        if expansions >= node_limit or (expansions & 63 == 0 and clock() - started > time_limit_s):
            return LacamResult(
                configs=None,
                nodes=len(explored),
                generated=generated,
                runtime_s=clock() - started,
                failure=f"LaCAM budget ({node_limit} expansions or {time_limit_s:g} s) reached",
            )
        expansions += 1
        if not node.tree:
            stack.pop()
            continue
        who, where = node.tree.popleft()
        depth = len(who)
        if depth < n:
            agent = int(node.order[depth])
            cell = int(node.config[agent])
            candidates = [cell] + [int(v) for v in nbr[cell] if v >= 0]
            rng.shuffle(candidates)
            for v in candidates:
                node.tree.append(((*who, agent), (*where, v)))
        ok = kernel.pibt_step(
            node.config, q_to, node.order,
            np.array(who, dtype=np.int32), np.array(where, dtype=np.int32),
            h_rows, row_of, nbr, occ_now, occ_next, goals,
        )  # fmt: skip
        if not ok:
            continue
        generated += 1
        key = q_to.tobytes()
        known = explored.get(key)
        if known is not None:
            stack.append(known)
            continue
        child = make_node(q_to.copy(), node)
        explored[key] = child
        stack.append(child)
    return LacamResult(
        configs=None,
        nodes=len(explored),
        generated=generated,
        runtime_s=clock() - started,
        failure="LaCAM exhausted the search: no solution exists",
    )


def waypoints_of(configs: IntArray, goals: IntArray) -> tuple[list[IntArray], list[IntArray]]:
    """Per agent, the (cell, arrival step) waypoints of a configuration sequence, cut at the step
    the agent reaches its goal for the last time (it stays there from then on)."""
    steps_total = configs.shape[0]
    cells: list[IntArray] = []
    steps: list[IntArray] = []
    for agent in range(configs.shape[1]):
        column = configs[:, agent]
        away = np.flatnonzero(column != goals[agent])
        end = int(away[-1]) + 2 if len(away) else 1  # positions 0 .. end-1
        end = min(end, steps_total)
        column = column[:end]
        change = np.concatenate([[True], column[1:] != column[:-1]])
        cells.append(column[change].astype(np.int32))
        steps.append(np.flatnonzero(change).astype(np.int32))
    return cells, steps
