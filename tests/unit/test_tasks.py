"""The task service's core (issue 11), without processes: the task book, stop resolution, and the
traffic core serving tasks with perfect agents (traffic.task_sim.PerfectFleet)."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from corridor.maps import load_workspace
from corridor.traffic.controller import Layout, TrafficController, build_layout
from corridor.traffic.dispatcher import AgentStatus, MissionParams
from corridor.traffic.events import (
    AgentDismissed,
    AgentJoined,
    AgentLost,
    AgentRetired,
    MissionStarted,
    TaskAnswer,
    TaskCancelled,
    TaskChanged,
    TaskQuery,
    TaskRows,
    TaskSubmitted,
)
from corridor.traffic.mapgen import aisle_warehouse, as_workspace, floor_plan
from corridor.traffic.task_sim import PerfectFleet, run_service, start_positions
from corridor.traffic.tasks import TaskBook, TaskRefused, TaskState, resolve_stop


@cache
def hall_layout(n_agents: int = 6) -> Layout:
    workspace = load_workspace("hall")
    grid = np.where(workspace.free, 1, -1).astype(np.int8)
    return build_layout(
        grid, resolution_m=workspace.resolution_m, robot_radius_m=0.25, navigation_error_m=0.1,
        segment_length_m=1.0, n_agents=n_agents,
    )  # fmt: skip


@cache
def warehouse_layout() -> Layout:
    """The built-in warehouse's lanes for a fleet of 30 (the saturated service runs)."""
    workspace = load_workspace("warehouse")
    grid = np.where(workspace.free, 1, -1).astype(np.int8)
    return build_layout(
        grid, resolution_m=workspace.resolution_m, robot_radius_m=0.25, navigation_error_m=0.1,
        segment_length_m=1.0, n_agents=30,
    )  # fmt: skip


def serving(n_agents: int = 4, assignment: str = "arrival", **kw: object) -> tuple[TrafficController, PerfectFleet]:
    layout = hall_layout()
    ids = [f"r{i + 1}" for i in range(n_agents)]
    core = TrafficController(
        layout=layout, agent_ids=ids, robot_radius_m=0.25, assignment=assignment,
        params=MissionParams(missions_per_agent=0, seed=1), **kw,  # type: ignore[arg-type]
    )  # fmt: skip
    fleet = PerfectFleet(core)
    fleet.handle(MissionStarted(positions=start_positions(layout, n_agents, seed=1), now_s=0.0))
    return core, fleet


def submit(fleet: PerfectFleet, *stops: str, now_s: float, **kw: object) -> TaskAnswer:
    out = fleet.handle(TaskSubmitted(stops=stops, now_s=now_s, **kw))  # type: ignore[arg-type]
    return next(o for o in out if isinstance(o, TaskAnswer))


def run_until(fleet: PerfectFleet, t0: float, t1: float, step: float = 1.0, **kw: object) -> float:
    t = t0
    while t < t1:
        t += step
        fleet.step(t, **kw)  # type: ignore[arg-type]
    return t


def test_book_states_priorities_and_a_bounded_memory() -> None:
    book = TaskBook(keep_finished=3)
    low = book.submit(["dock:1"], requested=["dock:1"], now_s=0.0)
    high = book.submit(["dock:2", "dock:3"], requested=["dock:2", "dock:3"], now_s=1.0, priority=5)
    later = book.submit(["dock:4"], requested=["dock:4"], now_s=2.0, earliest_start_s=100.0)
    assert [t.task_id for t in book.ready(10.0)] == [high.task_id, low.task_id]  # priority, then age
    assert later.task_id in [t.task_id for t in book.ready(100.0)]
    book.assign(high.task_id, "r1", 3.0)
    assert book.reached(high.task_id, 4.0).state == TaskState.ACTIVE
    assert book.reached(high.task_id, 5.0).state == TaskState.DONE
    with pytest.raises(TaskRefused, match="done already"):
        book.cancel(high.task_id, 6.0)
    assert book.cancel(low.task_id, 6.0).state == TaskState.CANCELLED
    for i in range(5):  # more finished tasks than the book keeps: the oldest go to the archive
        task = book.submit(["dock:1"], requested=["dock:1"], now_s=10.0 + i)
        book.cancel(task.task_id, 11.0 + i)
    archived = book.take_archive()
    assert len(archived) == 4 and all(t.state in (TaskState.DONE, TaskState.CANCELLED) for t in archived)
    assert sum(t.state != TaskState.QUEUED for t in book.tasks.values()) == 3
    assert book.counts["cancelled"] == 6 and book.counts["done"] == 1
    again = TaskBook.restore(book.export())
    assert again.export() == book.export()


