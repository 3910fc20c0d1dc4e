"""Grid mode: the occupancy table and SIPP planner on a 4-connected MovingAI grid (DESIGN §3.7).

A free cell is a segment, a move or a wait takes one time step, and two agents conflict when they
hold one cell at one step (vertex conflict) or exchange two cells in one step (swap conflict);
following an agent into the cell it leaves in the same step is allowed (the MovingAI MAPF rules,
Stern et al. 2019). An agent that has arrived stays on its goal for ever.

Algorithm (prioritised planning with safe intervals, Silver 2005; Phillips & Likhachev 2011):
1. Agents are planned one at a time in a priority order (default: shortest true distance first;
   measured on 500 random tasks: sum of costs 1.005-1.02 × the lower bound on den520d, ost003d,
   brc202d and a warehouse, against 1.02-1.09 × for shortest Manhattan distance first and
   1.13-1.40 × for longest first). Each agent runs SIPP over (cell, safe interval) states against
   the reservations of the agents before it, with the exact BFS distance to its goal as heuristic,
   weighted by w (f = g + w·h, default w = 1.1; w = 1 makes each agent's arrival optimal against
   the table, w = 1.1 bounds it by 1.1 × that and expands 2-3× fewer states), and reserves its
   whole path atomically with the goal held to t = ∞ (the paper's parked agent, §3.3).
2. When an agent finds no path because agents parked on their goals wall its goal off (a 1-wide
   corridor), it is moved just before the earliest of those agents and planning resumes there,
   the plans of the agents before that point kept (repair). Any other failure (e.g. it cannot
   leave its start in time): the table is cleared and planning restarts with that agent moved to
   the front of the order; this repeats until all are planned or the time limit passes.
3. Prioritised planning is incomplete: in dense fleets (one-cell aisles, random grids at 10-20 %)
   it restarts for ever. With `fallback` (default), it is given up after `max_restarts` restarts,
   or after `sipp_share` of the budget once it has restarted `RESTARTS_BEFORE_SHARE` times, or at
   `SIPP_CAP` of the budget; then LaCAM (`traffic.lacam`: PIBT inside a search over configurations, complete) solves all
   agents, and large-neighbourhood search (`traffic.lns`) re-plans groups of agents with SIPP
   against the others' reservations for `lns_iterations` iterations or the rest of the budget,
   keeping every improvement. The result says which way it was solved (`method`), the first
   solution's cost and time, and the agents left unplanned when it was not.

The per-cell reservation lists are the grid's occupancy table in compact form (`_grid_kernel`);
`GridMapfResult.windows()` gives the same windows as `traffic.occupancy.Reservation`s for the
general `OccupancyTable`, so the grid solution can be committed and checked like any other plan.

Coordinates: cells are (x = column, y = row) with row 0 the top row, exactly as in `.scen` files
and `traffic.world.read_movingai_grid`; a cell's segment id is `y * width + x`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.occupancy import Reservation

BoolGrid = NDArray[np.bool_]
IntArray = NDArray[np.int32]


class ScenarioError(ValueError):
    """A MovingAI `.scen` file that cannot be used: the message names the file and the line."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ScenarioTask:
    """One line of a MovingAI scenario: start and goal as (x = column, y = row, row 0 on top)."""

    start_x: int
    start_y: int
    goal_x: int
    goal_y: int
    optimal_length: float = math.nan


def parse_scen(text: str, *, label: str) -> list[ScenarioTask]:
    """All tasks of a MovingAI `.scen` text (`version 1` header; tab-separated lines
    `bucket map width height start_x start_y goal_x goal_y optimal_length`). `label` names the
    source in errors (`corridor.maps.read_scen` reads the file).

    Error handling: raises ScenarioError naming the source and line for a malformed line; bounds
    against a map are checked by `check_tasks`.
    """
    tasks: list[ScenarioTask] = []
    for number, line in enumerate(text.splitlines(), start=1):
        words = line.split()
        if not words or (number == 1 and words[0] == "version"):
            continue
        if len(words) != 9:
            raise ScenarioError(f"{label} line {number}: expected 9 fields, got {len(words)}")
        try:
            sx, sy, gx, gy = (int(word) for word in words[4:8])
            optimal = float(words[8])
        except ValueError:
            raise ScenarioError(f"{label} line {number}: coordinates must be integers") from None
        tasks.append(ScenarioTask(start_x=sx, start_y=sy, goal_x=gx, goal_y=gy, optimal_length=optimal))
    if not tasks:
        raise ScenarioError(f"{label} has no task lines")
    return tasks


