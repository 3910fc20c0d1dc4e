"""The space-time segment occupancy table (paper §3.3, DESIGN §3.7).

Every lane segment (or junction zone, or grid cell) has a list of reservations sorted by entry
time: agent `agent_id`, as part of plan `plan_id`, holds the segment during the half-open window
[t_in_s, t_out_s); a parked agent's window ends at t = ∞. Segments are exclusive: two windows of
different agents on one segment conflict when they come closer than the headway margin h,

    [a, b) and [c, d) conflict  ⇔  a < d + h  and  c < b + h,

so with h = 0 an agent may enter in the instant the previous one leaves. The free intervals of a
segment are the gaps between its reservations, each shrunk by h on both sides.

Reading and writing are separate (the rmf_traffic schedule idea): readers call `free_intervals`,
`reservations`, `density`; writers call `reserve_plan` (atomic: all windows of a plan or none),
`release_agent`, `release_plan`, `expire`. Every write bumps `version` and appends a `Change` to
the log, so a mirror that applied version v can follow with `changes_since(v)` and `apply`;
`trim_log` bounds the log (older mirrors then re-import a snapshot).
The traffic density TrD of eq (19) is `density`: the share of segment-time in a window that is
reserved.

Error handling: `reserve_plan` raises `ReservationConflict` naming the segment and the agent in
the way; bad windows (t_out ≤ t_in, NaN) raise `ValueError`; a mirror asking for history that was
not kept (after `import_`) gets `ValueError` and must re-import a snapshot.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

SegmentId = int | str
Window = tuple[SegmentId, float, float]

EXPORT_SCHEMA = 1


@dataclass(frozen=True, slots=True, kw_only=True)
class Reservation:
    """`agent_id` holds `segment_id` during [t_in_s, t_out_s) as part of `plan_id`."""

    segment_id: SegmentId
    agent_id: str
    plan_id: str
    t_in_s: float
    t_out_s: float  # math.inf: parked


@dataclass(frozen=True, slots=True, kw_only=True)
class Change:
    """One versioned patch of the table: reservations added or removed."""

    version: int
    kind: Literal["reserve", "release"]
    reservations: tuple[Reservation, ...]


class ReservationConflict(Exception):
    """A window of a plan overlaps another agent's reservation (nothing was reserved)."""

    def __init__(self, window: Reservation, other: Reservation) -> None:
        self.window = window
        self.other = other
        super().__init__(
            f"segment {window.segment_id!r}: agent {window.agent_id!r} wants "
            f"[{window.t_in_s:g}, {window.t_out_s:g}) but agent {other.agent_id!r} holds "
            f"[{other.t_in_s:g}, {other.t_out_s:g}) (plan {other.plan_id!r})"
        )


