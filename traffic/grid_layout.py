"""Grid layouts, pure (issue 11): sites whose aisles are one robot wide, with cells as the segments.

Lanes (`traffic.lanes`) are w = biggest diameter + 2·error wide, and a dock is a spur one lane
width beside the outermost lane of a corridor with two or more lanes. In a grid-organised site
(MovingAI warehouse-10-20-10-2-1: 1 m cells, shelf blocks with aisles one cell wide) every aisle
holds one two-way lane and no spur: `controller.build_layout` finds room for one dock there. The
grid layout is a `LaneGraph` of another shape, built with `LaneGraph.add_segment`, on which the
same occupancy table, dispatcher, trajectory model, validator and task interface run:

- **Segments.** One per usable cell: a free cell whose centre lies in the AN. A **move** joins two
  4-neighbour cells (both directions) when its path, centre → shared face → centre, keeps r + e(x)
  from the obstacles (the AN's clearance and error fields, as `fleet_types.lane_keeps_margin`
  checks lanes). Only the largest connected part of the cells is kept. A cell whose moves all lie
  on one axis (an aisle cell, a dead end) is a "lane" segment with the polyline face → centre →
  face along that axis; any other cell (a crossing, a turn, an open floor) is a "junction"
  segment whose node is its centre. Every segment is one cell long, which is the longest path
  through it, so the planner's traversal time (length / speed) is what `motion.trajectory_of`
  needs: the agent runs face → centre → face and waits on the axis inside the cell, never on a
  face.
- **Separation.** Every position of an agent lies on its cell's cross (centre to face
  midpoints). Crosses of cells that share only a corner are res/√2 apart, of cells further apart
  at least res; neighbouring cells touch at their shared face, which an agent crosses only at the
  end of one window and the start of the next, so nobody else holds either cell then, and with
  one speed for all (the dispatcher plans one) an agent entering a cell is never nearer to the one
  that left it before than res/√2 (worst case: at the same instant, through two faces at a right
  angle; the table's headway adds to it). So with 2r ≤ res/√2 no two cells conflict (1 m cells:
  r ≤ 0.353 m; the built-in types have 0.2-0.3 m) and the validator's separation check confirms
  it on every test run. Bigger agents (up to r + e ≤ res/2, the AN's limit) get conflicts between
  all cells whose centres are closer than 2r + res (conservative: a cross lies within res/2 of
  its centre).
- **Docks** (parking and task stops) are cells held to t = ∞ by a parked agent, so they are
  spurs, entered and left through one access neighbour, never a through route: first the dead
  ends (a cell with one move), then cells of open floor (their eight neighbours usable and joined
  in a ring), no two docks eight-neighbours. A path through a spur of open floor goes round its
  ring instead, so the cells without the docks stay connected (checked by a graph search, every
  time); at most 2·n + 2 docks (as `docks.add_docks`), spread over the candidates in row order.
  A map with too few of those (no open floor: aisles only) gets aisle cells that are no cut vertex
  of the cells left, one at a time (the aisle through such a dock becomes two dead ends: the last
  resort, it cuts a through-aisle but not the site). Dock ids are `dock:N`, the other cells `cN_M`
  (column N, row M, row 0 at the bottom).
- **Starts.** `Dispatcher.start` gives every agent the nearest free lane segment; a map with fewer
  lane cells than agents (open floor, random grids) gets cells of open floor restricted to one
  axis (eight-neighbours of no dock and no other such cell: paths round them stay open).

The AN and the single-agent planner (`host/plan`, the recording): `single_agent.build_planner` on
the AN works on one-cell aisles (measured on warehouse-10-20-10-2-1: safe and fast queries across
the aisles succeed; the AN holds every free cell), but its fast roadmap is slow there: the whole
layout took 15 s with it (35 s on a busy machine), 1.4 s without it (`visibility.
_add_narrow_vertices` checks every aisle centreline vertex against the AN polygon, which has a
hole per shelf block). `planner=False` builds the
safe roadmap (0.5 s) and the fast roadmap without that pass: safe queries work everywhere, fast
ones only where the smoothed AN reaches (the open floor; through one-cell aisles they are
Unreachable). For simulations and benchmarks that serve no `host/plan`.

Which layout a site gets (`choose_layout_kind`): grid when the cells carry a robot (a one-cell
aisle is in the AN: r + e ≤ res/2 there) and at least `NARROW_SHARE_FOR_GRID` of the safe
roadmap's length runs where `lanes.build_lanes` would lay fewer than two lanes (⌊2 · clearance /
w⌋ < 2 with its own clearance and the lane width `fleet_types` would use): one two-way lane and
no dock. Otherwise lanes. Measured (types sim and large): warehouse-10-20-10-2-1, seeded
`aisle_warehouse` maps, `random_grid` maps and random-32-32-10 (1 m cells: narrow share 0.95-1.0)
→ grid, and so is `grid.warehouse_grid` with two-cell aisles (0.98: the skeleton of a two-cell
aisle runs on one row of cell centres, so the lanes get one lane and 10-12 docks whatever the
fleet); `aisle_warehouse` with 3- and 4-cell aisles (the maps of `bench fleet` and the 50-agent
host test: 0.05-0.09), `cave`, `floor_plan` and den520d at 1 m (0.18-0.37), and `hall`, `rooms`,
`warehouse` (0.5 m cells: a one-cell aisle holds no robot) → lanes. `fleet_types.
build_typed_layout(layout_kind="auto")` also falls back to grid when the lanes it built have too
few docks for the fleet and the cells carry the robot.

Error handling: `build_grid_layout` raises ValueError when the map cannot carry the fleet (no
usable cell, fewer docks than agents + 1, fewer start cells than agents), naming what is missing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import networkx as nx
import numpy as np
from numpy.typing import NDArray

from corridor.traffic.agent_types import AgentSpec
from corridor.traffic.controller import Layout
from corridor.traffic.lanes import LaneGraph, Segment, lane_width
from corridor.traffic.navarea import AgentType, AreaOfNavigation, area_of_navigation
from corridor.traffic.occupancy import SegmentId
from corridor.traffic.roadmap import Weights, build_fast_roadmap, build_safe_roadmap
from corridor.traffic.single_agent import Planner, build_planner
from corridor.traffic.spline import MotionLimits

Points = NDArray[np.float64]
BoolGrid = NDArray[np.bool_]
LayoutKind = Literal["lanes", "grid"]

#: Moves keep r + e(x) within this tolerance (outermost lanes get the same, `controller._clear`).
MARGIN_TOLERANCE_M = 1e-3
#: Choose the grid layout when at least this share of the safe roadmap's length has room for < 2 lanes.
NARROW_SHARE_FOR_GRID = 0.5
#: The quantile of e(x) along the safe roadmap that sizes the lanes (`fleet_types.LANE_ERROR_QUANTILE`).
LANE_ERROR_QUANTILE = 0.9

_STEPS = ((1, 0), (-1, 0), (0, 1), (0, -1))  # (d_col, d_row): east, west, north, south


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class GridCells:
    """The cell graph of a grid layout before it becomes a LaneGraph: `cells` (row, col) in the
    kept component, `moves[k]` the set of neighbour indices of cell k, `docks` indices of dock
    cells (each with one move, its access), `axis_cells` open cells restricted to one axis."""

    cells: list[tuple[int, int]]
    moves: list[set[int]]
    docks: list[int]
    axis_cells: list[int]
    conflicts: dict[int, list[int]]


class GridLaneGraph(LaneGraph):
    """A LaneGraph of cells whose reversed transition matrix (for `heuristic_s`, one reverse
    Dijkstra per goal) is built once instead of once per goal: a site of thousands of cells and
    hundreds of docks asked for the distances to a new dock at every mission (measured on
    warehouse-10-20-10-2-1, 100 agents x 2 missions: 17.5 of 53 s profiled went into rebuilding it)."""

    def add_segment(
        self,
        segment: Segment,
        *,
        successors: Sequence[str] = (),
        predecessors: Sequence[str] = (),
        conflicting: Sequence[str] = (),
    ) -> None:
        super().add_segment(segment, successors=successors, predecessors=predecessors, conflicting=conflicting)
        self.__dict__.pop("_reverse", None)

    def _distances_to(self, goal: str) -> dict[SegmentId, float]:
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import dijkstra

        reverse = self.__dict__.get("_reverse")
        if reverse is None:
            ids = list(self.segments)
            index = {s: k for k, s in enumerate(ids)}
            rows, cols, weights = [], [], []
            for s, targets in self._successors.items():
                for t in targets:  # reversed edge t -> s costs the time spent in s
                    rows.append(index[t])
                    cols.append(index[s])
                    weights.append(max(self.segments[s].length_m, 1e-9))
            matrix = csr_matrix((weights, (rows, cols)), shape=(len(ids), len(ids)))
            reverse = self.__dict__["_reverse"] = (ids, index, matrix)
        ids, index, matrix = reverse
        dist = dijkstra(matrix, directed=True, indices=index[goal])
        finite = np.flatnonzero(np.isfinite(dist))
        return {ids[k]: float(dist[k]) for k in finite.tolist()}


def cell_id(col: int, row: int) -> str:
    return f"c{col}_{row}"


def build_grid_layout(
    grid: NDArray[Any],
    *,
    resolution_m: float,
    robot_radius_m: float,
    navigation_error_m: float,
    n_agents: int,
    docks_required: bool = True,
    planner: bool = True,
) -> Layout:
    """AN → cells → moves → docks (module docstring), for the traffic core, with the error model
    of `controller.build_layout` (e everywhere, 2e at corners). Raises ValueError when the map
    cannot carry the fleet (one dock per agent and a spare, unless `docks_required` is False:
    then at least one)."""
    agent_type = AgentType(
        name="sim", radius_m=robot_radius_m, absolute_error_m=navigation_error_m, relative_error=0.0,
        corner_error_m=navigation_error_m,
    )  # fmt: skip
    an = area_of_navigation(grid, resolution_m=resolution_m, agent_type=agent_type)
    lanes, docks = grid_lanes(an, radius_m=robot_radius_m, n_agents=n_agents, docks_required=docks_required)
    return Layout(an=an, planner=grid_planner(an, full=planner), lanes=lanes, docks=docks)


def grid_planner(an: AreaOfNavigation, *, full: bool = True, limits: MotionLimits | None = None) -> Planner:
    """The single-agent planner of a grid site: `build_planner` (full), or the safe roadmap with a
    fast roadmap without its narrow-passage pass (module docstring)."""
    if full:
        return build_planner(an, limits=limits)
    safe = build_safe_roadmap(an)
    return Planner(
        an=an, safe_roadmap=safe, fast_roadmap=build_fast_roadmap(an), weights=Weights(),
        limits=MotionLimits() if limits is None else limits,
    )  # fmt: skip


def grid_lanes(
    an: AreaOfNavigation, *, radius_m: float, n_agents: int, docks_required: bool = True
) -> tuple[LaneGraph, tuple[str, ...]]:
    """The grid layout's lane graph and dock ids on an AN (module docstring)."""
    if n_agents < 1:
        raise ValueError(f"a fleet needs at least one agent, got {n_agents}")
    res = an.resolution_m
    if not 0.0 < radius_m < res / 2.0:
        raise ValueError(f"a robot of radius {radius_m:g} m does not fit a cell of {res:g} m")
    cells = grid_cells(an, radius_m=radius_m, n_agents=n_agents)
    need = n_agents + 1 if docks_required else 1
    if len(cells.docks) < need:
        raise ValueError(
            f"the map has room for {len(cells.docks)} grid docks (dead ends, open floor, aisle cells), "
            f"a fleet of {n_agents} needs {need}"
        )
    lanes = _lane_graph(an, cells, radius_m=radius_m)
    starts = sum(1 for s in lanes.segments.values() if s.kind == "lane")
    if starts < n_agents:
        raise ValueError(f"the map has room for {starts} start cells (on one axis), {n_agents} agents need one each")
    return lanes, tuple(f"dock:{k}" for k in range(len(cells.docks)))