def check_tasks(blocked: BoolGrid, tasks: Sequence[ScenarioTask]) -> None:
    """Raises ScenarioError when a start or goal is off the map or blocked, or two agents share a
    start or a goal."""
    height, width = blocked.shape
    starts: set[tuple[int, int]] = set()
    goals: set[tuple[int, int]] = set()
    for index, task in enumerate(tasks):
        for what, x, y in (("start", task.start_x, task.start_y), ("goal", task.goal_x, task.goal_y)):
            if not (0 <= x < width and 0 <= y < height):
                raise ScenarioError(f"task {index}: {what} ({x}, {y}) is outside the {width}x{height} map")
            if blocked[y, x]:
                raise ScenarioError(f"task {index}: {what} ({x}, {y}) is a blocked cell")
        start, goal = (task.start_x, task.start_y), (task.goal_x, task.goal_y)
        if start in starts:
            raise ScenarioError(f"task {index}: start {start} is also another agent's start")
        if goal in goals:
            raise ScenarioError(f"task {index}: goal {goal} is also another agent's goal")
        starts.add(start)
        goals.add(goal)


# ---------------------------------------------------------------------------------------------
# Generated instances


def warehouse_grid(
    *,
    shelf_columns: int = 10,
    shelf_rows: int = 20,
    shelf_length: int = 10,
    aisle_width: int = 2,
    shelf_width: int = 1,
    margin: int = 21,
) -> BoolGrid:
    """A warehouse in the style of MovingAI `warehouse-10-20-10-2-1` (blocked = True, row 0 on top):
    `shelf_columns` × `shelf_rows` shelves of `shelf_length` × `shelf_width` cells separated by
    aisles `aisle_width` wide, with open docking strips `margin` wide left and right.
    The defaults give 161 × 63 cells like the benchmark map (the right strip is one cell wider)."""
    width = 2 * margin + shelf_columns * shelf_length + (shelf_columns - 1) * aisle_width + 1
    height = shelf_rows * shelf_width + (shelf_rows + 1) * aisle_width + 1
    blocked = np.zeros((height, width), dtype=np.bool_)
    for row in range(shelf_rows):
        y0 = aisle_width + row * (shelf_width + aisle_width)
        for column in range(shelf_columns):
            x0 = margin + column * (shelf_length + aisle_width)
            blocked[y0 : y0 + shelf_width, x0 : x0 + shelf_length] = True
    return blocked


def random_tasks(blocked: BoolGrid, n_agents: int, *, seed: int) -> list[ScenarioTask]:
    """`n_agents` tasks with distinct random starts and distinct random goals, all in the largest
    4-connected component of the free cells (seeded).

    Error handling: raises ScenarioError when that component has fewer than `n_agents` cells.
    """
    from scipy import ndimage

    labels, count = ndimage.label(~blocked)
    if count == 0:
        raise ScenarioError("the map has no free cell")
    sizes = np.bincount(labels.ravel())[1:]
    biggest = int(np.argmax(sizes)) + 1
    ys, xs = np.nonzero(labels == biggest)
    if len(xs) < n_agents:
        raise ScenarioError(f"the largest free region has {len(xs)} cells, fewer than {n_agents} agents")
    rng = np.random.default_rng(seed)
    starts = rng.choice(len(xs), size=n_agents, replace=False)
    goals = rng.choice(len(xs), size=n_agents, replace=False)
    return [
        ScenarioTask(start_x=int(xs[s]), start_y=int(ys[s]), goal_x=int(xs[g]), goal_y=int(ys[g]))
        for s, g in zip(starts, goals, strict=True)
    ]


# ---------------------------------------------------------------------------------------------
# The grid graph