def test_stops_resolve_to_docks_or_are_refused_with_the_reason() -> None:
    docks = ["dock:0", "dock:1"]
    where = {"dock:0": (0.0, 0.0), "dock:1": (10.0, 0.0)}.__getitem__
    places = {"packing": (9.0, 1.0), "far": (50.0, 50.0)}
    assert resolve_stop("dock:1", docks=docks, dock_xy=where, places=places) == "dock:1"
    assert resolve_stop("place:packing", docks=docks, dock_xy=where, places=places) == "dock:1"
    assert resolve_stop("xy:0.5,-0.5", docks=docks, dock_xy=where, places=places) == "dock:0"
    for bad, reason in [("dock:7", "unknown stop"), ("place:nowhere", "unknown place"), ("place:far", "no dock within"),
                        ("xy:1,b", "bad stop"), ("shelf:3", "bad stop"), ("xy:nan,1", "finite")]:  # fmt: skip
        with pytest.raises(TaskRefused, match=reason):
            resolve_stop(bad, docks=docks, dock_xy=where, places=places)


def test_tasks_are_done_in_order_and_idle_agents_park_on_docks() -> None:
    core, fleet = serving(4)
    layout = core.layout
    t = run_until(fleet, 0.0, 150.0)
    docks = set(layout.docks)
    idle = {a.agent_id: (a.status, a.segment) for a in core.dispatcher.agents.values()}
    assert all(status == AgentStatus.PARKED and at in docks for status, at in idle.values()), idle  # off the lanes
    seen = len(fleet.outputs)
    answer = submit(fleet, layout.docks[3], layout.docks[8], now_s=t)
    assert answer.error == "" and answer.task_id == "t1"
    reached = [(str(o.task.state), o.task.stop_index) for o in fleet.outputs[seen:] if isinstance(o, TaskChanged)]
    while t < 900.0 and core.book.get("t1").state != TaskState.DONE:  # type: ignore[union-attr]
        t += 1.0
        for o in fleet.step(t):
            if isinstance(o, TaskChanged):
                reached.append((str(o.task.state), o.task.stop_index))
    assert reached == [("queued", 0), ("assigned", 0), ("active", 1), ("done", 2)]
    summary = core.summary(t)
    assert summary.conflicts == 0 and summary.min_separation_margin_m >= 0
    assert summary.missions == 1 and summary.missions_completed == 1 and summary.agents_unfinished == ()


def test_refusals_name_their_reason() -> None:
    core, fleet = serving(3)
    run_until(fleet, 0.0, 5.0)
    assert "unknown stop" in submit(fleet, "dock:999", now_s=5.0).error
    assert "no agent 'r9'" in submit(fleet, core.layout.docks[0], now_s=5.0, assign_to="r9").error
    assert "no agent of type 'large'" in submit(fleet, core.layout.docks[0], now_s=5.0, agent_type="large").error
    out = fleet.handle(TaskCancelled(task_id="t42", now_s=5.0))
    assert "no task 't42'" in next(o for o in out if isinstance(o, TaskAnswer)).error
    rows = next(o for o in fleet.handle(TaskQuery(task_id="t42")) if isinstance(o, TaskRows))
    assert rows.error and rows.tasks == ()