def grid_cells(an: AreaOfNavigation, *, radius_m: float, n_agents: int) -> GridCells:
    """Usable cells, their moves, the docks and the axis cells (module docstring)."""
    res = an.resolution_m
    usable = np.asarray(an.mask, dtype=np.bool_) & np.asarray(an.free, dtype=np.bool_)
    if not usable.any():
        raise ValueError("no cell of the map is in the area of navigation")
    east = _moves_ok(an, usable, radius_m, axis=1)  # east[r, c]: (r, c) <-> (r, c + 1)
    north = _moves_ok(an, usable, radius_m, axis=0)  # north[r, c]: (r, c) <-> (r + 1, c)
    index = np.full(usable.shape, -1, dtype=np.int64)
    rows, cols = np.nonzero(usable)
    index[rows, cols] = np.arange(len(rows))
    graph = nx.Graph()
    graph.add_nodes_from(range(len(rows)))
    er, ec = np.nonzero(east)
    graph.add_edges_from(zip(index[er, ec].tolist(), index[er, ec + 1].tolist(), strict=True))
    nr, nc = np.nonzero(north)
    graph.add_edges_from(zip(index[nr, nc].tolist(), index[nr + 1, nc].tolist(), strict=True))
    kept = max(nx.connected_components(graph), key=len)
    if len(kept) < 3:
        raise ValueError(f"the largest connected part of the usable cells has {len(kept)} cell(s)")
    order = sorted(kept)  # row-major (np.nonzero order)
    renumber = {old: new for new, old in enumerate(order)}
    cells = [(int(rows[old]), int(cols[old])) for old in order]
    moves = [{renumber[n] for n in graph.neighbors(old)} for old in order]
    at = {cell: k for k, cell in enumerate(cells)}
    conflicts = _conflicts(cells, radius_m=radius_m, res=res)
    spread = max((_chebyshev(cells[k], cells[n]) for k, others in conflicts.items() for n in others), default=0)
    docks = _choose_docks(cells, moves, at, count=2 * n_agents + 2, need=n_agents + 1, spread=spread)
    for dock in docks:  # a spur: keep the move to its access neighbour only
        access = _access_of(cells, moves, at, dock)
        for other in list(moves[dock]):
            if other != access:
                moves[dock].discard(other)
                moves[other].discard(dock)
    dock_set = set(docks)
    axis_cells = _ensure_starts(cells, moves, at, dock_set, need=n_agents, spread=spread)
    _check_connected(moves, {d: {d, *conflicts.get(d, ())} for d in docks}, res)
    return GridCells(cells=cells, moves=moves, docks=docks, axis_cells=axis_cells, conflicts=conflicts)