class GridGraph:
    """The 4-connected graph of the free cells of a grid (blocked = True, row 0 on top).

    Also a `traffic.planner.SegmentGraph`: segment ids are `y * width + x`, every move takes one
    time unit whatever the speed, successors include waiting (handled by SIPP itself).
    """

    def __init__(self, blocked: BoolGrid) -> None:
        if blocked.ndim != 2:
            raise ValueError("the grid must be 2-D")
        self.blocked = np.ascontiguousarray(blocked, dtype=np.bool_)
        self.height, self.width = (int(n) for n in blocked.shape)
        flat_free = np.flatnonzero(~self.blocked.ravel())
        self.flat_of_cell: IntArray = flat_free.astype(np.int32)
        self.cell_of_flat: IntArray = np.full(self.height * self.width, -1, dtype=np.int32)
        self.cell_of_flat[flat_free] = np.arange(len(flat_free), dtype=np.int32)
        ys, xs = np.divmod(flat_free, self.width)
        nbr = np.full((len(flat_free), 4), -1, dtype=np.int32)
        for k, (dx, dy) in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))):
            nx_, ny_ = xs + dx, ys + dy
            inside = (nx_ >= 0) & (nx_ < self.width) & (ny_ >= 0) & (ny_ < self.height)
            target = np.full(len(flat_free), -1, dtype=np.int32)
            target[inside] = self.cell_of_flat[ny_[inside] * self.width + nx_[inside]]
            nbr[:, k] = target
        self.nbr: IntArray = nbr

    @property
    def n_cells(self) -> int:
        return int(self.flat_of_cell.shape[0])

    def cell(self, x: int, y: int) -> int:
        """Compact index of the free cell (x, y); -1 when blocked or outside."""
        if not (0 <= x < self.width and 0 <= y < self.height):
            return -1
        return int(self.cell_of_flat[y * self.width + x])

    def xy(self, cell: int) -> tuple[int, int]:
        y, x = divmod(int(self.flat_of_cell[cell]), self.width)
        return x, y

    # SegmentGraph protocol (segment id = y * width + x) ----------------------------------------
    def segment_ids(self) -> list[int]:
        return [int(flat) for flat in self.flat_of_cell]

    def successors(self, segment_id: int | str) -> list[int | str]:
        cell = int(self.cell_of_flat[int(segment_id)])
        return [int(self.flat_of_cell[v]) for v in self.nbr[cell] if v >= 0]

    def traversal_time_s(self, segment_id: int | str, speed: float) -> float:
        del segment_id, speed
        return 1.0

    def conflicting(self, segment_id: int | str) -> tuple[int | str, ...]:
        del segment_id
        return ()

    def heuristic_s(self, goal: int | str, speed: float) -> dict[int | str, float]:
        """Exact time-to-goal (BFS distance) of every cell that can reach `goal`."""
        from corridor.traffic import _grid_kernel as kernel

        dist = np.empty(self.n_cells, dtype=np.int32)
        queue = np.empty(self.n_cells, dtype=np.int32)
        kernel.bfs_distances(int(self.cell_of_flat[int(goal)]), self.nbr, dist, queue)
        reach = np.flatnonzero(dist < kernel.INF)
        return {int(self.flat_of_cell[c]): float(dist[c]) for c in reach}


