"""Traffic density TrD (paper eq 19) from the occupancy table, as per-segment search penalties.

Eq (19) weights a roadmap edge by its length and by its traffic density,

    W_S(i) = w_l · S(i) L + ... + w_n · S(i) TrD,

so that, among routes of similar length, the planner prefers the one fewer agents use. Here TrD of
a group of segments (one lane, or every lane of one corridor) is the share of its segment-time
that other agents hold in the table over a horizon from now,

    TrD(G) = Σ_{s ∈ G} Σ_{r on s, r.agent ≠ me} |[r.t_in, r.t_out) ∩ [t0, t0 + H)|  /  (|G| · H),

in [0, 1] (a parked agent holds its segment to ∞, so it counts until t0 + H). The length term is
the traversal time the SIPP search already minimises, so the density term becomes a penalty in
seconds for entering segment s of group G:

    extra_s(s) = w · TrD(G) · τ(s)        (τ: traversal time of s at the agent's speed),

i.e. with weight w a corridor at density ρ looks (1 + w·ρ) times as long as it is. The penalty is
what `traffic.planner.plan_sipp(..., extra_cost_s=...)` adds to its search cost (never to the
plan's timing). The reservations already in the table are avoided by SIPP itself, by waiting or
going round; TrD adds the congestion SIPP does not see: agents planned later follow the same
short route and queue behind each other (in prioritised or one-by-one planning the first come
take the short corridor and everybody after them waits), so spreading routes over parallel
corridors can shorten the waits of those who come later. Measured with the real dispatcher and
perfect agents (`traffic.fleet_run.run_fleet`, built-in warehouse map, 24 agents × 10 missions
and 40 × 8, weight 0.5-4, horizon 30-120 s): missions per hour stayed within the seed-to-seed
spread (about ±5 %), since the dispatcher plans every agent against the whole table and waiting
was only 10-20 % of a trip; the search took 2-3 times as long (labels, penalty look-ups).

Grouping: a single segment's share is noisy (an agent crosses it in a second); a lane (one
direction of a corridor, `by="lane"`) measures the traffic an agent would follow or queue behind,
a corridor (`by="corridor"`, both directions, as `traffic.lanes.corridor_densities` does for the
roadmap edges) the paper's per-edge TrD. Segments outside lanes (junctions, dock gates and bays)
and grid cells are groups of their own unless the caller groups them.

Cost: `busy_time_s` (and `trd_penalties` without a tracker) reads every reservation, about 2-3 µs
each (measured: 68-90 ms for 30,000 reservations). A planner that asks before every plan keeps a
`DensityTracker`: it follows the table's change log (`OccupancyTable.changes_since`) and re-reads
the table only when its window moves on by `quantum_s`, so a call costs O(changes since the last
one + the planning agent's own reservations, which are subtracted). `trd_penalties` returns a
lazy mapping (`TrdPenalties`): a penalty is computed when the search looks its segment up
(measured, 30,000 reservations: 0.85 ms to build after one re-plan, 0.75 µs per lookup).

Pure: no I/O; reads the table through `OccupancyTable.reservations` and `changes_since`.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable, Iterator, Mapping, Sequence
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Literal

from corridor.traffic.occupancy import OccupancyTable, SegmentId

if TYPE_CHECKING:
    from corridor.traffic.lanes import LaneGraph
    from corridor.traffic.planner import SegmentGraph

Grouping = Literal["lane", "corridor"]


def _check_window(t0_s: float, horizon_s: float) -> None:
    if not math.isfinite(t0_s):
        raise ValueError(f"density window start must be finite, got {t0_s}")
    if not (math.isfinite(horizon_s) and horizon_s > 0.0):
        raise ValueError(f"density horizon must be a finite number > 0, got {horizon_s}")


def busy_time_s(
    table: OccupancyTable, *, t0_s: float, horizon_s: float, ignore_agent: str | None = None
) -> dict[SegmentId, float]:
    """Seconds of [t0, t0 + horizon) that other agents than `ignore_agent` hold each segment
    (segments nobody holds in the window are missing). Error handling: ValueError for a
    non-finite t0 or a horizon that is not > 0."""
    _check_window(t0_s, horizon_s)
    t1_s = t0_s + horizon_s
    busy: dict[SegmentId, float] = {}
    for r in table.reservations():
        if r.agent_id == ignore_agent or r.t_in_s >= t1_s or r.t_out_s <= t0_s:
            continue
        busy[r.segment_id] = busy.get(r.segment_id, 0.0) + min(r.t_out_s, t1_s) - max(r.t_in_s, t0_s)
    return busy


def _overlap(t_in_s: float, t_out_s: float, t0_s: float, t1_s: float) -> float:
    return max(0.0, min(t_out_s, t1_s) - max(t_in_s, t0_s))


class DensityTracker:
    """`busy_time_s` of one table over a window [t0, t0 + horizon) whose start moves in steps of
    `quantum_s` (t0 is rounded down to a multiple of it), kept up to date from the table's change
    log. It re-reads the whole table when the window moves, when the log no longer reaches back to
    what it saw (`trim_log`, a re-imported table) and on `reset`."""

    def __init__(self, table: OccupancyTable, *, horizon_s: float, quantum_s: float = 1.0) -> None:
        _check_window(0.0, horizon_s)
        if not (math.isfinite(quantum_s) and 0.0 < quantum_s <= horizon_s):
            raise ValueError(f"density quantum must be in (0, horizon], got {quantum_s}")
        self.table = table
        self.horizon_s = horizon_s
        self.quantum_s = quantum_s
        self.rescans = 0  # full reads of the table so far (for tests and benchmarks)
        self._t0_s: float | None = None
        self._version = -1
        self._busy: dict[SegmentId, float] = {}

    def window_start(self, t_s: float) -> float:
        """The start of the window used for a query at t_s."""
        return math.floor(t_s / self.quantum_s) * self.quantum_s

    def reset(self, table: OccupancyTable | None = None) -> None:
        """Forget everything (and follow `table` from now on, when given)."""
        if table is not None:
            self.table = table
        self._t0_s = None

    def busy(self, t_s: float, *, ignore_agent: str | None = None) -> dict[SegmentId, float]:
        """Seconds each segment is held by agents other than `ignore_agent` in the window of t_s
        (`window_start(t_s)` to that + horizon); segments held for no time are missing (a copy:
        O(segments with traffic); `trd_penalties` uses `parts` instead)."""
        everyone, own = self.parts(t_s, ignore_agent=ignore_agent)
        out: dict[SegmentId, float] = {}
        for segment_id, seconds in everyone.items():
            left = seconds - own.get(segment_id, 0.0)
            if left > 1e-9:
                out[segment_id] = left
        return out

    def parts(
        self, t_s: float, *, ignore_agent: str | None = None
    ) -> tuple[Mapping[SegmentId, float], dict[SegmentId, float]]:
        """(busy time of every agent, read-only and valid until the next call; the part of it that
        is `ignore_agent`'s own): O(changes since the last call + the agent's reservations)."""
        if not math.isfinite(t_s):
            raise ValueError(f"density window start must be finite, got {t_s}")
        t0 = self.window_start(t_s)
        self._refresh(t0)
        own: dict[SegmentId, float] = {}
        if ignore_agent is not None:
            t1 = t0 + self.horizon_s
            for r in self.table.reservations(agent_id=ignore_agent):
                held = _overlap(r.t_in_s, r.t_out_s, t0, t1)
                if held > 0.0:
                    own[r.segment_id] = own.get(r.segment_id, 0.0) + held
        return MappingProxyType(self._busy), own

    def _refresh(self, t0: float) -> None:
        table = self.table
        if self._t0_s == t0 and self._version == table.version:
            return
        changes = None
        if self._t0_s == t0 and self._version <= table.version:
            try:
                changes = table.changes_since(self._version)
            except ValueError:
                changes = None
            if changes and changes[0].version != self._version + 1:
                changes = None  # a gap: the log does not reach back far enough
        if changes is None:
            self._busy = busy_time_s(table, t0_s=t0, horizon_s=self.horizon_s)
            self.rescans += 1
        else:
            t1 = t0 + self.horizon_s
            busy = self._busy
            for change in changes:
                sign = 1.0 if change.kind == "reserve" else -1.0
                for r in change.reservations:
                    held = _overlap(r.t_in_s, r.t_out_s, t0, t1)
                    if held > 0.0:
                        value = busy.get(r.segment_id, 0.0) + sign * held
                        if value > 1e-9:
                            busy[r.segment_id] = value
                        else:
                            busy.pop(r.segment_id, None)
        self._t0_s = t0
        self._version = table.version


def segment_densities(
    table: OccupancyTable,
    segment_ids: Iterable[SegmentId],
    *,
    t0_s: float,
    horizon_s: float,
    ignore_agent: str | None = None,
) -> dict[SegmentId, float]:
    """TrD of every segment on its own over [t0, t0 + horizon), in [0, 1]."""
    busy = busy_time_s(table, t0_s=t0_s, horizon_s=horizon_s, ignore_agent=ignore_agent)
    return {s: min(1.0, busy.get(s, 0.0) / horizon_s) for s in segment_ids}


def group_densities(
    table: OccupancyTable,
    groups: Mapping[Hashable, Sequence[SegmentId]],
    *,
    t0_s: float,
    horizon_s: float,
    ignore_agent: str | None = None,
) -> dict[Hashable, float]:
    """TrD of every group (reserved segment-time / (segments × horizon)), in [0, 1]; an empty
    group has density 0. With `ignore_agent=None` a group's value equals `table.density(group,
    t0, t0 + horizon)`."""
    busy = busy_time_s(table, t0_s=t0_s, horizon_s=horizon_s, ignore_agent=ignore_agent)
    out: dict[Hashable, float] = {}
    for key, ids in groups.items():
        out[key] = min(1.0, sum(busy.get(s, 0.0) for s in ids) / (len(ids) * horizon_s)) if ids else 0.0
    return out


def lane_groups(lanes: LaneGraph, *, by: Grouping = "lane") -> dict[Hashable, tuple[SegmentId, ...]]:
    """The segments of each lane (key: lane id) or of each corridor (key: roadmap edge (u, v), all
    its lanes, as `traffic.lanes.corridor_densities`). Segments in no lane are not listed."""
    if by == "lane":
        return {lane_id: tuple(lane.segment_ids) for lane_id, lane in lanes.lanes.items()}
    if by == "corridor":
        return {
            edge: tuple(s for lane_id in lane_ids for s in lanes.lanes[lane_id].segment_ids)
            for edge, lane_ids in lanes.edge_lanes.items()
        }
    raise ValueError(f"grouping {by!r}: use 'lane' or 'corridor'")


class TrdPenalties(Mapping[SegmentId, float]):
    """`weight · TrD(group of s) · τ(s)` for every segment s with traffic, computed when looked up
    (what `trd_penalties` returns; `plan_sipp` only calls `.get` for the segments it reaches).
    Built from busy times minus the planning agent's own; valid until the table changes."""

    def __init__(
        self,
        graph: SegmentGraph,
        busy: Mapping[SegmentId, float],
        own: Mapping[SegmentId, float],
        *,
        horizon_s: float,
        speed: float,
        weight: float,
        groups: Mapping[Hashable, Sequence[SegmentId]] | None,
    ) -> None:
        self._graph = graph
        self._busy = busy
        self._own = own
        self._horizon_s = horizon_s
        self._speed = speed
        self._weight = weight
        # Grouped segments take their (densest) group's density, computed here for the groups
        # with traffic only; the others are groups of their own, computed on lookup.
        self._group_density: dict[SegmentId, float] = {}
        self._grouped: set[SegmentId] = set()
        if groups and weight > 0.0:
            member_of: dict[SegmentId, list[Hashable]] = {}
            for key, ids in groups.items():
                for segment_id in ids:
                    member_of.setdefault(segment_id, []).append(key)
            self._grouped = set(member_of)
            touched = {key for segment_id in busy for key in member_of.get(segment_id, ())}
            for key in touched:
                ids = groups[key]
                seconds = sum(busy.get(x, 0.0) - own.get(x, 0.0) for x in ids)
                rho = min(1.0, seconds / (len(ids) * horizon_s))
                if rho > 1e-12:
                    for segment_id in ids:
                        self._group_density[segment_id] = max(self._group_density.get(segment_id, 0.0), rho)

    def density(self, segment_id: SegmentId) -> float:
        """TrD used for the segment, in [0, 1]."""
        if self._weight == 0.0:
            return 0.0
        if segment_id in self._grouped:
            return self._group_density.get(segment_id, 0.0)
        seconds = self._busy.get(segment_id, 0.0) - self._own.get(segment_id, 0.0)
        return min(1.0, seconds / self._horizon_s) if seconds > 1e-9 else 0.0

    def __getitem__(self, segment_id: SegmentId) -> float:
        value = self.get(segment_id)
        if value is None:
            raise KeyError(segment_id)
        return float(value)

    def get(self, segment_id: SegmentId, default: Any = None) -> Any:  # the search's hot path
        if segment_id in self._grouped:
            rho = self._group_density.get(segment_id, 0.0)
        else:
            seconds = self._busy.get(segment_id, 0.0) - self._own.get(segment_id, 0.0)
            rho = min(1.0, seconds / self._horizon_s) if seconds > 1e-9 else 0.0
        if rho <= 0.0 or self._weight == 0.0:
            return default
        return self._weight * rho * self._graph.traversal_time_s(segment_id, self._speed)

    def __iter__(self) -> Iterator[SegmentId]:
        seen: set[SegmentId] = set()
        for segment_id in (*self._group_density, *self._busy):
            if segment_id not in seen and self.density(segment_id) > 0.0:
                seen.add(segment_id)
                yield segment_id

    def __len__(self) -> int:
        return sum(1 for _ in self)


def trd_penalties(
    graph: SegmentGraph,
    table: OccupancyTable,
    *,
    t0_s: float,
    horizon_s: float,
    speed: float,
    weight: float,
    groups: Mapping[Hashable, Sequence[SegmentId]] | None = None,
    ignore_agent: str | None = None,
    tracker: DensityTracker | None = None,
) -> TrdPenalties:
    """`extra_s(s) = weight · TrD(group of s) · τ(s)` for `plan_sipp(extra_cost_s=...)`: a lazy
    mapping of the segments with a penalty > 0. A segment in no group (or every segment, with
    `groups=None`) is its own group; a segment in several groups takes the densest one. With a
    `tracker` (of this table and horizon) the busy times come from it, over its window for t0
    (`tracker.window_start(t0_s)`), at O(changes) instead of O(reservations).

    Error handling: ValueError for a weight < 0 or not finite, a speed ≤ 0, a bad window, a
    tracker of another table or horizon."""
    if not (math.isfinite(weight) and weight >= 0.0):
        raise ValueError(f"TrD weight must be a finite number >= 0, got {weight}")
    if not (math.isfinite(speed) and speed > 0.0):
        raise ValueError(f"speed must be positive, got {speed}")
    busy: Mapping[SegmentId, float]
    own: Mapping[SegmentId, float]
    if tracker is None:
        busy, own = busy_time_s(table, t0_s=t0_s, horizon_s=horizon_s, ignore_agent=ignore_agent), {}
    else:
        if tracker.table is not table or tracker.horizon_s != horizon_s:
            raise ValueError("the density tracker follows another table or horizon")
        busy, own = tracker.parts(t0_s, ignore_agent=ignore_agent)
    return TrdPenalties(graph, busy, own, horizon_s=horizon_s, speed=speed, weight=weight, groups=groups)
