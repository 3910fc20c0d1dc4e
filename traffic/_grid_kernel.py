"""Compiled inner loops of grid-mode prioritised SIPP (see `traffic.grid` for the algorithm).

Everything here works on compact integer arrays so that numba can compile it (`cache=True`: the
machine code is kept next to this file after the first run):

- cells are indices 0..n-1 of the free cells; `nbr[c, 0..3]` their 4-neighbours (-1: none);
- the occupancy table of the grid keeps each cell's reservations sorted by entry step in a block
  of a shared pool: entries off[c] .. off[c] + cnt[c] of `p_in`, `p_out` (half-open step window
  [in, out), a parked agent's ends at INF) and `p_agent`; a block holds cap[c] reservations and
  moves to the end of the pool with twice the room when full (most cells hold a few windows and a
  few hot cells a hundred: fixed rows would be mostly empty and scatter the search's memory);
- safe interval j of cell c is the gap [p_out[off + j - 1], p_in[off + j]) (0 and INF at the
  ends); `sg[off + j]` packs (search id << 32 | best arrival) of state (c, j) for the search.

The search state is (cell, safe interval); g is the earliest arrival step; the heuristic is the
exact BFS distance to the goal, and f = max(g + h, settle) where `settle` is the start of the
goal's last (endless) safe interval, before which the agent cannot stop there. f never decreases
along a path and no state on an optimal path has f above the optimum, so the first goal pop is
still optimal; without `settle` every state with g + h < settle would be expanded first (most of
the map when a later agent's path crosses the goal late). Swap conflicts (two agents exchanging
cells in one step) are detected on the reservations alone: moving c → v arriving at step a swaps
with agent X iff X's window on c starts at a (so a is the end of our interval on c) and X's window
on v ends at a (so a is the start of our interval on v).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np

F = TypeVar("F", bound=Callable[..., Any])
INF = np.int32(1 << 30)
LOW32 = np.int64(0xFFFFFFFF)

_njit = cast(Callable[[F], F], numba.njit(cache=True, nogil=True))

# Heuristic weight w = weight / WEIGHT_ONE (f = g + w·h in fixed point); WEIGHT_ONE: exact A*.
WEIGHT_ONE = 64

# Status codes of `plan_agents`.
OK = 0
FAILED = 1  # an agent found no path: the order must change
GROW_TABLE = 2  # the reservation pool is full
GROW_NODES = 3  # the search's node pool is full
GROW_PATHS = 4  # the output path buffer is full


@_njit
def bfs_distances(goal: int, nbr: Any, dist: Any, queue: Any) -> None:
    """Exact 4-connected distances to `goal` (INF where unreachable), in place."""
    dist[:] = INF
    dist[goal] = 0
    head = 0
    tail = 1
    queue[0] = goal
    while head < tail:
        c = queue[head]
        head += 1
        d = dist[c] + 1
        for k in range(4):
            v = nbr[c, k]
            if v >= 0 and dist[v] == INF:
                dist[v] = d
                queue[tail] = v
                tail += 1


@numba.njit(cache=True, nogil=True, parallel=True)
def bfs_many(goals: Any, nbr: Any, dist: Any) -> None:
    """`bfs_distances` for several goals at once (rows of `dist`), spread over the cores."""
    for k in numba.prange(goals.shape[0]):
        queue = np.empty(nbr.shape[0], dtype=np.int32)
        bfs_distances(goals[k], nbr, dist[k], queue)


@_njit
def reachable(start: int, nbr: Any, blocked: Any, seen: Any, queue: Any) -> None:
    """Marks in `seen` the cells reachable from `start` without entering a `blocked` cell."""
    seen[:] = False
    seen[start] = True
    head = 0
    tail = 1
    queue[0] = start
    while head < tail:
        c = queue[head]
        head += 1
        for k in range(4):
            v = nbr[c, k]
            if v >= 0 and not seen[v] and not blocked[v]:
                seen[v] = True
                queue[tail] = v
                tail += 1


@_njit
def _heap_push(heap_key: Any, heap_node: Any, size: int, key: np.int64, node: int) -> int:
    i = size
    heap_key[i] = key
    heap_node[i] = node
    while i > 0:
        parent = (i - 1) >> 1
        if heap_key[parent] <= heap_key[i]:
            break
        heap_key[parent], heap_key[i] = heap_key[i], heap_key[parent]
        heap_node[parent], heap_node[i] = heap_node[i], heap_node[parent]
        i = parent
    return size + 1


@_njit
def _heap_pop(heap_key: Any, heap_node: Any, size: int) -> int:
    """Removes the root (read it before calling); returns the new size."""
    size -= 1
    heap_key[0] = heap_key[size]
    heap_node[0] = heap_node[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        child = left
        if left + 1 < size and heap_key[left + 1] < heap_key[left]:
            child = left + 1
        if heap_key[i] <= heap_key[child]:
            break
        heap_key[i], heap_key[child] = heap_key[child], heap_key[i]
        heap_node[i], heap_node[child] = heap_node[child], heap_node[i]
        i = child
    return size


@_njit
def sipp_search(
    start: int,
    goal: int,
    h: Any,
    nbr: Any,
    off: Any,
    cnt: Any,
    p_in: Any,
    p_out: Any,
    p_agent: Any,
    sg: Any,
    search_id: int,
    node_cell: Any,
    node_iv: Any,
    node_g: Any,
    node_parent: Any,
    heap_key: Any,
    heap_node: Any,
    counters: Any,
    weight: int,
    max_arrival: int,
) -> int:
    """SIPP from `start` at step 0 to `goal` held forever, arriving by `max_arrival` at the
    latest (INF: no bound; states whose g + h exceeds it are pruned). Returns the goal node
    index, -1 when no path exists, -2 when the node pool is full."""
    pool = node_cell.shape[0]
    stamp = np.int64(search_id) << 32
    o_s = off[start]
    if cnt[start] > 0 and p_in[o_s] == 0:
        return -1
    if h[start] >= INF:
        return -1
    # The agent can only stop in the goal's last safe interval: no arrival before it starts.
    settle = p_out[off[goal] + cnt[goal] - 1] if cnt[goal] > 0 else 0
    if settle >= INF or settle > max_arrival or h[start] > max_arrival:
        return -1  # someone is parked on the goal, or the bound cannot be met
    n_nodes = 1
    node_cell[0] = start
    node_iv[0] = 0
    node_g[0] = 0
    node_parent[0] = -1
    sg[o_s] = stamp
    settle_key = np.int64(settle) * WEIGHT_ONE
    f0 = np.int64(h[start]) * weight
    if f0 < settle_key:
        f0 = settle_key
    size = _heap_push(heap_key, heap_node, 0, (f0 << 32) | np.int64(0x7FFFFFFF), 0)
    while size > 0:
        node = heap_node[0]
        size = _heap_pop(heap_key, heap_node, size)
        c = node_cell[node]
        i = node_iv[node]
        t = node_g[node]
        o_c = off[c]
        if (sg[o_c + i] & LOW32) < t:
            continue  # a better copy of this state was expanded already
        counters[0] += 1
        n_c = cnt[c]
        hi_c = p_in[o_c + i] if i < n_c else INF
        if c == goal and hi_c == INF:
            return int(node)
        for k in range(4):
            v = nbr[c, k]
            if v < 0 or h[v] >= INF:
                continue
            nv = cnt[v]
            o_v = off[v]
            # First interval of v that ends after t + 1: binary search on the sorted entries.
            lo_j = 0
            hi_j = nv
            while lo_j < hi_j:
                mid = (lo_j + hi_j) >> 1
                if p_in[o_v + mid] > t + 1:
                    hi_j = mid
                else:
                    lo_j = mid + 1
            for j in range(lo_j, nv + 1):
                lo_v = p_out[o_v + j - 1] if j > 0 else 0
                hi_v = p_in[o_v + j] if j < nv else INF
                if lo_v > hi_c:
                    break
                a = t + 1 if t + 1 > lo_v else lo_v
                if a > hi_c or a >= hi_v:
                    continue
                if a == hi_c and a == lo_v and j > 0 and p_agent[o_c + i] == p_agent[o_v + j - 1]:
                    continue  # swap with the agent that enters c as we leave it
                if a + h[v] > max_arrival:
                    continue
                packed = sg[o_v + j]
                if (packed & ~LOW32) == stamp and (packed & LOW32) <= a:
                    continue
                if n_nodes >= pool:
                    return -2
                sg[o_v + j] = stamp | np.int64(a)
                node_cell[n_nodes] = v
                node_iv[n_nodes] = j
                node_g[n_nodes] = a
                node_parent[n_nodes] = node
                f = np.int64(a) * WEIGHT_ONE + np.int64(h[v]) * weight
                if f < settle_key:
                    f = settle_key
                key = (f << 32) | np.int64(0x7FFFFFFF - a)
                size = _heap_push(heap_key, heap_node, size, key, n_nodes)
                n_nodes += 1
    return -1


@_njit
def _room(cap_c: int, need: int) -> int:
    """The block capacity a cell needs to hold `need` reservations (doubling)."""
    while cap_c < need:
        cap_c *= 2
    return cap_c


@_njit
def _insert(
    c: int, t_in: int, t_out: int, agent: int,
    off: Any, cap: Any, cnt: Any, p_in: Any, p_out: Any, p_agent: Any, sg: Any, pool_end: Any,
) -> None:  # fmt: skip
    """Inserts one window, moving the cell's block when full (the caller checked the pool room)."""
    n = cnt[c]
    if n == cap[c]:
        new_cap = 2 * cap[c]
        new_off = pool_end[0]
        pool_end[0] = new_off + new_cap + 1
        old = off[c]
        for k in range(n):
            p_in[new_off + k] = p_in[old + k]
            p_out[new_off + k] = p_out[old + k]
            p_agent[new_off + k] = p_agent[old + k]
        for k in range(new_cap + 1):
            sg[new_off + k] = 0
        off[c] = new_off
        cap[c] = new_cap
    o = off[c]
    k = n
    while k > 0 and p_in[o + k - 1] > t_in:
        p_in[o + k] = p_in[o + k - 1]
        p_out[o + k] = p_out[o + k - 1]
        p_agent[o + k] = p_agent[o + k - 1]
        k -= 1
    p_in[o + k] = t_in
    p_out[o + k] = t_out
    p_agent[o + k] = agent
    cnt[c] = n + 1