class OccupancyTable:
    """Per-segment sorted reservations with a headway margin and a versioned change log."""

    def __init__(self, *, headway_s: float = 0.0) -> None:
        if not (math.isfinite(headway_s) and headway_s >= 0.0):
            raise ValueError(f"headway must be a finite number >= 0, got {headway_s}")
        self.headway_s = headway_s
        self.version = 0
        self._first_version = 0  # changes_since(v) needs v >= this
        self._log: list[Change] = []
        self._segments: dict[SegmentId, list[Reservation]] = {}
        self._starts: dict[SegmentId, list[float]] = {}  # t_in_s of _segments[...], for bisect
        self._plans: dict[str, list[Reservation]] = {}
        self._agent_plans: dict[str, dict[str, None]] = {}  # ordered set of plan ids
        self._forever: dict[Reservation, None] = {}  # the windows open to ∞ (parked, held, wrecks)
        self._rows: dict[str, list[list[Any]]] = {}  # plan → its rows in `export` (made once per change)

    # ---- reading --------------------------------------------------------------------------
    def reservations(self, segment_id: SegmentId | None = None, agent_id: str | None = None) -> list[Reservation]:
        """Reservations on a segment (sorted by t_in_s), of an agent, both, or all."""
        if segment_id is not None:
            found = list(self._segments.get(segment_id, ()))
            return [r for r in found if agent_id is None or r.agent_id == agent_id]
        if agent_id is not None:
            return [r for plan in self._agent_plans.get(agent_id, {}) for r in self._plans[plan]]
        return [r for plan in self._plans.values() for r in plan]

    def held_forever(self) -> list[Reservation]:
        """The reservations open to ∞ (a parked, waiting or lost agent's segment), without a scan
        of the whole table (the dispatcher asks before every plan: measured with 300 agents, 8 %
        of the host's core thread went into finding them among all windows)."""
        return list(self._forever)

    def segment_ids(self) -> list[SegmentId]:
        return list(self._segments)

    def plan_ids(self, agent_id: str | None = None) -> list[str]:
        if agent_id is None:
            return list(self._plans)
        return list(self._agent_plans.get(agent_id, {}))

    def free_intervals(
        self, segment_id: SegmentId, *, t_from_s: float = 0.0, ignore_agent: str | None = None
    ) -> list[tuple[float, float]]:
        """Maximal intervals [lo, hi) from `t_from_s` on in which a new window fits (headway
        already applied); the last one ends at ∞ unless an agent is parked there."""
        h = self.headway_s
        intervals: list[tuple[float, float]] = []
        lo = t_from_s
        for r in self._segments.get(segment_id, ()):
            if r.agent_id == ignore_agent:
                continue
            hi = r.t_in_s - h
            if hi > lo:
                intervals.append((lo, hi))
            lo = max(lo, r.t_out_s + h)
            if lo == math.inf:
                return intervals
        intervals.append((lo, math.inf))
        return intervals

    def conflict_of(self, window: Reservation) -> Reservation | None:
        """The reservation that `window` would conflict with, if any: another agent's within the
        headway, or one of the same agent's own that overlaps it."""
        rows = self._segments.get(window.segment_id)
        if not rows:
            return None
        h = self.headway_s
        # Windows on a segment are pairwise disjoint, so sorted by t_in they are sorted by t_out
        # too: scan back from the last one that starts early enough until one ends too early.
        index = bisect.bisect_left(self._starts[window.segment_id], window.t_out_s + h)
        for k in range(index - 1, -1, -1):
            r = rows[k]
            margin = 0.0 if r.agent_id == window.agent_id else h
            if r.t_out_s + h <= window.t_in_s:
                return None
            if r.t_out_s + margin > window.t_in_s and r.t_in_s < window.t_out_s + margin:
                return r
        return None

    def density(self, segment_ids: Iterable[SegmentId], t0_s: float, t1_s: float) -> float:
        """Traffic density TrD of eq (19): reserved segment-time / (segments × (t1 - t0)), in [0, 1]."""
        if not t1_s > t0_s:
            raise ValueError(f"density needs t1 > t0, got [{t0_s}, {t1_s}]")
        ids = list(segment_ids)
        if not ids:
            return 0.0
        busy = 0.0
        for segment_id in ids:
            for r in self._segments.get(segment_id, ()):
                if r.t_in_s >= t1_s:
                    break
                busy += max(0.0, min(r.t_out_s, t1_s) - max(r.t_in_s, t0_s))
        return min(1.0, busy / (len(ids) * (t1_s - t0_s)))

    def changes_since(self, version: int) -> list[Change]:
        """The patches after `version`, oldest first (empty when up to date)."""
        if version < self._first_version:
            raise ValueError(
                f"history before version {self._first_version} is not kept (asked from {version}); re-import a snapshot"
            )
        index = bisect.bisect_right([c.version for c in self._log], version)
        return self._log[index:]

    def trim_log(self, up_to_version: int) -> None:
        """Forgets the patches up to `up_to_version` (mirrors older than that must re-import)."""
        keep = min(up_to_version, self.version)
        self._log = [c for c in self._log if c.version > keep]
        self._first_version = max(self._first_version, keep)

    # ---- writing --------------------------------------------------------------------------
    def reserve_plan(self, agent_id: str, plan_id: str, windows: Sequence[Window]) -> int:
        """Reserves every window of the plan, or none: raises ReservationConflict (naming the
        segment and the other agent) if any window conflicts with another agent's reservation or
        overlaps one of the same agent's windows (re-planning: release the old plan first). Windows
        on one segment are thus always pairwise disjoint. Returns the new version."""
        if plan_id in self._plans:
            raise ValueError(f"plan {plan_id!r} is already reserved; release it first")
        new = [_reservation(s, agent_id, plan_id, float(a), float(b)) for s, a, b in windows]
        for r in new:
            if not (r.t_out_s > r.t_in_s) or math.isnan(r.t_in_s):
                raise ValueError(f"segment {r.segment_id!r}: window [{r.t_in_s}, {r.t_out_s}) is empty or invalid")
        by_segment: dict[SegmentId, list[Reservation]] = {}
        segments, all_starts, h, bisect_left = self._segments, self._starts, self.headway_s, bisect.bisect_left
        for r in new:
            rows = segments.get(r.segment_id)
            if rows is not None:
                # conflict_of, inlined (this loop runs for every window of every plan)
                t_in, t_out = r.t_in_s, r.t_out_s
                for k in range(bisect_left(all_starts[r.segment_id], t_out + h) - 1, -1, -1):
                    other = rows[k]
                    if other.t_out_s + h <= t_in:
                        break
                    margin = 0.0 if other.agent_id == agent_id else h
                    if other.t_out_s + margin > t_in and other.t_in_s < t_out + margin:
                        raise ReservationConflict(r, other)
            by_segment.setdefault(r.segment_id, []).append(r)
        for rows in by_segment.values():
            if len(rows) > 1:
                rows.sort(key=lambda r: r.t_in_s)
                for first, second in zip(rows, rows[1:], strict=False):
                    if second.t_in_s < first.t_out_s:
                        raise ValueError(f"plan {plan_id!r} holds segment {first.segment_id!r} twice at once")
        return self._commit(Change(version=self.version + 1, kind="reserve", reservations=tuple(new)))

    def release_plan(self, plan_id: str) -> int:
        """Removes every window of a plan (no-op if unknown). Returns the (maybe new) version."""
        rows = self._plans.get(plan_id)
        if not rows:
            return self.version
        return self._commit(Change(version=self.version + 1, kind="release", reservations=tuple(rows)))

    def release_agent(self, agent_id: str) -> int:
        """Removes every window of every plan of an agent. Returns the (maybe new) version."""
        rows = self.reservations(agent_id=agent_id)
        if not rows:
            return self.version
        return self._commit(Change(version=self.version + 1, kind="release", reservations=tuple(rows)))

    def expire(self, now_s: float) -> int:
        """Forgets windows that ended at or before `now_s`. Returns the (maybe new) version."""
        gone = [r for rows in self._segments.values() for r in rows if r.t_out_s <= now_s]
        if not gone:
            return self.version
        return self._commit(Change(version=self.version + 1, kind="release", reservations=tuple(gone)))

    def apply(self, change: Change) -> int:
        """Applies a patch from another table's `changes_since` (a mirror following it)."""
        if change.version != self.version + 1:
            raise ValueError(f"patch {change.version} does not follow version {self.version}")
        return self._commit(change)

    # ---- persistence ----------------------------------------------------------------------
    def export(self) -> dict[str, Any]:
        """A JSON- and msgpack-able snapshot (∞ written as None)."""
        rows = [row for plan_id in self._plans for row in self._export_rows(plan_id)]
        return {
            "schema": EXPORT_SCHEMA,
            "version": self.version,
            "headway_s": self.headway_s,
            "reservations": rows,
        }

    def _export_rows(self, plan_id: str) -> list[list[Any]]:
        """A plan's rows in `export`, made again only when the plan changed (the host snapshots
        the table before every turn's plans go out: measured with 300 agents, 6 % of its core
        thread went into rows of plans that had not changed)."""
        rows = self._rows.get(plan_id)
        if rows is None:
            rows = self._rows[plan_id] = [
                [r.segment_id, r.agent_id, r.plan_id, r.t_in_s, None if r.t_out_s == math.inf else r.t_out_s]
                for r in self._plans[plan_id]
            ]
        return rows

    @classmethod
    def import_(cls, data: dict[str, Any]) -> OccupancyTable:
        """The table of an `export` snapshot, at the snapshot's version (its history is not kept).

        Error handling: raises ValueError on a malformed snapshot."""
        try:
            if data["schema"] != EXPORT_SCHEMA:
                raise ValueError(f"unknown occupancy snapshot schema {data['schema']!r}")
            table = cls(headway_s=float(data["headway_s"]))
            grouped: dict[str, list[Reservation]] = {}
            for segment_id, agent_id, plan_id, t_in_s, t_out_s in data["reservations"]:
                if not isinstance(segment_id, int | str) or not isinstance(agent_id, str):
                    raise ValueError("segment ids must be int or str, agent ids str")
                grouped.setdefault(str(plan_id), []).append(
                    Reservation(
                        segment_id=segment_id,
                        agent_id=agent_id,
                        plan_id=str(plan_id),
                        t_in_s=float(t_in_s),
                        t_out_s=math.inf if t_out_s is None else float(t_out_s),
                    )
                )
            version = int(data["version"])
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"malformed occupancy snapshot: {error}") from None
        for rows in grouped.values():
            table._add(rows)
        table.version = version
        table._first_version = version
        return table

    # ---- internals ------------------------------------------------------------------------
    def _commit(self, change: Change) -> int:
        if change.kind == "reserve":
            self._add(change.reservations)
        else:
            self._remove(change.reservations)
        self.version = change.version
        self._log.append(change)
        return self.version

    def _add(self, rows: Iterable[Reservation]) -> None:
        plan_id: str | None = None
        plan: list[Reservation] = []
        for r in rows:
            segment = self._segments.get(r.segment_id)
            if segment is None:
                self._segments[r.segment_id] = [r]
                self._starts[r.segment_id] = [r.t_in_s]
            else:
                starts = self._starts[r.segment_id]
                index = bisect.bisect_right(starts, r.t_in_s)
                segment.insert(index, r)
                starts.insert(index, r.t_in_s)
            if r.t_out_s == math.inf:
                self._forever[r] = None
            if r.plan_id != plan_id:
                plan_id = r.plan_id
                self._rows.pop(plan_id, None)
                plan = self._plans.setdefault(plan_id, [])
                self._agent_plans.setdefault(r.agent_id, {})[plan_id] = None
            plan.append(r)

    def _remove(self, rows: Iterable[Reservation]) -> None:
        gone: dict[str, set[Reservation]] = {}
        for r in rows:
            segment = self._segments[r.segment_id]
            starts = self._starts[r.segment_id]
            index = bisect.bisect_left(starts, r.t_in_s)
            while segment[index] != r:  # windows on a segment are disjoint: found at once
                index += 1
            del segment[index]
            del starts[index]
            self._forever.pop(r, None)
            if not segment:
                del self._segments[r.segment_id], self._starts[r.segment_id]
            gone.setdefault(r.plan_id, set()).add(r)
        for plan_id, removed in gone.items():
            self._rows.pop(plan_id, None)
            rows_left = [x for x in self._plans[plan_id] if x not in removed]
            if rows_left:
                self._plans[plan_id] = rows_left
                continue
            agent_id = next(iter(removed)).agent_id
            del self._plans[plan_id]
            plans = self._agent_plans[agent_id]
            del plans[plan_id]
            if not plans:
                del self._agent_plans[agent_id]


# Building a frozen dataclass costs ~2 µs (object.__setattr__ per field) and grid mode makes 10^5-10^6
# reservations, so the table fills the slots of new ones directly (same object, same invariants).
_RESERVATION_SLOTS = tuple(
    getattr(Reservation, name).__set__ for name in ("segment_id", "agent_id", "plan_id", "t_in_s", "t_out_s")
)


def _reservation(segment_id: SegmentId, agent_id: str, plan_id: str, t_in_s: float, t_out_s: float) -> Reservation:
    r: Reservation = object.__new__(Reservation)
    set_segment, set_agent, set_plan, set_in, set_out = _RESERVATION_SLOTS
    set_segment(r, segment_id)
    set_agent(r, agent_id)
    set_plan(r, plan_id)
    set_in(r, t_in_s)
    set_out(r, t_out_s)
    return r