def test_a_stop_held_by_an_idle_agent_is_cleared_and_pinned_tasks_go_to_their_agent() -> None:
    core, fleet = serving(4)
    t = run_until(fleet, 0.0, 150.0)
    sitter = core.dispatcher.agents["r1"]
    assert sitter.status == AgentStatus.PARKED
    dock = sitter.segment
    answer = submit(fleet, dock, now_s=t, assign_to="r2")  # r1 sits on it: it must make way for r2
    assert answer.error == ""
    t = run_until(fleet, t, t + 300.0)
    task = core.book.get(answer.task_id)
    assert task is not None and task.state == TaskState.DONE and task.agent == "r2"
    assert core.dispatcher.agents["r1"].segment != dock and core.dispatcher.agents["r1"].status == AgentStatus.PARKED
    assert core.summary(t).conflicts == 0


def test_a_task_whose_stop_another_agent_is_bound_for_waits_in_the_queue() -> None:
    core, fleet = serving(4)
    t = run_until(fleet, 0.0, 150.0)
    parked = {a.segment for a in core.dispatcher.agents.values()}
    free = [d for d in core.layout.docks if d not in parked]
    first = submit(fleet, free[0], now_s=t)
    same = submit(fleet, free[0], now_s=t)  # its stop is the first one's: two robots for one dock
    other = submit(fleet, free[1], now_s=t)
    t = run_until(fleet, t, t + 2.0)
    state = {k: core.book.get(k.task_id).state for k in (first, same, other)}  # type: ignore[union-attr]
    assert state[first] != TaskState.QUEUED and state[other] != TaskState.QUEUED
    assert state[same] == TaskState.QUEUED  # left queued, not given to an agent that would wait on the way
    while t < 900.0 and core.book.get(same.task_id).state != TaskState.DONE:  # type: ignore[union-attr]
        t = run_until(fleet, t, t + 1.0)
    assert core.book.get(same.task_id).state == TaskState.DONE  # type: ignore[union-attr]
    assert core.summary(t).conflicts == 0


def test_a_saturated_service_with_late_plans_keeps_doing_tasks() -> None:
    """One-stop tasks kept 30 deep, plans up to 2 s late (held back when they would arrive late):
    robots bound for one dock waited on the lanes until all 30 stood still, silently (seed 2: 46
    tasks, then none; seed 1: a stand-still of 11 waiting robots beside 19 idle parked ones)."""
    from corridor.traffic.task_sim import STALL_S

    layout = warehouse_layout()
    run = run_service(
        layout, n_agents=30, rate_per_min=0.0, duration_s=900.0, stops_per_task=1, seed=2, trd_weight=1.0,
        delivery_delay_s=2.0, withhold=True, backlog=30,
    )  # fmt: skip
    assert run.done > 200, run
    assert run.longest_stall_s < STALL_S / 4 and run.failure is None, run


def test_the_executed_history_records_each_moment_of_an_agent_once() -> None:
    # a waiting agent is retried every second, and each attempt recorded the plan it stood on
    # again from its start; a re-plan that keeps a prefix recorded the prefix again (measured, 30
    # agents on the warehouse, plans up to 2 s late, 600 s: 2039 history rows, 1606 of them
    # overlapping rows of the same agent; 738 and none once recorded once)
    from corridor.traffic.task_sim import DelayedFleet

    layout = warehouse_layout()
    ids = [f"r{i + 1}" for i in range(30)]
    core = TrafficController(
        layout=layout, agent_ids=ids, robot_radius_m=0.25, params=MissionParams(missions_per_agent=0, seed=1)
    )
    fleet = DelayedFleet(core, max_delay_s=2.0, seed=1, withhold=True)
    fleet.handle(MissionStarted(positions=start_positions(layout, 30, seed=1), now_s=0.0))
    rng = np.random.default_rng(2)
    t = 0.0
    while t < 300.0:
        t += 1.0
        for _ in range(30 - len(core.book.ready(t))):
            submit(fleet, layout.docks[int(rng.integers(len(layout.docks)))], now_s=t)
        fleet.step(t)
    by_agent: dict[str, list[tuple[float, float]]] = {}
    for r in core.dispatcher.history:
        by_agent.setdefault(r.agent_id, []).append((r.t_in_s, r.t_out_s))
    assert len(by_agent) == 30
    for agent_id, rows in by_agent.items():
        rows.sort()
        overlaps = [(a, b) for a, b in zip(rows, rows[1:], strict=False) if b[0] < a[1] - 1e-9]
        assert not overlaps, (agent_id, len(overlaps), overlaps[:3])
    assert core.summary(t).conflicts == 0