# ---------------------------------------------------------------------------------------------
# Solving


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class GridMapfResult:
    """A prioritised-SIPP solution on a grid. `waypoints[i]` is agent i's (cell, arrival step)
    sequence (compact cell indices), empty when not planned."""

    graph: GridGraph = field(repr=False)
    solved: bool
    planned: int
    waypoint_cells: list[IntArray] = field(repr=False)
    waypoint_steps: list[IntArray] = field(repr=False)
    lower_bound: int
    runtime_s: float
    restarts: int
    repairs: int = 0
    expansions: int = 0
    agent_expansions: list[int] = field(default_factory=list, repr=False)
    failed_agents: list[int] = field(default_factory=list)  # the agent that failed, per restart
    failure: str = ""
    #: "sipp" (prioritised SIPP finished) or "lacam+lns" (the configuration-based fallback,
    #: improved by large-neighbourhood search); "" when unsolved.
    method: str = ""
    initial_cost: int = -1  # sum of costs of the first complete solution (-1: none)
    initial_s: float = -1.0  # seconds to the first complete solution (-1: none)
    lns_iterations: int = 0
    lns_accepted: int = 0

    @property
    def unplanned(self) -> list[int]:
        """The agents without a path (empty when solved)."""
        return [agent for agent, steps in enumerate(self.waypoint_steps) if len(steps) == 0]

    @property
    def costs(self) -> list[int]:
        return [int(steps[-1]) if len(steps) else -1 for steps in self.waypoint_steps]

    @property
    def sum_of_costs(self) -> int:
        return sum(cost for cost in self.costs if cost >= 0)

    @property
    def makespan(self) -> int:
        return max(self.costs, default=0)

    def positions(self, agent: int) -> NDArray[np.int32]:
        """(T + 1, 2) array of (x, y), one row per step from t = 0 to arrival."""
        cells = self.waypoint_cells[agent]
        steps = self.waypoint_steps[agent]
        if len(cells) == 0:
            return np.zeros((0, 2), dtype=np.int32)
        repeats = np.append(np.diff(steps), 1)
        per_step = np.repeat(cells, repeats)
        ys, xs = np.divmod(self.graph.flat_of_cell[per_step], self.graph.width)
        return np.stack([xs, ys], axis=1).astype(np.int32)

    def windows(self, agent: int) -> list[tuple[int, float, float]]:
        """Agent i's reserved (segment_id, t_in_s, t_out_s) windows; the last ends at ∞."""
        cells = self.waypoint_cells[agent]
        steps = self.waypoint_steps[agent]
        flats = self.graph.flat_of_cell[cells]
        outs = [float(s) for s in steps[1:]] + [math.inf]
        return [(int(f), float(t), t_out) for f, t, t_out in zip(flats, steps, outs, strict=True)]

    def reservations(self, agent_ids: Sequence[str]) -> Iterator[Reservation]:
        for agent, agent_id in enumerate(agent_ids):
            for segment_id, t_in_s, t_out_s in self.windows(agent):
                yield Reservation(
                    segment_id=segment_id, agent_id=agent_id, plan_id=agent_id, t_in_s=t_in_s, t_out_s=t_out_s
                )


class _Buffers:
    """Growable work arrays of the kernel, reused across restarts."""

    BLOCK = 4  # initial reservations per cell

    def __init__(self, n_cells: int, n_agents: int) -> None:
        block = self.BLOCK + 1
        self.off = np.arange(n_cells, dtype=np.int64) * block
        self.cap = np.full(n_cells, self.BLOCK, dtype=np.int32)
        self.cnt = np.zeros(n_cells, dtype=np.int32)
        size = 2 * n_cells * block
        self.p_in = np.zeros(size, dtype=np.int32)
        self.p_out = np.zeros(size, dtype=np.int32)
        self.p_agent = np.zeros(size, dtype=np.int32)
        self.sg = np.zeros(size, dtype=np.int64)
        self.pool_end = np.array([n_cells * block], dtype=np.int64)
        self.h_rows = np.empty((0, n_cells), dtype=np.int32)
        self.queues = np.empty((1, n_cells), dtype=np.int32)
        self.scratch = np.zeros(n_cells, dtype=np.int32)
        self.pool = max(1 << 16, 4 * n_cells)
        self._alloc_nodes()
        self.path_cell = np.empty(max(1 << 16, 64 * n_agents), dtype=np.int32)
        self.path_time = np.empty_like(self.path_cell)
        self.path_start = np.zeros(n_agents, dtype=np.int64)
        self.path_len = np.zeros(n_agents, dtype=np.int64)
        self.lower = np.zeros(n_agents, dtype=np.int32)
        self.counters = np.zeros(1 + n_agents, dtype=np.int64)

    def _alloc_nodes(self) -> None:
        self.node_cell = np.empty(self.pool, dtype=np.int32)
        self.node_iv = np.empty(self.pool, dtype=np.int32)
        self.node_g = np.empty(self.pool, dtype=np.int32)
        self.node_parent = np.empty(self.pool, dtype=np.int32)
        self.heap_key = np.empty(self.pool, dtype=np.int64)
        self.heap_node = np.empty(self.pool, dtype=np.int32)

    @property
    def table(
        self,
    ) -> tuple[
        NDArray[np.int64], IntArray, IntArray, IntArray, IntArray, IntArray, NDArray[np.int64], NDArray[np.int64]
    ]:
        return self.off, self.cap, self.cnt, self.p_in, self.p_out, self.p_agent, self.sg, self.pool_end

    def clear_table(self) -> None:
        self.cnt[:] = 0
        self.path_len[:] = 0

    def grow_table(self) -> None:
        size = 2 * len(self.p_in)
        self.p_in = np.resize(self.p_in, size)
        self.p_out = np.resize(self.p_out, size)
        self.p_agent = np.resize(self.p_agent, size)
        self.sg = np.resize(self.sg, size)

    def grow_nodes(self) -> None:
        self.pool *= 2
        self._alloc_nodes()

    def grow_paths(self) -> None:
        size = 2 * len(self.path_cell)
        self.path_cell = np.resize(self.path_cell, size)
        self.path_time = np.resize(self.path_time, size)


