"""Missions on reserved trajectories, pure (DESIGN §3.7-3.8): docks, dispatch and re-planning.

**Docks.** Docking positions sit off the through lanes: a dock is a spur beside the outermost lane
of a corridor, one lane width further out, reachable only from the lane segment before it and left
only into the segment after it (in the lane's direction). No transition passes through a dock, so a
parked agent (which holds its dock to t = ∞) never blocks through traffic.

**Dispatch.** Every agent first holds the lane segment nearest to where exploration left it
(window to ∞). Missions are handed out one at a time per agent: the goal is a dock no other agent
holds or is heading to (seeded choice); the plan is a SIPP search (`traffic.planner.plan_sipp`) on
the lane graph against the occupancy table from the agent's current segment, reserved atomically.
An agent that cannot be planned now (its way is held) keeps holding its segment and is retried.

**Re-planning** (DESIGN §3.8), all in the table, so the result stays conflict-free by construction:
- *Late* agent L (behind its schedule by more than the slack) is physically on segment S. Agents
  whose windows on S start after now are its victims: each keeps its plan up to the segment before
  S, holds that one, and is re-planned from it (same entry time, so its motion is continuous). L's
  plan is released and L is re-planned from S starting now.
- *Lost* agent (liveliness gone): its future windows are released, its current segment is held
  to ∞ as an obstacle, and every agent whose future windows touch that segment is re-planned the
  same way.

**Executed history.** Every window an agent actually held (plans truncated where they were
replaced) is kept, so an independent validator can check what really happened.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.execution import match_on_plan
from corridor.traffic.geometry import densify, point_at_arc
from corridor.traffic.lanes import LaneGraph, Segment
from corridor.traffic.occupancy import OccupancyTable, Reservation, ReservationConflict, Window
from corridor.traffic.planner import HeuristicCache, plan_sipp

Points = NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True)
class MissionParams:
    missions_per_agent: int = 3
    speed_mps: float = 1.0
    slack_s: float = 3.0  # late beyond this → re-plan
    start_margin_s: float = 1.0  # a new plan starts this long after it is made (delivery time)
    seed: int = 0


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Dispatch:
    """A plan to send to an agent: its segment windows and its timed trajectory."""

    agent_id: str
    plan_id: str
    mission_index: int
    goal: str
    windows: tuple[Window, ...]
    times_s: Points
    points_m: Points


@dataclass(slots=True)
class _Agent:
    agent_id: str
    status: str = "waiting"  # waiting | moving | parked | done | lost | stuck
    segment: str = ""  # where it is (held) when not moving
    completed: int = 0
    goal: str = ""
    dispatch: Dispatch | None = None
    plan_counter: int = 0
    matched_index: int = 0
    ready_s: float = 0.0  # a waiting agent is retried once it stands on its held segment
    failed_version: int = -1  # table version of its last failed attempt (no change: no retry)


def _normal(points: Points) -> tuple[float, float]:
    dx, dy = points[-1] - points[0]
    norm = math.hypot(dx, dy) or 1.0
    return -dy / norm, dx / norm


DOCK_CLEARANCE_SHARE = 0.85  # a dock keeps this share of a lane width from every lane's centreline


def _distance_to_polyline(points: Points, x: float, y: float) -> float:
    if len(points) == 1:
        return math.hypot(points[0, 0] - x, points[0, 1] - y)
    a, b = points[:-1], points[1:]
    d = b - a
    length2 = np.maximum((d * d).sum(axis=1), 1e-18)
    t = np.clip(((np.array([x, y]) - a) * d).sum(axis=1) / length2, 0.0, 1.0)
    nearest = a + t[:, None] * d
    return float(np.min(np.hypot(nearest[:, 0] - x, nearest[:, 1] - y)))


def add_docks(lanes: LaneGraph, *, count: int, inside: Any, spacing_m: float | None = None) -> list[str]:
    """Add up to `count` dock spurs to the lane graph (module docstring); returns their ids.

    `inside(x, y) -> bool` says whether a point is in the area of navigation. Candidates are the
    boundaries between consecutive segments of every corridor's outermost lanes, tried in a
    deterministic order spread over the corridors; docks are at least `spacing_m` apart (default
    two lane widths).
    """
    width = lanes.lane_width_m
    spacing = 2.0 * width if spacing_m is None else spacing_m
    candidates: list[tuple[int, str, str, tuple[float, float]]] = []
    for lane_id in sorted(lanes.lanes):
        lane = lanes.lanes[lane_id]
        siblings = [lanes.lanes[i] for i in lanes.edge_lanes.get(lane.edge, [])]
        if lane.direction == "both" or not siblings:
            continue
        if abs(lane.offset_m) < max(abs(s.offset_m) for s in siblings) - 1e-9:
            continue  # only the outermost lanes on either side
        order = list(lane.segment_ids) if lane.direction == "forward" else list(reversed(lane.segment_ids))
        for position, (before, after) in enumerate(zip(order, order[1:], strict=False)):
            seg = lanes.segments[before]
            path = seg.polyline_m if lane.direction == "forward" else seg.polyline_m[::-1]
            nx_, ny_ = _normal(path)
            side = 1.0 if lane.offset_m > 0 else -1.0  # outward: away from the centreline
            if lane.direction == "backward":
                side = -side
            x = float(path[-1, 0] + side * nx_ * width)
            y = float(path[-1, 1] + side * ny_ * width)
            candidates.append((position, before, after, (x, y)))
    candidates.sort(key=lambda c: (c[0] % 7, c[0], c[1]))
    junctions = [(seg.polyline_m[0], seg.length_m / 2.0) for seg in lanes.segments.values() if seg.kind == "junction"]
    lane_points = {sid: seg.polyline_m for sid, seg in lanes.segments.items() if seg.kind == "lane"}
    docks: list[str] = []
    placed: list[tuple[float, float]] = []
    for _, before, after, (x, y) in candidates:
        if len(docks) >= count:
            break
        if not inside(x, y) or any(math.hypot(x - px, y - py) < spacing for px, py in placed):
            continue
        # clear of junction crossings, and of every lane's centreline (its own lane's included)
        if any(math.hypot(x - node[0], y - node[1]) < r_j + width for node, r_j in junctions):
            continue
        if any(_distance_to_polyline(pts, x, y) < DOCK_CLEARANCE_SHARE * width for pts in lane_points.values()):
            continue
        dock_id = f"dock:{len(docks)}"
        lanes.add_segment(
            Segment(segment_id=dock_id, kind="junction", length_m=width, polyline_m=np.array([[x, y]]), node=dock_id),
            successors=[after],
            predecessors=[before],
        )
        docks.append(dock_id)
        placed.append((x, y))
    return docks


def _lane_path(lanes: LaneGraph, windows: Sequence[Window], k: int) -> Points:
    """Lane segment k's polyline in travel order, known from its neighbours in the plan."""
    segment = lanes.segments[str(windows[k][0])]
    path = segment.polyline_m
    if k + 1 < len(windows):
        target = _anchor(lanes, str(windows[k + 1][0]))
        forward = math.dist(path[-1], target) <= math.dist(path[0], target)
    elif k > 0:
        source = _anchor(lanes, str(windows[k - 1][0]))
        forward = math.dist(path[0], source) <= math.dist(path[-1], source)
    else:
        forward = segment.direction != "backward"
    return path if forward else path[::-1]