def test_cancel_a_lost_agent_requeues_and_the_book_survives_a_restore() -> None:
    core, fleet = serving(4)
    t = run_until(fleet, 0.0, 40.0)
    docks = core.layout.docks
    first = submit(fleet, docks[2], docks[9], now_s=t)
    second = submit(fleet, docks[5], now_s=t)
    third = submit(fleet, docks[7], now_s=t, earliest_start_s=10_000.0)
    t = run_until(fleet, t, t + 3.0)
    holder = core.book.get(first.task_id).agent  # type: ignore[union-attr]
    assert holder
    fleet.handle(TaskCancelled(task_id=second.task_id, now_s=t))
    assert core.book.get(second.task_id).state == TaskState.CANCELLED  # type: ignore[union-attr]
    out = fleet.handle(AgentLost(agent_id=holder, now_s=t))
    back = [o.task for o in out if isinstance(o, TaskChanged) and o.task.task_id == first.task_id]
    assert back and back[0].state in (TaskState.QUEUED, TaskState.ASSIGNED) and "lost" in back[0].why
    # the snapshot carries the book: a restarted core has every task, in its state
    document = core.export()
    again = TrafficController(
        layout=core.layout, agent_ids=list(core.dispatcher.agents), robot_radius_m=0.25,
        params=MissionParams(missions_per_agent=0, seed=1),
    )  # fmt: skip
    again.restore(document)
    assert {k: v.state for k, v in again.book.tasks.items()} == {k: v.state for k, v in core.book.tasks.items()}
    assert again.book.get(third.task_id).state == TaskState.QUEUED  # type: ignore[union-attr]
    t = run_until(fleet, t, t + 400.0, silent=frozenset({holder}))
    assert core.book.get(first.task_id).state == TaskState.DONE  # type: ignore[union-attr]
    assert core.book.get(first.task_id).agent != holder  # type: ignore[union-attr]


def test_agents_join_in_the_an_and_dismissed_ones_retire_after_their_task() -> None:
    core, fleet = serving(3)
    t = run_until(fleet, 0.0, 30.0)
    outside = fleet.handle(AgentJoined(agent_id="r9", x_m=-50.0, y_m=-50.0, agent_type="", now_s=t))
    assert any(isinstance(o, AgentRetired) and "outside the area of navigation" in o.reason for o in outside)
    x, y = core.layout.lanes.midpoint(next(s for s, g in core.layout.lanes.segments.items() if g.kind == "lane"))
    fleet.handle(AgentJoined(agent_id="r4", x_m=x, y_m=y, agent_type="", now_s=t))
    assert "r4" in core.dispatcher.agents
    task = submit(fleet, core.layout.docks[6], now_s=t, assign_to="r4")
    fleet.handle(AgentDismissed(agent_id="r4", now_s=t))  # after its current task
    retired = False
    while t < 400.0 and not retired:
        t += 1.0
        retired = any(isinstance(o, AgentRetired) and o.agent_id == "r4" for o in fleet.step(t))
    assert retired and core.book.get(task.task_id).state == TaskState.DONE  # type: ignore[union-attr]
    assert core.dispatcher.agents["r4"].status == AgentStatus.DONE
    assert "not in service" in submit(fleet, core.layout.docks[1], now_s=t, assign_to="r4").error
    assert core.summary(t).conflicts == 0