def _sealing_agent(
    graph: GridGraph,
    buffers: _Buffers,
    order: IntArray,
    position: int,
    start: int,
    goal: int,
    goals: IntArray,
) -> int:
    """When the parked agents order[:position] wall `goal` off from `start`, the earliest position
    among those parked next to the goal's walled-in region; else -1."""
    from corridor.traffic import _grid_kernel as kernel

    parked = goals[order[:position]]
    blocked = np.zeros(graph.n_cells, dtype=np.bool_)
    blocked[parked] = True
    blocked[start] = False
    seen = np.zeros(graph.n_cells, dtype=np.bool_)
    kernel.reachable(int(start), graph.nbr, blocked, seen, buffers.queues[0])
    if seen[goal]:
        return -1
    kernel.reachable(int(goal), graph.nbr, blocked, seen, buffers.queues[0])
    neighbours = graph.nbr[parked]
    touching = ((neighbours >= 0) & seen[np.maximum(neighbours, 0)]).any(axis=1)
    positions = np.flatnonzero(touching)
    return int(positions[0]) if len(positions) else -1


def manhattan_order(tasks: Sequence[ScenarioTask]) -> list[int]:
    """Agents with the shortest Manhattan distance first (ties: scenario order)."""
    distance = [abs(t.start_x - t.goal_x) + abs(t.start_y - t.goal_y) for t in tasks]
    return sorted(range(len(tasks)), key=lambda i: distance[i])


#: With the fallback on, prioritised SIPP never takes more than this share of the time limit,
#: and no more than `sipp_share` of it once it has restarted this many times.
SIPP_CAP = 0.6
RESTARTS_BEFORE_SHARE = 4