def _chebyshev(a: tuple[int, int], b: tuple[int, int]) -> int:
    return max(abs(a[0] - b[0]), abs(a[1] - b[1]))


def _moves_ok(an: AreaOfNavigation, usable: BoolGrid, radius_m: float, *, axis: int) -> BoolGrid:
    """Whether the move between each cell and its next one along `axis` (0: north, 1: east)
    keeps r + e(x) from the obstacles on its whole path, centre to centre (sampled every ≤ 0.25 m)."""
    res = an.resolution_m
    if axis == 1:
        pair = usable[:, :-1] & usable[:, 1:]
    else:
        pair = usable[:-1, :] & usable[1:, :]
    rows, cols = np.nonzero(pair)
    ok = np.zeros(usable.shape, dtype=np.bool_)
    if len(rows) == 0:
        return ok
    steps = max(2, math.ceil(res / 0.25))
    fractions = np.linspace(0.0, 1.0, steps + 1)
    x0 = (cols + 0.5) * res
    y0 = (rows + 0.5) * res
    dx, dy = (res, 0.0) if axis == 1 else (0.0, res)
    xs = x0[:, None] + fractions[None, :] * dx
    ys = y0[:, None] + fractions[None, :] * dy
    points = np.stack([xs.ravel(), ys.ravel()], axis=1)
    clearance = an.clearance_points(points).reshape(xs.shape)
    error = an.error_points(points).reshape(xs.shape)
    good = np.all(clearance >= radius_m + error - MARGIN_TOLERANCE_M, axis=1)
    ok[rows[good], cols[good]] = True
    return ok


