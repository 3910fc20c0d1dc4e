"""Compiled inner loops of the configuration-based solver (`traffic.lacam`): one PIBT step and the
rebuild of the grid occupancy table for large-neighbourhood search (`traffic.lns`).

Arrays as in `traffic._grid_kernel`: cells are compact indices, `nbr[c, 0..3]` the 4-neighbours
(-1: none), `h_rows[row_of[i], c]` the exact distance from cell c to agent i's goal.

PIBT (Okumura et al. 2022), one step from configuration `q_from` to `q_to`: agents in priority
order each take the free neighbouring cell (or their own) nearest their goal (ties broken by a
seeded random key); an agent that wants the cell of an agent that has not moved yet pushes it
(priority inheritance: the pushed agent chooses next, recursively) and takes another cell when
that agent cannot move away. Vertex and swap conflicts are never created; following into a cell
vacated in the same step is allowed (the MovingAI rules). LaCAM's constraints pin some agents to
given cells first (`who`, `where`); the step fails when those pins already conflict or a
top-level agent finds no cell.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np

from corridor.traffic._grid_kernel import INF, _insert, _room

F = TypeVar("F", bound=Callable[..., Any])

_njit = cast(Callable[[F], F], numba.njit(cache=True, nogil=True))


@_njit
def seed_random(seed: int) -> None:
    """Seeds the generator of the PIBT tie-breaks (numba's own, per thread)."""
    np.random.seed(seed)


@_njit
def _dist(agent: int, cell: int, h_rows: Any, row_of: Any) -> int:
    return int(h_rows[row_of[agent], cell])


@_njit
def _pull_options(v_puller: int, v_pusher: int, nbr: Any, occ_now: Any, goals: Any) -> tuple[int, int]:
    """How many neighbours of `v_puller` (other than `v_pusher`, and other than dead ends held
    by an agent on its goal) the pair could move on to, and one of them."""
    n = 0
    other = -1
    for k in range(4):
        u = nbr[v_puller, k]
        if u < 0 or u == v_pusher:
            continue
        a = occ_now[u]
        degree = 0
        for m in range(4):
            if nbr[u, m] >= 0:
                degree += 1
        if degree == 1 and a != -1 and goals[a] == u:
            continue
        n += 1
        other = u
    return n, other


@_njit
def _swap_required(
    pusher: int,
    puller: int,
    v_pusher0: int,
    v_puller0: int,
    h_rows: Any,
    row_of: Any,
    nbr: Any,
    occ_now: Any,
    goals: Any,
) -> bool:
    """Whether `pusher` (heading into the puller's cell) and `puller` must pass each other: walking
    on along the corridor ahead of them there is no place to step aside before the pusher's
    distance stops falling, and the swap helps both (or the pusher is at its goal)."""
    v_pusher = v_pusher0
    v_puller = v_puller0
    steps = 0
    while _dist(pusher, v_puller, h_rows, row_of) < _dist(pusher, v_pusher, h_rows, row_of):
        n, other = _pull_options(v_puller, v_pusher, nbr, occ_now, goals)
        if n >= 2:
            return False  # room to step aside at v_puller
        if n <= 0:
            break
        v_pusher = v_puller
        v_puller = other
        steps += 1
        if steps > nbr.shape[0]:
            break
    return _dist(puller, v_pusher, h_rows, row_of) < _dist(puller, v_puller, h_rows, row_of) and (
        _dist(pusher, v_pusher, h_rows, row_of) == 0
        or _dist(pusher, v_puller, h_rows, row_of) < _dist(pusher, v_pusher, h_rows, row_of)
    )


@_njit
def _swap_possible(v_pusher0: int, v_puller0: int, nbr: Any, occ_now: Any, goals: Any) -> bool:
    """Whether, pulling back along the corridor from `v_puller0`, a branch is reached where the
    two can pass (a cell with two ways on)."""
    v_pusher = v_pusher0
    v_puller = v_puller0
    steps = 0
    while v_puller != v_pusher0:
        n, other = _pull_options(v_puller, v_pusher, nbr, occ_now, goals)
        if n >= 2:
            return True
        if n <= 0:
            return False
        v_pusher = v_puller
        v_puller = other
        steps += 1
        if steps > nbr.shape[0]:
            return False
    return False


@_njit
def _swap_partner(
    i: int, best: int, q_from: Any, q_to: Any, h_rows: Any, row_of: Any, nbr: Any, occ_now: Any, goals: Any
) -> int:
    """The agent i should pull behind it instead of pushing (the swap of LaCAM2's PIBT), or -1."""
    v0 = q_from[i]
    if best == v0:
        return -1
    j = occ_now[best]
    if (
        j != -1
        and q_to[j] == -1
        and _swap_required(i, j, v0, best, h_rows, row_of, nbr, occ_now, goals)
        and _swap_possible(best, v0, nbr, occ_now, goals)
    ):
        return int(j)
    for k in range(4):  # clearing: a neighbour that must get past i towards i's best cell
        u = nbr[v0, k]
        if u < 0:
            continue
        a = occ_now[u]
        if a == -1 or best == q_from[a]:
            continue
        if _swap_required(a, i, v0, best, h_rows, row_of, nbr, occ_now, goals) and _swap_possible(
            best, v0, nbr, occ_now, goals
        ):
            return int(a)
    return -1


@_njit
def _push(
    i: int, q_from: Any, q_to: Any, h_rows: Any, row_of: Any, nbr: Any, occ_now: Any, occ_next: Any, goals: Any
) -> bool:
    v0 = q_from[i]
    h = h_rows[row_of[i]]
    cands = np.empty(5, dtype=np.int32)
    keys = np.empty(5, dtype=np.float64)
    count = 0
    for k in range(5):
        u = v0 if k == 4 else nbr[v0, k]
        if u < 0:
            continue
        key = h[u] + np.random.random() * 0.5
        m = count  # insertion by key
        while m > 0 and keys[m - 1] > key:
            keys[m] = keys[m - 1]
            cands[m] = cands[m - 1]
            m -= 1
        keys[m] = key
        cands[m] = u
        count += 1
    partner = _swap_partner(i, cands[0], q_from, q_to, h_rows, row_of, nbr, occ_now, goals)
    if partner != -1:  # go the other way first, pulling the partner along
        for k in range(count // 2):
            cands[k], cands[count - 1 - k] = cands[count - 1 - k], cands[k]
    for k in range(count):
        u = cands[k]
        if occ_next[u] != -1:
            continue
        j = occ_now[u]
        if j != -1 and q_to[j] == v0:
            continue  # swap with j
        q_to[i] = u
        occ_next[u] = i
        if (
            j != -1
            and j != i
            and q_to[j] == -1
            and not _push(j, q_from, q_to, h_rows, row_of, nbr, occ_now, occ_next, goals)
        ):
            continue
        if k == 0 and partner != -1 and q_to[partner] == -1 and occ_next[v0] == -1:
            q_to[partner] = v0
            occ_next[v0] = partner
        return True
    q_to[i] = v0
    occ_next[v0] = i
    return False


@_njit
def pibt_step(
    q_from: Any,
    q_to: Any,
    order: Any,
    who: Any,
    where: Any,
    h_rows: Any,
    row_of: Any,
    nbr: Any,
    occ_now: Any,
    occ_next: Any,
    goals: Any,
) -> bool:
    """q_to ← one PIBT step from q_from with agents `who` pinned to `where` (see the module
    docstring). `occ_now` / `occ_next` are per-cell work arrays, -1 on entry and on return."""
    n = q_from.shape[0]
    for i in range(n):
        q_to[i] = -1
        occ_now[q_from[i]] = i
    ok = True
    for k in range(who.shape[0]):
        i = who[k]
        v = where[k]
        if occ_next[v] != -1:
            ok = False
            break
        j = occ_now[v]
        if j != -1 and j != i and q_to[j] == q_from[i]:
            ok = False
            break
        q_to[i] = v
        occ_next[v] = i
    if ok:
        for idx in range(n):
            i = order[idx]
            if q_to[i] == -1 and not _push(i, q_from, q_to, h_rows, row_of, nbr, occ_now, occ_next, goals):
                ok = False
                break
    for i in range(n):
        occ_now[q_from[i]] = -1
        if q_to[i] >= 0:
            occ_next[q_to[i]] = -1
    return ok


@_njit
def rebuild_table(
    include: Any, path_cell: Any, path_time: Any, path_start: Any, path_len: Any,
    off: Any, cap: Any, cnt: Any, p_in: Any, p_out: Any, p_agent: Any, sg: Any, pool_end: Any, scratch: Any,
) -> bool:  # fmt: skip
    """Clears the occupancy table and reserves the stored paths of the agents with `include`
    (each window [arrival, next arrival), the last to INF). False, with the table cleared, when
    the pool lacks room for the blocks that must grow (grow it and call again)."""
    n_agents = include.shape[0]
    cnt[:] = 0
    for agent in range(n_agents):
        if include[agent]:
            begin = path_start[agent]
            for k in range(path_len[agent]):
                scratch[path_cell[begin + k]] += 1
    needed = np.int64(0)
    for agent in range(n_agents):
        if include[agent]:
            begin = path_start[agent]
            for k in range(path_len[agent]):
                c = path_cell[begin + k]
                if scratch[c] > 0:
                    if scratch[c] > cap[c]:
                        needed += _room(cap[c], scratch[c]) * 2 + 32
                    scratch[c] = 0
    if pool_end[0] + needed > p_in.shape[0]:
        return False
    for agent in range(n_agents):
        if include[agent]:
            begin = path_start[agent]
            m = path_len[agent]
            for k in range(m):
                t_out = int(path_time[begin + k + 1]) if k + 1 < m else int(INF)
                _insert(
                    path_cell[begin + k], int(path_time[begin + k]), t_out, agent,
                    off, cap, cnt, p_in, p_out, p_agent, sg, pool_end,
                )  # fmt: skip
    return True


@_njit
def remove_path(
    agent: int, begin: int, m: int, path_cell: Any, path_time: Any,
    off: Any, cnt: Any, p_in: Any, p_out: Any, p_agent: Any,
) -> None:  # fmt: skip
    """Takes the windows of one stored path (agent, path_cell/time[begin:begin + m]) out of the
    occupancy table."""
    for k in range(m):
        c = path_cell[begin + k]
        t_in = path_time[begin + k]
        o = off[c]
        n = cnt[c]
        for e in range(n):
            if p_agent[o + e] == agent and p_in[o + e] == t_in:
                for f in range(e, n - 1):
                    p_in[o + f] = p_in[o + f + 1]
                    p_out[o + f] = p_out[o + f + 1]
                    p_agent[o + f] = p_agent[o + f + 1]
                cnt[c] = n - 1
                break


@_njit
def insert_path(
    agent: int, begin: int, m: int, path_cell: Any, path_time: Any,
    off: Any, cap: Any, cnt: Any, p_in: Any, p_out: Any, p_agent: Any, sg: Any, pool_end: Any, scratch: Any,
) -> bool:  # fmt: skip
    """Puts the windows of one stored path into the table (the last to INF); False, touching
    nothing, when the pool lacks room for the blocks that must grow."""
    for k in range(m):
        scratch[path_cell[begin + k]] += 1
    needed = np.int64(0)
    for k in range(m):
        c = path_cell[begin + k]
        if scratch[c] > 0:
            if cnt[c] + scratch[c] > cap[c]:
                needed += _room(cap[c], cnt[c] + scratch[c]) * 2 + 32
            scratch[c] = 0
    if pool_end[0] + needed > p_in.shape[0]:
        return False
    for k in range(m):
        t_out = int(path_time[begin + k + 1]) if k + 1 < m else int(INF)
        _insert(
            path_cell[begin + k], int(path_time[begin + k]), t_out, agent,
            off, cap, cnt, p_in, p_out, p_agent, sg, pool_end,
        )  # fmt: skip
    return True


@_njit
def agents_on_cells(cells: Any, t_max: int, off: Any, cnt: Any, p_in: Any, p_agent: Any, mark: Any, out: Any) -> int:
    """The distinct agents holding a window entered before `t_max` on `cells`, into `out`
    (mark: per-agent work array, 0 on entry and on return); returns how many."""
    count = 0
    for k in range(cells.shape[0]):
        c = cells[k]
        o = off[c]
        for e in range(cnt[c]):
            if p_in[o + e] >= t_max:
                break
            a = p_agent[o + e]
            if mark[a] == 0 and count < out.shape[0]:
                mark[a] = 1
                out[count] = a
                count += 1
    for k in range(count):
        mark[out[k]] = 0
    return count


@_njit
def remove_paths(
    agents: Any,
    path_start: Any,
    path_len: Any,
    path_cell: Any,
    path_time: Any,
    off: Any,
    cnt: Any,
    p_in: Any,
    p_out: Any,
    p_agent: Any,
) -> None:
    """`remove_path` for several agents in one call."""
    for k in range(agents.shape[0]):
        a = agents[k]
        remove_path(a, path_start[a], path_len[a], path_cell, path_time, off, cnt, p_in, p_out, p_agent)


@_njit
def insert_paths(
    agents: Any, path_start: Any, path_len: Any, path_cell: Any, path_time: Any,
    off: Any, cap: Any, cnt: Any, p_in: Any, p_out: Any, p_agent: Any, sg: Any, pool_end: Any, scratch: Any,
) -> int:  # fmt: skip
    """`insert_path` for agents in order; returns how many were inserted (fewer: grow the pool
    and call again with the rest)."""
    for k in range(agents.shape[0]):
        a = agents[k]
        if not insert_path(
            a, path_start[a], path_len[a], path_cell, path_time,
            off, cap, cnt, p_in, p_out, p_agent, sg, pool_end, scratch,
        ):  # fmt: skip
            return k
    return int(agents.shape[0])
