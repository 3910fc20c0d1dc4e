"""The occupancy table: free intervals, headway, atomic reservation, release, expiry, log, snapshots."""

from __future__ import annotations

import json
import math

import pytest

from corridor.traffic.occupancy import OccupancyTable, ReservationConflict


def test_free_intervals_are_the_gaps_between_reservations() -> None:
    table = OccupancyTable()
    table.reserve_plan("a", "pa", [("s", 2.0, 4.0), ("t", 4.0, 5.0)])
    table.reserve_plan("b", "pb", [("s", 6.0, math.inf)])
    assert table.free_intervals("s") == [(0.0, 2.0), (4.0, 6.0)]
    assert table.free_intervals("s", t_from_s=3.0) == [(4.0, 6.0)]
    assert table.free_intervals("t") == [(0.0, 4.0), (5.0, math.inf)]
    assert table.free_intervals("never-used") == [(0.0, math.inf)]
    assert table.free_intervals("s", ignore_agent="b") == [(0.0, 2.0), (4.0, math.inf)]


def test_headway_shrinks_free_intervals_and_blocks_close_windows() -> None:
    table = OccupancyTable(headway_s=0.5)
    table.reserve_plan("a", "pa", [("s", 2.0, 4.0)])
    assert table.free_intervals("s") == [(0.0, 1.5), (4.5, math.inf)]
    with pytest.raises(ReservationConflict):
        table.reserve_plan("b", "pb", [("s", 4.2, 5.0)])
    table.reserve_plan("b", "pb", [("s", 4.5, 5.0)])  # exactly the headway: allowed
    no_headway = OccupancyTable()
    no_headway.reserve_plan("a", "pa", [("s", 2.0, 4.0)])
    no_headway.reserve_plan("b", "pb", [("s", 4.0, 5.0)])  # enter as the other leaves
    assert len(no_headway.reservations("s")) == 2


def test_atomic_reservation_with_one_conflicting_window_leaves_nothing_behind() -> None:
    table = OccupancyTable()
    table.reserve_plan("a", "pa", [(7, 10.0, 12.0)])
    before = (table.version, table.export())
    windows = [(1, 0.0, 3.0), (2, 3.0, 6.0), (7, 11.0, 13.0), (8, 13.0, math.inf)]
    with pytest.raises(ReservationConflict) as caught:
        table.reserve_plan("b", "pb", windows)
    assert caught.value.other.agent_id == "a" and caught.value.window.segment_id == 7
    assert "segment 7" in str(caught.value) and "'a'" in str(caught.value)
    assert (table.version, table.export()) == before
    assert table.reservations(agent_id="b") == []
    assert table.free_intervals(1) == [(0.0, math.inf)]


def test_windows_of_one_plan_on_one_segment_must_not_overlap() -> None:
    table = OccupancyTable()
    with pytest.raises(ValueError, match="twice"):
        table.reserve_plan("a", "pa", [("s", 0.0, 2.0), ("s", 1.0, 3.0)])
    with pytest.raises(ValueError, match="empty"):
        table.reserve_plan("a", "pa", [("s", 2.0, 2.0)])
    assert table.version == 0


def test_release_by_plan_and_by_agent_and_expiry() -> None:
    table = OccupancyTable()
    table.reserve_plan("a", "p1", [("s", 0.0, 1.0), ("t", 1.0, 2.0)])
    table.reserve_plan("a", "p2", [("u", 5.0, 6.0)])
    table.reserve_plan("b", "p3", [("s", 1.0, 3.0), ("v", 3.0, math.inf)])
    assert table.plan_ids("a") == ["p1", "p2"]
    v = table.release_plan("p1")
    assert v == 4 and [r.plan_id for r in table.reservations(agent_id="a")] == ["p2"]
    assert table.release_plan("unknown") == 4
    table.expire(3.0)  # b's window on s ended at 3.0
    assert [r.segment_id for r in table.reservations(agent_id="b")] == ["v"]
    table.release_agent("a")
    assert table.reservations(agent_id="a") == [] and table.plan_ids() == ["p3"]
    assert table.free_intervals("v") == [(0.0, 3.0)]