def solve_grid_mapf(
    graph: GridGraph,
    tasks: Sequence[ScenarioTask],
    *,
    time_limit_s: float = 60.0,
    seed: int = 0,
    order: Sequence[int] | None = None,
    chunk: int = 32,
    heuristic_weight: float = 1.1,
    heuristic_memory_bytes: int = 512 << 20,
    clock: Callable[[], float] = time.perf_counter,
    fallback: bool = True,
    sipp_share: float = 0.2,
    max_restarts: int = 32,
    lns_iterations: int = 4000,
) -> GridMapfResult:
    """Prioritised SIPP on the grid for `tasks` (see the module docstring).

    `order` is the first priority order, a permutation of the task indices (default: shortest
    true distance first). `heuristic_weight` w makes each search weighted A* (f = g + w·h): an
    agent's arrival is at most w times its best against the table; 1.0 gives exact per-agent
    optima. Measured with 500 agents (den520d, ost003d, brc202d, warehouse): w = 1.1 expands 2-3×
    fewer states than 1.0 for a sum of costs 0.1-0.5 % higher. The BFS distance tables of all
    agents are kept when they fit in `heuristic_memory_bytes` (4 bytes per agent and cell), else
    recomputed per chunk. The time limit is checked between chunks of `chunk` agents.

    Error handling: tasks off the map or on blocked cells raise ScenarioError (call `check_tasks`
    first for the full check), a bad `order` or weight ValueError; running out of time or an
    unreachable goal gives `solved=False` with `failure` saying why.
    """
    from corridor.traffic import _grid_kernel as kernel

    started = clock()
    n_agents = len(tasks)
    starts = np.array([graph.cell(t.start_x, t.start_y) for t in tasks], dtype=np.int32)
    goals = np.array([graph.cell(t.goal_x, t.goal_y) for t in tasks], dtype=np.int32)
    if (starts < 0).any() or (goals < 0).any():
        bad = int(np.flatnonzero((starts < 0) | (goals < 0))[0])
        raise ScenarioError(f"task {bad}: start or goal is blocked or outside the map")
    if not 1.0 <= heuristic_weight <= 4.0:
        raise ValueError(f"heuristic weight must be in [1, 4], got {heuristic_weight}")
    weight_fixed = round(heuristic_weight * kernel.WEIGHT_ONE)
    rng = np.random.default_rng(seed)
    buffers = _Buffers(graph.n_cells, n_agents)
    keep_all = n_agents * graph.n_cells * 4 <= heuristic_memory_bytes
    h_row_of = np.zeros(n_agents, dtype=np.int32)
    if keep_all:
        buffers.h_rows = np.empty((n_agents, graph.n_cells), dtype=np.int32)
        kernel.bfs_many(goals, graph.nbr, buffers.h_rows)
        h_row_of = np.arange(n_agents, dtype=np.int32)
        distances = buffers.h_rows[np.arange(n_agents), starts]
    else:
        distances = np.empty(n_agents, dtype=np.int64)
        rows = np.empty((min(chunk, n_agents), graph.n_cells), dtype=np.int32)
        for begin in range(0, n_agents, chunk):
            end = min(n_agents, begin + chunk)
            kernel.bfs_many(goals[begin:end], graph.nbr, rows)
            distances[begin:end] = rows[np.arange(end - begin), starts[begin:end]]
    if order is None:
        current = np.argsort(distances, kind="stable").astype(np.int32)
    else:
        current = np.array(list(order), dtype=np.int32)
        if sorted(current.tolist()) != list(range(n_agents)):
            raise ValueError("order must be a permutation of the task indices")
    search_base = 0
    restarts = 0
    position = 0
    fill = 0
    failure = ""
    failed_agents: list[int] = []
    repairs = 0
    unreachable = np.flatnonzero(distances >= kernel.INF)
    if len(unreachable):
        failure = f"agent {int(unreachable[0])}: its goal cannot be reached from its start"
    no_bound = np.full(n_agents, kernel.INF, dtype=np.int32)

    def give_up() -> bool:
        """SIPP alone: at the time limit. With the fallback: after `max_restarts` restarts; after
        `sipp_share` of the budget once it has restarted RESTARTS_BEFORE_SHARE times (a search
        that needed a restart or two keeps going: on open maps it finishes, and better than any
        fallback); in any case at SIPP_CAP of the budget, leaving the rest to LaCAM and LNS."""
        elapsed = clock() - started
        if not fallback:
            return elapsed > time_limit_s
        return (
            restarts >= max_restarts
            or (restarts >= RESTARTS_BEFORE_SHARE and elapsed > sipp_share * time_limit_s)
            or elapsed > SIPP_CAP * time_limit_s
        )

    while position < n_agents and not failure:
        if give_up():
            failure = (
                f"prioritised SIPP stopped ({restarts} restarts, {clock() - started:.3g} s) "
                f"with {position} of {n_agents} agents planned"
            )
            break
        last = min(n_agents, position + chunk)
        if not keep_all:
            if buffers.h_rows.shape[0] < last - position:
                buffers.h_rows = np.empty((last - position, graph.n_cells), dtype=np.int32)
            kernel.bfs_many(goals[current[position:last]], graph.nbr, buffers.h_rows)
            h_row_of[current[position:last]] = np.arange(last - position, dtype=np.int32)
        status, reached, fill = kernel.plan_agents(
            current, position, last, starts, goals, graph.nbr, *buffers.table,
            search_base, buffers.h_rows, h_row_of,
            buffers.node_cell, buffers.node_iv, buffers.node_g, buffers.node_parent,
            buffers.heap_key, buffers.heap_node,
            buffers.path_cell, buffers.path_time, buffers.path_start, buffers.path_len, fill,
            buffers.lower, buffers.scratch, buffers.counters, weight_fixed, int(kernel.INF), no_bound,
        )  # fmt: skip
        search_base += n_agents
        position = int(reached)
        if status == kernel.OK:
            continue
        if status == kernel.GROW_TABLE:
            buffers.grow_table()
        elif status == kernel.GROW_NODES:
            buffers.grow_nodes()
        elif status == kernel.GROW_PATHS:
            buffers.grow_paths()
        else:
            failed = int(current[position])
            failed_agents.append(failed)
            blocker = _sealing_agent(graph, buffers, current, position, starts[failed], goals[failed], goals)
            if blocker > 0:
                # Repair: the goal region is sealed by parked agents; the failed agent goes just
                # before the earliest of them and planning resumes there, reusing the plans of
                # the agents before it.
                rest = [int(a) for a in current if a != failed]
                current = np.array([*rest[:blocker], failed, *rest[blocker:]], dtype=np.int32)
                kernel.reinsert(
                    current, blocker, buffers.path_cell, buffers.path_time, buffers.path_start,
                    buffers.path_len, *buffers.table,
                )  # fmt: skip
                repairs += 1
                position = blocker
                continue
            # Restart with the failed agent first; the others keep their relative order, except a
            # small random shuffle among the not-yet-planned ones after repeated failures.
            rest = [int(a) for a in current if a != failed]
            if restarts >= 3:
                tail = rest[position:]
                rng.shuffle(tail)
                rest = rest[:position] + tail
            current = np.array([failed, *rest], dtype=np.int32)
            buffers.clear_table()
            restarts += 1
            position = 0
            fill = 0
    planned = position
    solved = planned == n_agents
    if not solved and fallback and len(unreachable) == 0:
        return _fallback(
            graph, buffers, starts, goals, h_row_of, keep_all, heuristic_memory_bytes, distances,
            started=started, time_limit_s=time_limit_s, seed=seed, weight=weight_fixed,
            search_base=search_base, lns_iterations=lns_iterations, clock=clock,
            sipp_note=failure, restarts=restarts, repairs=repairs,
        )  # fmt: skip
    cells: list[IntArray] = []
    steps: list[IntArray] = []
    planned_agents = set(int(a) for a in current[:planned])
    for agent in range(n_agents):
        if agent in planned_agents:
            begin = int(buffers.path_start[agent])
            end = begin + int(buffers.path_len[agent])
            cells.append(buffers.path_cell[begin:end].copy())
            steps.append(buffers.path_time[begin:end].copy())
        else:
            cells.append(np.zeros(0, dtype=np.int32))
            steps.append(np.zeros(0, dtype=np.int32))
    reachable = distances < kernel.INF
    lower_bound = int(distances[reachable].sum())
    cost = sum(int(st[-1]) for st in steps if len(st)) if solved else -1
    return GridMapfResult(
        graph=graph,
        solved=solved,
        planned=planned,
        waypoint_cells=cells,
        waypoint_steps=steps,
        lower_bound=lower_bound,
        runtime_s=clock() - started,
        restarts=restarts,
        repairs=repairs,
        expansions=int(buffers.counters[0]),
        agent_expansions=[int(n) for n in buffers.counters[1:]],
        failed_agents=failed_agents,
        failure="" if solved else failure,
        method="sipp" if solved else "",
        initial_cost=cost,
        initial_s=clock() - started if solved else -1.0,
    )