@_njit
def reinsert(
    order: Any, count: int, path_cell: Any, path_time: Any, path_start: Any, path_len: Any,
    off: Any, cap: Any, cnt: Any, p_in: Any, p_out: Any, p_agent: Any, sg: Any, pool_end: Any,
) -> None:  # fmt: skip
    """Rebuilds the reservations from the stored paths of agents order[:count] (prefix reuse);
    they held these windows before, so no block has to grow."""
    cnt[:] = 0
    for pos in range(count):
        agent = order[pos]
        begin = path_start[agent]
        m = path_len[agent]
        for k in range(m):
            t_out = int(path_time[begin + k + 1]) if k + 1 < m else int(INF)
            _insert(
                path_cell[begin + k], int(path_time[begin + k]), t_out, agent,
                off, cap, cnt, p_in, p_out, p_agent, sg, pool_end,
            )  # fmt: skip


@_njit
def plan_agents(
    order: Any,
    first: int,
    last: int,
    starts: Any,
    goals: Any,
    nbr: Any,
    off: Any,
    cap: Any,
    cnt: Any,
    p_in: Any,
    p_out: Any,
    p_agent: Any,
    sg: Any,
    pool_end: Any,
    search_base: int,
    h_rows: Any,
    h_row_of: Any,
    node_cell: Any,
    node_iv: Any,
    node_g: Any,
    node_parent: Any,
    heap_key: Any,
    heap_node: Any,
    path_cell: Any,
    path_time: Any,
    path_start: Any,
    path_len: Any,
    path_fill: Any,
    lower: Any,
    scratch: Any,
    counters: Any,
    weight: int,
    budget: int,
    agent_bound: Any,
) -> Any:
    """Plans agents order[first:last] one after the other against the reservations, reserving
    each path (goal held to INF) before the next; counters[0] accumulates SIPP expansions,
    counters[1 + agent] holds those of the agent's last search. `budget` bounds the sum of the
    arrivals of agents order[first:last] (INF: none): each search is bounded by what is left of
    it after the agents before and the shortest distances of the agents after, and by
    `agent_bound[agent]` (a failure then means "not within the bounds").
    Returns (status, index reached, path_fill): on status != OK the agent at `index reached` is
    not planned and nothing of it is reserved."""
    fill = path_fill
    left = np.int64(budget)
    if budget < INF:
        for pos in range(first, last):
            left -= h_rows[h_row_of[order[pos]], starts[order[pos]]]
    for pos in range(first, last):
        agent = order[pos]
        start = starts[agent]
        goal = goals[agent]
        h = h_rows[h_row_of[agent]]  # exact distances to this agent's goal (bfs_many)
        lower[agent] = h[start]
        bound = int(INF)
        if budget < INF:
            bound = int(left + h[start])  # what is left, this agent's shortest distance given back
        if agent_bound[agent] < bound:
            bound = int(agent_bound[agent])
        before = counters[0]
        found = sipp_search(
            start, goal, h, nbr, off, cnt, p_in, p_out, p_agent, sg, search_base + pos + 1,
            node_cell, node_iv, node_g, node_parent, heap_key, heap_node, counters, weight, bound,
        )  # fmt: skip
        counters[1 + agent] = counters[0] - before
        if found == -1:
            return FAILED, pos, fill
        if found == -2:
            return GROW_NODES, pos, fill
        # Walk back to count the states, then check room before touching anything.
        count = 0
        node = found
        while node >= 0:
            count += 1
            node = node_parent[node]
        if fill + count > path_cell.shape[0]:
            return GROW_PATHS, pos, fill
        node = found
        k = count - 1
        while node >= 0:
            path_cell[fill + k] = node_cell[node]
            path_time[fill + k] = node_g[node]
            node = node_parent[node]
            k -= 1
        needed = np.int64(0)
        for k in range(count):
            c = path_cell[fill + k]
            scratch[c] += 1
        for k in range(count):
            c = path_cell[fill + k]
            if scratch[c] > 0:
                if cnt[c] + scratch[c] > cap[c]:
                    needed += _room(cap[c], cnt[c] + scratch[c]) * 2 + 32
                scratch[c] = 0
        if pool_end[0] + needed > p_in.shape[0]:
            return GROW_TABLE, pos, fill
        for k in range(count):
            c = path_cell[fill + k]
            t_in = path_time[fill + k]
            t_out = int(path_time[fill + k + 1]) if k + 1 < count else int(INF)
            _insert(c, t_in, t_out, agent, off, cap, cnt, p_in, p_out, p_agent, sg, pool_end)
        path_start[agent] = fill
        path_len[agent] = count
        fill += count
        if budget < INF:
            left -= path_time[fill - 1] - h[start]
    return OK, last, fill