def _neighbour(at: dict[tuple[int, int], int], cell: tuple[int, int], d_col: int, d_row: int) -> int | None:
    return at.get((cell[0] + d_row, cell[1] + d_col))


def _ball(cell: tuple[int, int], radius: int) -> list[tuple[int, int]]:
    row, col = cell
    return [(row + dr, col + dc) for dr in range(-radius, radius + 1) for dc in range(-radius, radius + 1)]


def _is_open(
    cells: list[tuple[int, int]], moves: list[set[int]], at: dict[tuple[int, int], int], k: int, radius: int = 1
) -> bool:
    """Open floor around cell k: every cell within Chebyshev distance `radius` is usable and joined
    to its four neighbours in that square (so the square's border is a ring of moves round k)."""
    square = set(_ball(cells[k], radius))
    if any(cell not in at for cell in square):
        return False
    for cell in square:
        here = at[cell]
        for d_col, d_row in _STEPS:
            other = (cell[0] + d_row, cell[1] + d_col)
            if other in square and at[other] not in moves[here]:
                return False
    return True


def _choose_docks(
    cells: list[tuple[int, int]],
    moves: list[set[int]],
    at: dict[tuple[int, int], int],
    *,
    count: int,
    need: int,
    spread: int,
) -> list[int]:
    """Dead ends first, then a spread of spaced cells of open floor (module docstring). With
    conflicts reaching `spread` cells, a parked agent blocks its cell's `spread`-square: a dock then
    needs open floor round that square, and no other dock's square on its ring; dead ends (whose
    square may cover an aisle) are not used."""
    chosen: list[int] = []
    taken: set[int] = set()  # docks and their access cells: no other dock there
    if spread == 0:
        for k in range(len(cells)):
            if len(chosen) >= count:
                return chosen
            if len(moves[k]) != 1:
                continue
            access = next(iter(moves[k]))
            if len(moves[access]) < 2 or k in taken or access in chosen:
                continue
            chosen.append(k)
            taken.update((k, access))
    near: set[tuple[int, int]] = set()  # cells too close to an open dock for another one
    spaced: list[int] = []
    for k in range(len(cells)):
        if cells[k] in near or k in taken or not _is_open(cells, moves, at, k, spread + 1):
            continue
        spaced.append(k)
        near.update(_ball(cells[k], 2 * spread + 1))
    room = count - len(chosen)
    if len(spaced) > room:  # spread the ones we keep over the whole list (row order)
        picks = np.unique(np.round(np.linspace(0, len(spaced) - 1, room)).astype(np.int64))
        spaced = [spaced[int(i)] for i in picks] if room > 0 else []
    chosen += spaced
    if spread == 0 and len(chosen) < need:
        chosen += _aisle_docks(cells, moves, chosen, count=need - len(chosen))
    return chosen