def _fallback(
    graph: GridGraph,
    buffers: _Buffers,
    starts: IntArray,
    goals: IntArray,
    h_row_of: IntArray,
    keep_all: bool,
    heuristic_memory_bytes: int,
    distances: NDArray[np.int64] | IntArray,
    *,
    started: float,
    time_limit_s: float,
    seed: int,
    weight: int,
    search_base: int,
    lns_iterations: int,
    clock: Callable[[], float],
    sipp_note: str,
    restarts: int,
    repairs: int,
) -> GridMapfResult:
    """LaCAM for all agents, then LNS within the rest of the budget (module docstring, step 3)."""
    from corridor.traffic import _grid_kernel as kernel
    from corridor.traffic import _pibt_kernel as pibt
    from corridor.traffic.lacam import lacam, waypoints_of
    from corridor.traffic.lns import improve

    n_agents = len(starts)
    lower_bound = int(np.asarray(distances).sum())

    def unsolved(failure: str) -> GridMapfResult:
        empty = [np.zeros(0, dtype=np.int32) for _ in range(n_agents)]
        return GridMapfResult(
            graph=graph, solved=False, planned=0, waypoint_cells=empty, waypoint_steps=list(empty),
            lower_bound=lower_bound, runtime_s=clock() - started, restarts=restarts, repairs=repairs,
            expansions=int(buffers.counters[0]), failure=failure,
        )  # fmt: skip

    if not keep_all:
        if n_agents * graph.n_cells * 4 > 2 * heuristic_memory_bytes:
            return unsolved(f"{sipp_note}; the distance tables of the fallback do not fit in memory")
        buffers.h_rows = np.empty((n_agents, graph.n_cells), dtype=np.int32)
        kernel.bfs_many(goals, graph.nbr, buffers.h_rows)
        h_row_of = np.arange(n_agents, dtype=np.int32)
    remaining = time_limit_s - (clock() - started)
    found = lacam(starts, goals, graph.nbr, buffers.h_rows, h_row_of, seed=seed, time_limit_s=max(remaining, 0.0))
    if found.configs is None:
        return unsolved(f"{sipp_note}; {found.failure}")
    cells, steps = waypoints_of(found.configs, goals)
    initial_s = clock() - started
    total = sum(len(c) for c in cells)
    if total > len(buffers.path_cell):
        buffers.path_cell = np.empty(2 * total, dtype=np.int32)
        buffers.path_time = np.empty_like(buffers.path_cell)
    fill = 0
    for agent in range(n_agents):
        m = len(cells[agent])
        buffers.path_cell[fill : fill + m] = cells[agent]
        buffers.path_time[fill : fill + m] = steps[agent]
        buffers.path_start[agent] = fill
        buffers.path_len[agent] = m
        fill += m
    include = np.ones(n_agents, dtype=np.bool_)
    while not pibt.rebuild_table(
        include, buffers.path_cell, buffers.path_time, buffers.path_start, buffers.path_len,
        *buffers.table, buffers.scratch,
    ):  # fmt: skip
        buffers.grow_table()
    report, _ = improve(
        buffers, starts, goals, graph.nbr, h_row_of, search_base=search_base, weight=weight, seed=seed,
        iterations=lns_iterations, time_limit_s=max(time_limit_s - (clock() - started), 0.0), clock=clock,
    )  # fmt: skip
    out_cells: list[IntArray] = []
    out_steps: list[IntArray] = []
    for agent in range(n_agents):
        begin = int(buffers.path_start[agent])
        end = begin + int(buffers.path_len[agent])
        out_cells.append(buffers.path_cell[begin:end].copy())
        out_steps.append(buffers.path_time[begin:end].copy())
    return GridMapfResult(
        graph=graph,
        solved=True,
        planned=n_agents,
        waypoint_cells=out_cells,
        waypoint_steps=out_steps,
        lower_bound=lower_bound,
        runtime_s=clock() - started,
        restarts=restarts,
        repairs=repairs,
        expansions=int(buffers.counters[0]),
        failure="",
        method="lacam+lns",
        initial_cost=report.initial_cost,
        initial_s=initial_s,
        lns_iterations=report.iterations,
        lns_accepted=report.accepted,
    )


def warm_up() -> float:
    """Loads (or on the very first run compiles) the compiled kernel by solving a 2 × 2 instance;
    returns the seconds it took. Call before timing a solve."""
    started = time.perf_counter()
    graph = GridGraph(np.zeros((2, 2), dtype=np.bool_))
    tasks = [ScenarioTask(start_x=0, start_y=0, goal_x=1, goal_y=1)]
    solve_grid_mapf(graph, tasks, time_limit_s=60.0)
    solve_grid_mapf(graph, tasks, time_limit_s=60.0, max_restarts=0)  # the LaCAM + LNS kernels
    return time.perf_counter() - started


def lower_bound(graph: GridGraph, tasks: Sequence[ScenarioTask]) -> int:
    """Sum over tasks of the BFS shortest-path length (the sum-of-costs lower bound)."""
    from corridor.traffic import _grid_kernel as kernel

    dist = np.empty(graph.n_cells, dtype=np.int32)
    queue = np.empty(graph.n_cells, dtype=np.int32)
    total = 0
    for task in tasks:
        kernel.bfs_distances(graph.cell(task.goal_x, task.goal_y), graph.nbr, dist, queue)
        total += int(dist[graph.cell(task.start_x, task.start_y)])
    return total
