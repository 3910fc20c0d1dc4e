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
corridors shortens the waits of those who come later.

Grouping: a single segment's share is noisy (an agent crosses it in a second); a lane (one
direction of a corridor, `by="lane"`) measures the traffic an agent would follow or queue behind,
a corridor (`by="corridor"`, both directions, as `traffic.lanes.corridor_densities` does for the
roadmap edges) the paper's per-edge TrD. Segments outside lanes (junctions, dock gates and bays)
and grid cells are groups of their own unless the caller groups them.

Pure: no I/O; reads the table through `OccupancyTable.reservations`, O(reservations) per call.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Literal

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
) -> dict[SegmentId, float]:
    """`extra_s(s) = weight · TrD(group of s) · τ(s)` for `plan_sipp(extra_cost_s=...)`, only the
    segments with a penalty > 0. A segment in no group (or every segment, with `groups=None`) is
    its own group; a segment in several groups takes the densest one.

    Error handling: ValueError for a weight < 0 or not finite, a speed ≤ 0, a bad window."""
    if not (math.isfinite(weight) and weight >= 0.0):
        raise ValueError(f"TrD weight must be a finite number >= 0, got {weight}")
    if not (math.isfinite(speed) and speed > 0.0):
        raise ValueError(f"speed must be positive, got {speed}")
    busy = busy_time_s(table, t0_s=t0_s, horizon_s=horizon_s, ignore_agent=ignore_agent)
    if weight == 0.0 or not busy:
        return {}
    density: dict[SegmentId, float] = {}
    for ids in (groups or {}).values():
        if not ids:
            continue
        rho = min(1.0, sum(busy.get(s, 0.0) for s in ids) / (len(ids) * horizon_s))
        if rho > 0.0:
            for s in ids:
                density[s] = max(density.get(s, 0.0), rho)
    grouped = {s for ids in (groups or {}).values() for s in ids}
    for s, seconds in busy.items():
        if s not in grouped:
            density[s] = min(1.0, seconds / horizon_s)
    return {s: weight * rho * graph.traversal_time_s(s, speed) for s, rho in density.items() if rho > 0.0}