def _anchor(lanes: LaneGraph, segment_id: str) -> tuple[float, float]:
    segment = lanes.segments[segment_id]
    if segment.kind == "lane":
        return lanes.midpoint(segment_id)
    x, y = segment.polyline_m[0]
    return float(x), float(y)


KNOT_SPACING_M = 0.5  # at most this far apart along a path (junction legs are several metres)


HOLD_BACK_SHARE = 0.6  # a lane segment's waiting point lies this share of its length before its exit


def trajectory_of(lanes: LaneGraph, windows: Sequence[Window], speed_mps: float) -> tuple[Points, Points]:
    """Timed positions of a plan, times strictly increasing.

    In each window the agent moves at `speed_mps`, waits at the window's waiting point, and moves
    on so that it crosses into the next segment exactly at t_out. It never waits on a segment
    boundary, where an agent entering the next segment from another lane or a dock would meet it:
    on a lane it waits `HOLD_BACK_SHARE` of the segment before its exit; in a junction (or dock) it
    crosses from where it came in, over the node point (where it waits), to the entry of the next
    segment — a zone of length 2·r_j crossed at speed, never a jump. A window shorter than its
    path (it cannot be, with SIPP's traversal times) is crossed faster. Every stretch of motion
    between two stops is then a C² spline through these knots (`smooth_stretches`).
    """
    times: list[float] = []
    points: list[tuple[float, float]] = []
    lane_paths = {
        k: _lane_path(lanes, windows, k) for k, w in enumerate(windows) if lanes.segments[str(w[0])].kind == "lane"
    }
    for k, (segment_id, t_in, t_out) in enumerate(windows):
        if k in lane_paths:
            path = lane_paths[k]
            hold_back = HOLD_BACK_SHARE
        else:
            node = lanes.segments[str(segment_id)].polyline_m[0]
            pieces = [points[-1]] if points else []
            pieces.append((float(node[0]), float(node[1])))
            if k + 1 < len(windows):
                following = lane_paths.get(k + 1)
                if following is not None:
                    pieces.append((float(following[0, 0]), float(following[0, 1])))
                else:  # junction to junction: their shared boundary, on the way between the nodes
                    nx_, ny_ = _anchor(lanes, str(windows[k + 1][0]))
                    gap = math.hypot(nx_ - node[0], ny_ - node[1])
                    reach = min(lanes.segments[str(segment_id)].length_m / 2.0, gap / 2.0) / max(gap, 1e-9)
                    pieces.append((float(node[0] + (nx_ - node[0]) * reach), float(node[1] + (ny_ - node[1]) * reach)))
            path = np.array(pieces, dtype=np.float64)
            hold_back = -1.0  # wait on the node
        # where it waits: on the node (junction, dock) or HOLD_BACK_SHARE before a lane's exit
        node_s = math.dist(path[0], path[1]) if hold_back < 0 and points and len(path) > 1 else 0.0
        path = densify(path, step_m=KNOT_SPACING_M)  # knots close enough that the spline hugs the path
        steps = np.hypot(*np.diff(path, axis=0).T) if len(path) > 1 else np.zeros(0)
        cumulative = np.concatenate([[0.0], np.cumsum(steps)])
        total = float(cumulative[-1])
        s_hold = node_s if hold_back < 0 else max(total * (1.0 - hold_back), 0.0)
        available = (t_out - t_in) if math.isfinite(t_out) else math.inf
        pace = 1.0 / speed_mps if total <= 0 else min(1.0 / speed_mps, available / total)
        if not math.isfinite(t_out):
            s_hold = total  # the last window: go all the way and stay
        # to the waiting point at speed
        for s_m, xy in zip(cumulative, path, strict=True):
            if s_m < s_hold - 1e-9:
                times.append(t_in + s_m * pace)
                points.append((float(xy[0]), float(xy[1])))
        times.append(t_in + s_hold * pace)
        points.append(point_at_arc(path, s_hold, cumulative))
        if math.isfinite(t_out):
            leave_s = t_out - (total - s_hold) * pace  # wait, then reach the exit at t_out
            if leave_s > times[-1]:
                times.append(leave_s)
                points.append(points[-1])
            for s_m, xy in zip(cumulative, path, strict=True):
                if s_m > s_hold + 1e-9:
                    times.append(leave_s + (s_m - s_hold) * pace)
                    points.append((float(xy[0]), float(xy[1])))
    keep_t: list[float] = []
    keep_p: list[tuple[float, float]] = []
    for t, p in zip(times, points, strict=True):
        if keep_t and t <= keep_t[-1] + 1e-9:
            if math.dist(p, keep_p[-1]) < 1e-9:
                continue
            t = keep_t[-1] + 1e-6
        keep_t.append(float(t))
        keep_p.append(p)
    return smooth_stretches(np.array(keep_t), np.array(keep_p, dtype=np.float64).reshape(-1, 2))