@pytest.mark.parametrize("family", ["floor_plan", "aisle_warehouse"])
def test_a_saturated_service_on_generated_maps_has_no_conflict(family: str) -> None:
    if family == "floor_plan":
        workspace = as_workspace(floor_plan(seed=3), name="plan-3", resolution_m=0.5)
    else:
        blocked = aisle_warehouse(seed=3, aisle_cells=4, shelf_columns=4, shelf_rows=4)
        workspace = as_workspace(blocked, name="aisles-3", resolution_m=1.0)
    free = np.where(workspace.free, 1, -1).astype(np.int8)
    layout = build_layout(
        free, resolution_m=workspace.resolution_m, robot_radius_m=0.25, navigation_error_m=0.1,
        segment_length_m=1.0, n_agents=6, docks_required=False,
    )  # fmt: skip
    n = min(6, max(1, len(layout.docks) - 1))
    run = run_service(layout, n_agents=n, rate_per_min=10.0, duration_s=600.0, seed=2)
    assert run.failure is None, run
    assert run.done > 0 and run.conflicts == 0 and run.min_separation_margin_m >= 0


def test_the_arrival_rule_beats_first_idle_on_the_hall() -> None:
    layout = hall_layout()
    arrival = run_service(layout, n_agents=6, rate_per_min=12.0, duration_s=900.0, seed=1, assignment="arrival")
    first = run_service(layout, n_agents=6, rate_per_min=12.0, duration_s=900.0, seed=1, assignment="first-idle")
    assert arrival.conflicts == first.conflicts == 0
    assert arrival.done > first.done, (arrival, first)
    assert math.isfinite(arrival.latency_p50_s)


def test_the_book_s_snapshot_follows_every_change_of_a_task() -> None:
    book = TaskBook()
    task = book.submit(["d1", "d2"], requested=["d1", "d2"], now_s=0.0)
    first = book.export()  # the task's document is kept for the next snapshot ...
    book.assign(task.task_id, "r1", 1.0)
    second = book.export()  # ... and made again once the task changed
    assert first["tasks"][0]["state"] == "queued" and second["tasks"][0]["state"] == "assigned"
    restored = TaskBook.restore(second).get(task.task_id)
    assert restored is not None and restored.agent == "r1" and restored.state == "assigned"


def test_a_submission_sent_again_makes_one_task_also_after_a_restore() -> None:
    """A client that got no reply in time asks again with the same request id (`corridor task
    submit` asks every second until its timeout): one task, and every answer names it."""
    core, fleet = serving(3)
    t = run_until(fleet, 0.0, 5.0)
    docks = core.layout.docks
    first = submit(fleet, docks[2], now_s=t, request_key="op/q1")
    again = submit(fleet, docks[2], now_s=t + 1.0, request_key="op/q1")
    other = submit(fleet, docks[2], now_s=t + 1.0, request_key="op/q2")
    unkeyed = [submit(fleet, docks[3], now_s=t + 2.0) for _ in range(2)]
    assert first.task_id and again.task_id == first.task_id and other.task_id != first.task_id
    assert unkeyed[0].task_id != unkeyed[1].task_id  # without a request id, each is a task
    assert len(core.book.tasks) == 4
    assert "unknown stop" in submit(fleet, "dock:999", now_s=t, request_key="op/q3").error
    assert core.book.made_by("op/q3") is None  # a refusal is checked again when asked again
    restored = TrafficController(
        layout=core.layout, agent_ids=list(core.dispatcher.agents), robot_radius_m=0.25,
        params=MissionParams(missions_per_agent=0, seed=1),
    )  # fmt: skip
    restored.restore(core.export())
    assert restored.book.made_by("op/q1") == first.task_id
    book = TaskBook(keep_requests=3)
    for k in range(5):
        book.submit(["dock:1"], requested=["dock:1"], now_s=0.0, request_key=f"op/{k}")
    assert list(book.requests) == ["op/2", "op/3", "op/4"] and book.made_by("op/4") == "t5"