def _aisle_docks(cells: list[tuple[int, int]], moves: list[set[int]], docks: list[int], *, count: int) -> list[int]:
    """The last resort of a map without dead ends or open floor: aisle cells that are no cut vertex
    of the cells left (so the rest stays connected with all docks taken; the aisle through them
    becomes two dead ends), spread over the map, no two docks eight-neighbours."""
    taken = set(docks)
    for d in docks:
        taken |= moves[d]
    graph = nx.Graph()
    graph.add_nodes_from(k for k in range(len(cells)) if k not in docks)
    graph.add_edges_from((k, n) for k in graph.nodes for n in moves[k] if n in graph.nodes and k < n)
    near = {cell for d in docks for cell in _ball(cells[d], 1)}
    order = sorted(range(len(cells)), key=lambda k: (k * 7919) % len(cells))  # spread, deterministic
    found: list[int] = []
    cut = set(nx.articulation_points(graph))
    for k in order:
        if len(found) >= count:
            break
        if k in taken or k in cut or cells[k] in near or graph.degree(k) != 2:
            continue
        graph.remove_node(k)
        found.append(k)
        taken |= moves[k]
        near.update(_ball(cells[k], 1))
        cut = set(nx.articulation_points(graph))
    return found


def _access_of(cells: list[tuple[int, int]], moves: list[set[int]], at: dict[tuple[int, int], int], k: int) -> int:
    """The neighbour a dock is entered from: its only one, or (open floor) the first of east,
    west, north, south."""
    if len(moves[k]) == 1:
        return next(iter(moves[k]))
    for d_col, d_row in _STEPS:
        other = _neighbour(at, cells[k], d_col, d_row)
        if other is not None and other in moves[k]:
            return other
    raise AssertionError("an open cell has four moves")