SPLINE_SAMPLE_S = 0.2


MIN_KNOT_GAP_S = 0.05


def _spaced_knots(times_s: Points, points_m: Points) -> tuple[Points, Points]:
    """Knots at least MIN_KNOT_GAP_S apart (both ends kept): near-equal knot times make the
    tridiagonal system of eq 22 ill-conditioned and the curve overshoot."""
    keep = [0]
    for i in range(1, len(times_s)):
        if times_s[i] - times_s[keep[-1]] >= MIN_KNOT_GAP_S:
            keep.append(i)
        elif i == len(times_s) - 1:
            keep[-1] = i if len(keep) > 1 else keep[-1]
            if keep[-1] != i:
                keep.append(i)
    return times_s[keep], points_m[keep]


def smooth_stretches(times_s: Points, points_m: Points, *, sample_s: float = SPLINE_SAMPLE_S) -> tuple[Points, Points]:
    """The timed polyline as C² cubic splines (eq 22, `traffic.spline.solve_knot_velocities`),
    one per stretch of motion between two stops, clamped to zero velocity at both ends, through
    every knot at its time; sampled every `sample_s` (knots kept). Stops stay as they are."""
    from corridor.traffic.spline import _evaluate, solve_knot_velocities

    n = len(times_s)
    if n < 3:
        return times_s, points_m
    moving = np.hypot(*np.diff(points_m, axis=0).T) > 1e-9  # piece k: sample k → k+1
    out_t: list[Points] = []
    out_p: list[Points] = []
    k = 0
    while k < n - 1:
        if not moving[k]:
            out_t.append(times_s[k : k + 1])
            out_p.append(points_m[k : k + 1])
            k += 1
            continue
        end = k
        while end < n - 1 and moving[end]:
            end += 1  # stretch covers samples k..end
        knots_t, knots_p = _spaced_knots(times_s[k : end + 1], points_m[k : end + 1])
        if len(knots_t) >= 3:
            velocities = solve_knot_velocities(knots_p, knots_t)
            fine = np.arange(knots_t[0], knots_t[-1], sample_s)
            grid = np.unique(np.concatenate([fine, knots_t[:-1]]))
            position, _, _ = _evaluate(knots_p, knots_t, velocities, grid)
            out_t.append(grid)
            out_p.append(position)
        else:
            out_t.append(knots_t[:-1])
            out_p.append(knots_p[:-1])
        k = end
    out_t.append(times_s[-1:])
    out_p.append(points_m[-1:])
    return np.concatenate(out_t), np.vstack(out_p)