def test_changes_since_replays_to_the_same_table() -> None:
    table = OccupancyTable(headway_s=0.25)
    mirror = OccupancyTable(headway_s=0.25)
    table.reserve_plan("a", "p1", [(1, 0.0, 2.0), (2, 2.0, math.inf)])
    seen = 0
    for change in table.changes_since(seen):
        mirror.apply(change)
    seen = mirror.version
    table.reserve_plan("b", "p2", [(1, 3.0, 4.0)])
    table.release_plan("p1")
    table.reserve_plan("c", "p3", [(2, 1.0, 5.0)])
    table.expire(4.5)
    assert [c.kind for c in table.changes_since(seen)] == ["reserve", "release", "reserve", "release"]
    for change in table.changes_since(seen):
        mirror.apply(change)
    assert mirror.version == table.version
    assert mirror.export() == table.export()
    assert table.changes_since(table.version) == []
    with pytest.raises(ValueError, match="does not follow"):
        mirror.apply(table.changes_since(0)[0])
    table.trim_log(3)
    assert [c.version for c in table.changes_since(3)] == [4, 5]
    with pytest.raises(ValueError, match="not kept"):
        table.changes_since(2)


def test_export_import_round_trip_through_json() -> None:
    table = OccupancyTable(headway_s=0.5)
    table.reserve_plan("a", "p1", [(1, 0.0, 2.0), ("j3", 2.5, math.inf)])
    table.reserve_plan("b", "p2", [(1, 2.5, 4.0)])
    data = json.loads(json.dumps(table.export()))
    restored = OccupancyTable.import_(data)
    assert restored.version == table.version and restored.headway_s == 0.5
    assert sorted(restored.reservations(), key=repr) == sorted(table.reservations(), key=repr)
    assert restored.free_intervals("j3") == table.free_intervals("j3") == [(0.0, 2.0)]
    with pytest.raises(ValueError, match="not kept"):
        restored.changes_since(0)
    assert restored.changes_since(restored.version) == []
    with pytest.raises(ValueError, match="malformed"):
        OccupancyTable.import_({"schema": 1, "version": 1})


def test_density_is_the_reserved_share_of_segment_time() -> None:
    table = OccupancyTable()
    table.reserve_plan("a", "p1", [("s", 0.0, 5.0)])
    table.reserve_plan("b", "p2", [("t", 8.0, math.inf)])
    # Window [0, 10) over s and t: s busy 5 s, t busy 2 s -> 7 / 20.
    assert table.density(["s", "t"], 0.0, 10.0) == pytest.approx(0.35)
    assert table.density(["u"], 0.0, 10.0) == 0.0
    assert table.density([], 0.0, 1.0) == 0.0
    with pytest.raises(ValueError):
        table.density(["s"], 1.0, 1.0)


def test_the_windows_open_to_infinity_are_known_without_a_scan_through_every_change() -> None:
    table = OccupancyTable(headway_s=0.5)

    def scanned() -> set[tuple[object, str]]:
        return {(r.segment_id, r.plan_id) for r in table.reservations() if math.isinf(r.t_out_s)}

    def indexed(of: OccupancyTable) -> set[tuple[object, str]]:
        # the snapshot too is kept per plan: it must follow every change as well
        rows = [[r.segment_id, r.agent_id, r.plan_id, r.t_in_s, None if math.isinf(r.t_out_s) else r.t_out_s]
                for r in of.reservations()]  # fmt: skip
        assert of.export()["reservations"] == rows
        return {(r.segment_id, r.plan_id) for r in of.held_forever()}

    table.reserve_plan("a", "a1", [("s1", 0.0, 1.0), ("s2", 1.0, math.inf)])
    table.reserve_plan("b", "b1", [("s3", 0.0, math.inf)])
    table.reserve_plan("c", "c1", [("s4", 0.0, 5.0)])
    assert indexed(table) == scanned() == {("s2", "a1"), ("s3", "b1")}
    table.release_plan("a1")
    assert indexed(table) == scanned() == {("s3", "b1")}
    table.reserve_plan("a", "a2", [("s2", 2.0, math.inf)])
    table.expire(10.0)  # the finite window goes, the open ones stay
    assert indexed(table) == scanned() == {("s2", "a2"), ("s3", "b1")}
    again = OccupancyTable.import_(json.loads(json.dumps(table.export())))
    assert indexed(again) == {("s2", "a2"), ("s3", "b1")}
    table.release_agent("b")
    assert indexed(table) == scanned() == {("s2", "a2")}