def _axis_of(cells: list[tuple[int, int]], moves: list[set[int]], k: int) -> int | None:
    """0 when every move of cell k is north/south, 1 when east/west, None otherwise."""
    row, col = cells[k]
    vertical = {cells[n][0] != row for n in moves[k]}
    if vertical == {True}:
        return 0
    if vertical == {False}:
        return 1
    return None


def _ensure_starts(
    cells: list[tuple[int, int]],
    moves: list[set[int]],
    at: dict[tuple[int, int], int],
    docks: set[int],
    *,
    need: int,
    spread: int,
) -> list[int]:
    """Restrict cells of open floor to east/west until `need` non-dock cells lie on one axis
    (`Dispatcher.start` places agents on lane segments only); returns those restricted. Such a
    cell keeps off the ring round every dock's square and round every other such cell."""
    have = sum(1 for k in range(len(cells)) if k not in docks and _axis_of(cells, moves, k) is not None)
    if have >= need:
        return []
    near: set[tuple[int, int]] = set()
    for d in docks:
        near.update(_ball(cells[d], spread + 1))
    restricted: list[int] = []
    for k in range(len(cells)):
        if have >= need:
            break
        if k in docks or cells[k] in near or not _is_open(cells, moves, at, k):
            continue
        for d_col, d_row in ((0, 1), (0, -1)):
            other = _neighbour(at, cells[k], d_col, d_row)
            if other is not None:
                moves[k].discard(other)
                moves[other].discard(k)
        restricted.append(k)
        have += 1
        near.update(_ball(cells[k], 1))
    return restricted


def _check_connected(moves: list[set[int]], zones: dict[int, set[int]], res: float) -> None:
    """With every dock occupied (its zone: the dock and the cells in conflict with it) the other
    cells are connected, and the agent on each dock can reach them."""
    blocked = set().union(*zones.values()) if zones else set()
    free = [k for k in range(len(moves)) if k not in blocked]
    if not free:
        raise ValueError("parked agents on every dock would leave no cell free")
    seen = {free[0]}
    frontier = [free[0]]
    while frontier:
        for n in moves[frontier.pop()]:
            if n not in seen and n not in blocked:
                seen.add(n)
                frontier.append(n)
    if len(seen) != len(free):
        raise ValueError(f"the docks cut {len(free) - len(seen)} cell(s) of {res:g} m off the rest (a defect)")
    for dock, zone in zones.items():
        if len(moves[dock]) != 1:
            raise ValueError(f"dock cell {dock} has {len(moves[dock])} ways in (a defect)")
        others = blocked - zone
        reach, frontier, out = {dock}, [dock], False
        while frontier and not out:
            for n in moves[frontier.pop()]:
                if n in seen:
                    out = True
                elif n not in reach and n not in others:
                    reach.add(n)
                    frontier.append(n)
        if not out:
            raise ValueError(f"an agent parked on dock cell {dock} could not leave it (a defect)")


def _lane_graph(an: AreaOfNavigation, grid: GridCells, *, radius_m: float) -> LaneGraph:
    """The LaneGraph of the cells: kinds, polylines, moves both ways and conflicts (module docstring)."""
    res = an.resolution_m
    cells, moves, conflicts = grid.cells, grid.moves, grid.conflicts
    dock_number = {k: n for n, k in enumerate(grid.docks)}
    ids = [f"dock:{dock_number[k]}" if k in dock_number else cell_id(col, row) for k, (row, col) in enumerate(cells)]
    lanes = GridLaneGraph(lane_width_m=res, strategy=1)
    added: set[int] = set()
    for k, (row, col) in enumerate(cells):
        centre = np.array([(col + 0.5) * res, (row + 0.5) * res])
        axis = None if k in dock_number else _axis_of(cells, moves, k)
        if axis is None:
            segment = Segment(segment_id=ids[k], kind="junction", length_m=res, polyline_m=centre[None, :], node=ids[k])
        else:
            step = np.array([0.0, res / 2.0]) if axis == 0 else np.array([res / 2.0, 0.0])
            if len(moves[k]) == 1:  # a dead end: the polyline ends at the open side (a lone
                (n,) = moves[k]  # window runs from the centre that way, see motion.window_paths)
                towards = np.array([(cells[n][1] + 0.5) * res, (cells[n][0] + 0.5) * res]) - centre
                if float(np.dot(towards, step)) < 0:
                    step = -step
            polyline = np.stack([centre - step, centre, centre + step])
            segment = Segment(segment_id=ids[k], kind="lane", length_m=res, polyline_m=polyline)
        linked = [ids[n] for n in sorted(moves[k]) if n in added]
        lanes.add_segment(
            segment, successors=linked, predecessors=linked,
            conflicting=[ids[n] for n in conflicts.get(k, ()) if n in added],
        )  # fmt: skip
        added.add(k)
    return lanes