class Dispatcher:
    """Mission state of a fleet on one lane graph and one occupancy table (module docstring)."""

    def __init__(
        self,
        *,
        lanes: LaneGraph,
        table: OccupancyTable,
        docks: Sequence[str],
        agent_ids: Sequence[str],
        params: MissionParams,
    ) -> None:
        if len(docks) < 1:
            raise ValueError("missions need at least one dock")
        self.lanes = lanes
        self.table = table
        self.docks = list(docks)
        self.params = params
        self.agents = {agent_id: _Agent(agent_id) for agent_id in sorted(agent_ids)}
        self.rng = np.random.default_rng(params.seed)
        self.heuristics = HeuristicCache(lanes)
        self.history: list[Reservation] = []
        self.tracks: dict[str, list[tuple[Points, Points]]] = {a: [] for a in self.agents}
        self.replans = 0
        self.events: list[str] = []

    # -- bookkeeping ---------------------------------------------------------------------------
    @property
    def missions_completed(self) -> int:
        return sum(a.completed for a in self.agents.values())

    @property
    def finished(self) -> bool:
        return all(a.status in ("done", "lost", "stuck") for a in self.agents.values())

    @property
    def stuck(self) -> list[str]:
        """Agents that can reach no free dock any more (walled in by agents held forever)."""
        return sorted(a.agent_id for a in self.agents.values() if a.status == "stuck")

    def _reachable(self, agent: _Agent, start: str) -> set[str]:
        """Segments reachable from `start` avoiding those held forever (by lost, finished or stuck
        agents, and the zones in conflict with them); waiting agents' holds are temporary."""
        permanent = {a.agent_id for a in self.agents.values() if a.status in ("lost", "done", "stuck")}
        held = {
            str(r.segment_id)
            for r in self.table.reservations()
            if math.isinf(r.t_out_s) and r.agent_id != agent.agent_id and r.agent_id in permanent
        }
        blocked = held | {str(c) for segment in held for c in self.lanes.conflicting(segment)}
        if start in blocked:
            return {start}  # it stands in a zone that conflicts with a wreck: it cannot leave
        seen, frontier = {start}, [start]
        while frontier:
            current = frontier.pop()
            for nxt in self.lanes.successors(current):
                nxt = str(nxt)
                if nxt not in seen and nxt not in blocked:
                    seen.add(nxt)
                    frontier.append(nxt)
        return seen

    def _hold(self, agent: _Agent, segment: str, t_from_s: float) -> None:
        agent.plan_counter += 1
        plan_id = f"{agent.agent_id}.h{agent.plan_counter}"
        self.table.release_agent(agent.agent_id)
        try:
            self.table.reserve_plan(agent.agent_id, plan_id, [(segment, t_from_s, math.inf)])
        except ReservationConflict as conflict:
            self.events.append(f"{agent.agent_id}: cannot hold {segment}: {conflict}")
        agent.segment = segment
        agent.dispatch = None

    def _truncate_history(self, agent: _Agent, now_s: float) -> None:
        """Record the part of the agent's current plan that happened before now (windows and
        trajectory)."""
        if agent.dispatch is None:
            return
        d = agent.dispatch
        before = d.times_s < now_s
        if before.any():
            self.tracks.setdefault(agent.agent_id, []).append((d.times_s[before], d.points_m[before]))
        for segment, t_in, t_out in agent.dispatch.windows:
            if t_in < now_s:
                self.history.append(
                    Reservation(
                        segment_id=segment,
                        agent_id=agent.agent_id,
                        plan_id=agent.dispatch.plan_id,
                        t_in_s=t_in,
                        t_out_s=min(t_out, now_s),
                    )
                )

    def _free_docks(self, agent: _Agent) -> list[str]:
        taken = {a.goal for a in self.agents.values() if a is not agent and a.status in ("moving", "waiting")}
        taken |= {a.segment for a in self.agents.values() if a is not agent and a.status != "moving"}
        return [d for d in self.docks if d not in taken and d != agent.segment]

    def _plan(self, agent: _Agent, start: str, t_start_s: float, prefix: Sequence[Window] = ()) -> Dispatch | None:
        """Plan `agent` from `start` at `t_start_s` to its goal; on success its reservations are
        replaced by prefix + plan atomically, on failure the table is left as it was."""
        plan = plan_sipp(
            self.lanes,
            self.table,
            agent_id=agent.agent_id,
            start=start,
            goal=agent.goal,
            t_start_s=t_start_s,
            speed=self.params.speed_mps,
            heuristics=self.heuristics,
            max_expansions=200_000,
        )
        if plan is None:
            return None
        windows = tuple(prefix) + tuple(plan.windows)
        agent.plan_counter += 1
        plan_id = f"{agent.agent_id}.m{agent.completed}.p{agent.plan_counter}"
        previous = self.table.reservations(agent_id=agent.agent_id)
        self.table.release_agent(agent.agent_id)
        try:
            self.table.reserve_plan(agent.agent_id, plan_id, windows)
        except ReservationConflict:  # cannot happen with a correct search: put things back
            by_plan: dict[str, list[Window]] = {}
            for r in previous:
                by_plan.setdefault(r.plan_id, []).append((r.segment_id, r.t_in_s, r.t_out_s))
            for old_id, rows in by_plan.items():
                self.table.reserve_plan(agent.agent_id, old_id, rows)
            return None
        times, points = trajectory_of(self.lanes, windows, self.params.speed_mps)
        dispatch = Dispatch(
            agent_id=agent.agent_id,
            plan_id=plan_id,
            mission_index=agent.completed,
            goal=agent.goal,
            windows=windows,
            times_s=times,
            points_m=points,
        )
        agent.dispatch = dispatch
        agent.status = "moving"
        agent.matched_index = 0
        return dispatch

    def _next_mission(self, agent: _Agent, now_s: float) -> Dispatch | None:
        if agent.completed >= self.params.missions_per_agent:
            agent.status = "done"
            return None
        start = agent.segment
        reachable = self._reachable(agent, start)
        if agent.status != "waiting" or not agent.goal or agent.goal not in reachable:
            free = self._free_docks(agent)
            if not free:
                agent.status = "waiting"
                return None
            choices = [d for d in free if d in reachable]
            if not choices:
                agent.status = "stuck"
                self.events.append(f"{agent.agent_id}: no free dock is reachable from {start}; it stays there")
                self._hold(agent, start, now_s)
                return None
            agent.goal = choices[int(self.rng.integers(len(choices)))]
        dispatch = self._plan(agent, start, now_s + self.params.start_margin_s)
        if dispatch is None:
            agent.status = "waiting"
            if not self._holds_forever(agent, start):
                self._hold(agent, start, now_s)
            agent.failed_version = self.table.version
        return dispatch

    def _holds_forever(self, agent: _Agent, segment: str) -> bool:
        return any(
            str(r.segment_id) == segment and math.isinf(r.t_out_s)
            for r in self.table.reservations(agent_id=agent.agent_id)
        )

    # -- events ----------------------------------------------------------------------------------
    def start(self, positions: Mapping[str, tuple[float, float]], now_s: float) -> list[Dispatch]:
        """Hold every agent's nearest free segment, then hand out the first missions."""
        claimed: set[str] = set()
        for agent_id, agent in self.agents.items():
            x, y = positions[agent_id]
            order = sorted(
                (s for s, seg in self.lanes.segments.items() if seg.kind == "lane" and s not in claimed),
                key=lambda s: math.dist(self.lanes.midpoint(s), (x, y)),
            )
            agent.segment = order[0]
            claimed.add(order[0])
            self._hold(agent, order[0], now_s)
        return self.retry(now_s)

    def retry(self, now_s: float) -> list[Dispatch]:
        """Give waiting agents a mission if their way is free now."""
        sent = []
        for agent in self.agents.values():
            if agent.status == "waiting" and now_s >= agent.ready_s and agent.failed_version != self.table.version:
                if agent.dispatch is not None:  # a stop-before plan: it is on its way to the pivot
                    self._truncate_history(agent, now_s)
                dispatch = self._next_mission(agent, now_s)
                if dispatch is not None:
                    sent.append(dispatch)
        active = [a for a in self.agents.values() if a.status not in ("done", "lost", "stuck")]
        if (
            active
            and not sent
            and all(
                a.status == "waiting" and a.failed_version == self.table.version and now_s >= a.ready_s for a in active
            )
        ):
            # nobody moves and nothing can change: every one of them waits for another (deadlock)
            for agent in active:
                agent.status = "stuck"
                self.events.append(f"{agent.agent_id}: deadlocked with {len(active) - 1} other waiting agent(s)")
        return sent

    def on_arrived(self, agent_id: str, plan_id: str, now_s: float) -> list[Dispatch]:
        """The agent reports it finished `plan_id` (parked at its goal)."""
        agent = self.agents[agent_id]
        if agent.status != "moving" or agent.dispatch is None or agent.dispatch.plan_id != plan_id:
            return []
        agent.completed += 1
        agent.segment = agent.goal
        agent.status = "parked"
        self.events.append(f"{agent_id}: mission {agent.completed} complete at {agent.goal}")
        if agent.completed >= self.params.missions_per_agent:
            agent.status = "done"  # its last window holds the dock to ∞
            return []
        self._truncate_history(agent, now_s)
        dispatch = self._next_mission(agent, now_s)
        return [] if dispatch is None else [dispatch]

    def lateness_s(self, agent_id: str, position: tuple[float, float], now_s: float) -> float:
        agent = self.agents[agent_id]
        if agent.status != "moving" or agent.dispatch is None:
            return 0.0
        d = agent.dispatch
        match = match_on_plan(d.times_s, d.points_m, position, now_s, from_index=agent.matched_index)
        agent.matched_index = match.index
        return match.lateness_s

    def _current_segment(self, agent: _Agent, now_s: float) -> str:
        if agent.dispatch is None:
            return agent.segment
        scheduled_s = float(agent.dispatch.times_s[min(agent.matched_index, len(agent.dispatch.times_s) - 1)])
        for segment, t_in, t_out in agent.dispatch.windows:
            if t_in <= scheduled_s < t_out:
                return str(segment)
        return str(agent.dispatch.windows[-1][0])

    def _zone(self, segment: str) -> set[str]:
        """A segment and those it conflicts with: who holds one of them keeps the others clear."""
        return {segment, *(str(c) for c in self.lanes.conflicting(segment))}

    def _victims(self, segment: str, now_s: float, exclude: str) -> list[_Agent]:
        found = {
            r.agent_id
            for zone_segment in self._zone(segment)
            for r in self.table.reservations(zone_segment)
            if r.agent_id != exclude and r.t_out_s > now_s
        }
        return [self.agents[a] for a in sorted(found) if self.agents[a].status in ("moving", "waiting")]

    def _cut(self, victim: _Agent, segment: str, now_s: float) -> tuple[list[Window], Window] | None:
        """Cut the victim's plan before its first window after now on `segment` or a segment in
        conflict with it: it keeps the prefix and its window on the segment before (the pivot),
        reserved as they were. Returns (prefix, pivot window), or None when it cannot be cut."""
        if victim.dispatch is None:
            return None
        windows = list(victim.dispatch.windows)
        zone = self._zone(segment)
        k = next((i for i, (s, _, t_out) in enumerate(windows) if str(s) in zone and t_out > now_s), None)
        if k is None or k == 0:
            return None
        prefix, pivot = windows[: k - 1], windows[k - 1]
        self._truncate_history(victim, now_s)
        self.table.release_agent(victim.agent_id)
        victim.plan_counter += 1
        self.table.reserve_plan(victim.agent_id, f"{victim.agent_id}.c{victim.plan_counter}", (*prefix, pivot))
        victim.dispatch = None
        victim.status = "waiting"
        victim.segment = str(pivot[0])
        return prefix, pivot

    def _stop_at_pivot(self, victim: _Agent, prefix: list[Window], pivot: Window) -> Dispatch:
        """The victim keeps its prefix and stays on the pivot until further notice."""
        segment, t_in, _ = pivot
        self.table.release_agent(victim.agent_id)
        hold: tuple[Window, ...] = (*prefix, (segment, t_in, math.inf))
        victim.plan_counter += 1
        plan_id = f"{victim.agent_id}.w{victim.plan_counter}"
        self.table.reserve_plan(victim.agent_id, plan_id, hold)
        times, points = trajectory_of(self.lanes, hold, self.params.speed_mps)
        victim.dispatch = Dispatch(
            agent_id=victim.agent_id, plan_id=plan_id, mission_index=victim.completed, goal=victim.goal,
            windows=hold, times_s=times, points_m=points,
        )  # fmt: skip
        victim.status = "waiting"
        victim.matched_index = 0
        victim.ready_s = t_in + self.lanes.traversal_time_s(segment, self.params.speed_mps)
        return victim.dispatch

    def _blocked(self, blocker: _Agent, segment: str, now_s: float) -> list[Dispatch]:
        """`blocker` now physically holds `segment` (to ∞ for now). Every agent due to enter it is
        cut before it and re-planned from there; one that cannot be re-planned stops on its pivot,
        which in turn makes the agents due on the pivot victims (bounded cascade)."""
        cuts: dict[str, tuple[list[Window], Window]] = {}
        queue: list[_Agent] = []

        def cut_all(on: str, exclude: str) -> None:
            for victim in self._victims(on, now_s, exclude):
                if victim.agent_id in cuts or victim is blocker:
                    continue
                cut = self._cut(victim, on, now_s)
                if cut is not None:
                    cuts[victim.agent_id] = cut
                    queue.append(victim)

        cut_all(segment, blocker.agent_id)
        self._hold(blocker, segment, now_s)
        sent: list[Dispatch] = []
        rounds = 0
        while queue and rounds < 4 * len(self.agents):
            rounds += 1
            victim = queue.pop(0)
            prefix, pivot = cuts[victim.agent_id]
            dispatch = self._plan(victim, str(pivot[0]), pivot[1], prefix)
            if dispatch is None:  # its cut plan (prefix + pivot window) is still reserved
                cut_all(str(pivot[0]), victim.agent_id)
                try:
                    dispatch = self._stop_at_pivot(victim, prefix, pivot)
                except ReservationConflict as conflict:  # someone starts on the pivot: cannot stop there
                    self.events.append(f"{victim.agent_id}: cannot stop on {pivot[0]}: {conflict}")
                    continue
            self.replans += 1
            sent.append(dispatch)
        return sent

    def on_late(self, agent_id: str, position: tuple[float, float], now_s: float) -> list[Dispatch]:
        """Re-plan a late agent and the agents its presence now blocks (module docstring)."""
        agent = self.agents[agent_id]
        if agent.status != "moving" or agent.dispatch is None:
            return []
        segment = self._current_segment(agent, now_s)
        self.events.append(f"{agent_id}: late on {segment}, re-planning")
        self._truncate_history(agent, now_s)
        sent = self._blocked(agent, segment, now_s)
        dispatch = self._plan(agent, segment, now_s + self.params.start_margin_s)
        self.replans += 1
        if dispatch is None:  # it keeps holding its segment (see _blocked) and is retried
            agent.status = "waiting"
            agent.ready_s = now_s
            agent.failed_version = self.table.version
            return sent
        # start from where the agent really is, not from the segment's entry
        if len(dispatch.times_s) > 1:
            dispatch = Dispatch(
                agent_id=dispatch.agent_id, plan_id=dispatch.plan_id, mission_index=dispatch.mission_index,
                goal=dispatch.goal, windows=dispatch.windows,
                times_s=np.concatenate([[now_s], dispatch.times_s[1:]]),
                points_m=np.vstack([np.array([position]), dispatch.points_m[1:]]),
            )  # fmt: skip
            agent.dispatch = dispatch
        return [dispatch, *sent]

    def on_lost(self, agent_id: str, now_s: float) -> list[Dispatch]:
        """A lost agent is an obstacle on its current segment forever; re-plan around it."""
        agent = self.agents[agent_id]
        if agent.status == "lost":
            return []
        segment = self._current_segment(agent, now_s)
        self._truncate_history(agent, now_s)
        self.events.append(f"{agent_id}: lost on {segment}; held as an obstacle")
        sent = self._blocked(agent, segment, now_s)
        agent.status = "lost"
        return sent

    def executed_tracks(self, now_s: float) -> dict[str, tuple[Points, Points]]:
        """Every agent's planned motion as executed so far: (t_s, xy_m), times increasing."""
        found: dict[str, tuple[Points, Points]] = {}
        for agent_id, agent in self.agents.items():
            parts = list(self.tracks.get(agent_id, []))
            if agent.dispatch is not None:
                d = agent.dispatch
                parts.append((d.times_s[d.times_s < now_s], d.points_m[d.times_s < now_s]))
            times_kept: list[Points] = []
            points_kept: list[Points] = []
            last = -math.inf
            for t, p in parts:  # a re-planned plan repeats its kept prefix: take only what is new
                new = t > last
                if new.any():
                    times_kept.append(t[new])
                    points_kept.append(p[new])
                    last = float(t[new][-1])
            if times_kept:
                found[agent_id] = (np.concatenate(times_kept), np.vstack(points_kept))
        return found

    def executed_windows(self, now_s: float) -> list[Reservation]:
        """Every window held so far: the history plus the current plans up to now."""
        rows = list(self.history)
        for agent in self.agents.values():
            if agent.dispatch is not None:
                for segment, t_in, t_out in agent.dispatch.windows:
                    if t_in < now_s:
                        rows.append(
                            Reservation(
                                segment_id=segment, agent_id=agent.agent_id, plan_id=agent.dispatch.plan_id,
                                t_in_s=t_in, t_out_s=min(t_out, now_s),
                            )
                        )  # fmt: skip
        return rows

    # -- persistence -----------------------------------------------------------------------------
    def export(self) -> dict[str, Any]:
        def dispatch_doc(d: Dispatch | None) -> dict[str, Any] | None:
            if d is None:
                return None
            return {
                "plan_id": d.plan_id, "mission_index": d.mission_index, "goal": d.goal,
                "windows": [[s, a, None if math.isinf(b) else b] for s, a, b in d.windows],
                "times_s": d.times_s.tolist(), "points_m": d.points_m.tolist(),
            }  # fmt: skip

        return {
            "agents": {
                a.agent_id: {
                    "status": a.status, "segment": a.segment, "completed": a.completed, "goal": a.goal,
                    "plan_counter": a.plan_counter, "dispatch": dispatch_doc(a.dispatch),
                }
                for a in self.agents.values()
            },
            "history": [[r.segment_id, r.agent_id, r.plan_id, r.t_in_s, r.t_out_s] for r in self.history],
            "tracks": {a: [[t.tolist(), p.tolist()] for t, p in parts] for a, parts in self.tracks.items()},
            "replans": self.replans,
            "rng": self.rng.bit_generator.state,
        }  # fmt: skip

    def restore(self, document: Mapping[str, Any]) -> None:
        """Load the state written by `export` (the table is restored separately)."""
        for agent_id, doc in document["agents"].items():
            agent = self.agents.setdefault(agent_id, _Agent(agent_id))
            agent.status, agent.segment, agent.completed = doc["status"], doc["segment"], int(doc["completed"])
            agent.goal, agent.plan_counter = doc["goal"], int(doc["plan_counter"])
            d = doc["dispatch"]
            agent.dispatch = (
                None
                if d is None
                else Dispatch(
                    agent_id=agent_id, plan_id=d["plan_id"], mission_index=int(d["mission_index"]), goal=d["goal"],
                    windows=tuple((s, float(a), math.inf if b is None else float(b)) for s, a, b in d["windows"]),
                    times_s=np.array(d["times_s"], dtype=np.float64),
                    points_m=np.array(d["points_m"], dtype=np.float64).reshape(-1, 2),
                )
            )  # fmt: skip
        self.history = [
            Reservation(segment_id=s, agent_id=a, plan_id=p, t_in_s=float(t0), t_out_s=float(t1))
            for s, a, p, t0, t1 in document["history"]
        ]
        self.tracks = {
            a: [(np.array(t, dtype=np.float64), np.array(p, dtype=np.float64).reshape(-1, 2)) for t, p in parts]
            for a, parts in document.get("tracks", {}).items()
        }
        self.replans = int(document["replans"])
        self.rng.bit_generator.state = document["rng"]
