"""The configuration-based fallback on generic segment graphs (what the missions' lane planner
can call when prioritised SIPP leaves requests without a plan)."""

from __future__ import annotations

import math

import numpy as np

from corridor.traffic.configplan import plan_configurations
from corridor.traffic.grid import GridGraph
from corridor.traffic.occupancy import OccupancyTable, ReservationConflict
from corridor.traffic.planner import Request, plan_prioritized


def _seg(graph: GridGraph, x: int, y: int) -> int:
    """The segment id of cell (x, y) (GridGraph's SegmentGraph view)."""
    return y * graph.width + x


def _pocket() -> GridGraph:
    blocked = np.ones((2, 5), dtype=np.bool_)
    blocked[0, :] = False
    blocked[1, 2] = False  # one pocket under the middle of a 5-cell corridor
    return GridGraph(blocked)


def _requests(graph: GridGraph) -> list[Request]:
    return [
        Request(agent_id="a", start=_seg(graph, 0, 0), goal=_seg(graph, 4, 0)),
        Request(agent_id="b", start=_seg(graph, 4, 0), goal=_seg(graph, 0, 0)),
    ]


def _check(graph: GridGraph, table: OccupancyTable, plans: dict[str, object]) -> None:
    """Windows contiguous, moves along successors, no two agents on a segment at once."""
    for plan in plans.values():
        windows = plan.windows  # type: ignore[attr-defined]
        for (s0, _, out0), (s1, in1, _) in zip(windows[:-1], windows[1:], strict=True):
            assert out0 == in1 and s1 in graph.successors(s0)
    spans = [(w[0], w[1], w[2], p.agent_id) for p in plans.values() for w in p.windows]  # type: ignore[attr-defined]
    for i, (s, a0, a1, x) in enumerate(spans):
        for t, b0, b1, y in spans[i + 1 :]:
            if s == t and x != y:
                assert a1 + table.headway_s <= b0 or b1 + table.headway_s <= a0


def test_solves_the_pocket_that_prioritised_planning_cannot() -> None:
    graph = _pocket()
    table = OccupancyTable()
    assert not plan_prioritized(graph, table, _requests(graph), time_limit_s=2.0).solved
    result = plan_configurations(graph, table, _requests(graph), time_limit_s=10.0)
    assert result.solved, result.failure
    assert set(result.plans) == {"a", "b"}
    _check(graph, table, dict(result.plans))
    for plan, request in zip(result.plans.values(), _requests(graph), strict=True):
        assert plan.windows[0][0] == request.start and plan.windows[-1][0] == request.goal
        assert plan.windows[-1][2] == math.inf  # parked
    # reserved: the same windows again conflict
    plan = result.plans["a"]
    try:
        table.reserve_plan("x", "x", plan.windows)
    except ReservationConflict:
        pass
    else:
        raise AssertionError("the fallback's plans are not in the table")


def test_headway_and_other_reservations_are_respected() -> None:
    blocked = np.zeros((4, 4), dtype=np.bool_)
    graph = GridGraph(blocked)
    table = OccupancyTable(headway_s=0.5)
    # someone else crosses the middle later on: an obstacle in time
    middle = _seg(graph, 1, 1)
    table.reserve_plan("other", "other", [(middle, 0.0, 8.0)])
    rng = np.random.default_rng(2)
    cells = [_seg(graph, x, y) for y in range(4) for x in range(4) if (x, y) != (1, 1)]
    picks = rng.choice(len(cells), size=12, replace=False)
    requests = [
        Request(agent_id=f"r{k}", start=cells[picks[k]], goal=cells[picks[k + 6]], park_at_goal=False) for k in range(6)
    ]
    result = plan_configurations(graph, table, requests, time_limit_s=10.0)
    assert result.solved, result.failure
    _check(graph, table, dict(result.plans))
    for plan in result.plans.values():
        for segment, t_in, t_out in plan.windows:
            if segment == middle:
                assert t_in >= 8.0 + table.headway_s or t_out + table.headway_s <= 0.0


def test_a_goal_held_for_ever_is_reported() -> None:
    graph = _pocket()
    table = OccupancyTable()
    table.reserve_plan("wreck", "wreck", [(_seg(graph, 4, 0), 0.0, math.inf)])
    request = Request(agent_id="a", start=_seg(graph, 0, 0), goal=_seg(graph, 4, 0))
    result = plan_configurations(graph, table, [request])
    assert not result.solved and "held for ever" in result.failure