def _conflicts(cells: Sequence[tuple[int, int]], *, radius_m: float, res: float) -> dict[int, list[int]]:
    """Pairs of cells not to be held at once (module docstring): none while 2r ≤ res/√2."""
    diameter = 2.0 * radius_m
    if diameter <= res / math.sqrt(2.0) + 1e-12:
        return {}
    reach = int(math.ceil((diameter + res) / res))
    at = {cell: k for k, cell in enumerate(cells)}
    found: dict[int, list[int]] = {}
    for k, (row, col) in enumerate(cells):
        for dr in range(-reach, reach + 1):
            for dc in range(-reach, reach + 1):
                other = at.get((row + dr, col + dc))
                if other is not None and other != k and math.hypot(dr, dc) * res < diameter + res:
                    found.setdefault(k, []).append(other)
    return found


# ---------------------------------------------------------------------------------------------
# Lanes or grid


@dataclass(frozen=True, slots=True, kw_only=True)
class LayoutChoice:
    """Why a site gets its layout: `kind`, whether one-cell aisles hold the robot (`grid_fits`),
    the share of the safe roadmap's length with room for fewer than two lanes, and that width."""

    kind: LayoutKind
    grid_fits: bool
    narrow_share: float
    lane_width_m: float


def choose_layout_kind(grid: NDArray[Any], *, resolution_m: float, spec: AgentSpec | AgentType) -> LayoutKind:
    """'grid' or 'lanes' for a map and an agent type (module docstring; `layout_choice` says why)."""
    return layout_choice(grid, resolution_m=resolution_m, spec=spec).kind


def layout_choice(
    grid: NDArray[Any],
    *,
    resolution_m: float,
    spec: AgentSpec | AgentType,
    an: AreaOfNavigation | None = None,
    roadmap: nx.Graph | None = None,
) -> LayoutChoice:
    """The rule of `choose_layout_kind` with its figures; `an` and `roadmap` (the type's AN and
    safe roadmap, when built already) save their cost."""
    kind = spec.navigation_type() if isinstance(spec, AgentSpec) else spec
    if an is None:
        an = area_of_navigation(grid, resolution_m=resolution_m, agent_type=kind)
    half = an.resolution_m / 2.0
    grid_fits = kind.radius_m + kind.navigation_error_m(half) <= half + MARGIN_TOLERANCE_M
    if roadmap is None:
        roadmap = build_safe_roadmap(an)
    points = _roadmap_points(roadmap)
    error = float(np.quantile(an.error_points(points), LANE_ERROR_QUANTILE)) if len(points) else 0.0
    w = lane_width(2.0 * kind.radius_m, error)
    total = narrow = 0.0
    for _, _, data in roadmap.edges(data=True):
        length = float(data.get("length_m", 0.0))
        lanes = max(1, int(math.floor(2.0 * float(data.get("min_clearance_m", 0.0)) / w + 1e-9)))
        total += length
        if lanes < 2:
            narrow += length
    share = narrow / total if total > 0 else 1.0
    chosen: LayoutKind = "grid" if grid_fits and share >= NARROW_SHARE_FOR_GRID else "lanes"
    return LayoutChoice(kind=chosen, grid_fits=grid_fits, narrow_share=share, lane_width_m=w)


def _roadmap_points(roadmap: nx.Graph) -> Points:
    parts = [np.asarray([roadmap.nodes[n]["xy"] for n in roadmap.nodes], dtype=np.float64).reshape(-1, 2)]
    for _, _, data in roadmap.edges(data=True):
        polyline = data.get("polyline")
        if polyline is not None:
            parts.append(np.asarray(polyline, dtype=np.float64).reshape(-1, 2))
    return np.concatenate(parts)
