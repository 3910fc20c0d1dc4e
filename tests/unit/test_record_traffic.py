"""Rerun logging of lanes, segment occupancy and reserved windows, read back from the file."""

from __future__ import annotations

import math
from pathlib import Path

import networkx as nx
import numpy as np
import rerun as rr

from corridor.host.record_traffic import log_lanes, log_occupancy, log_reserved_windows, segment_states
from corridor.traffic.lanes import LaneGraph, build_lanes
from corridor.traffic.occupancy import OccupancyTable
from tests.rrd import entity_paths, scalar_series, timelines


def _lanes() -> LaneGraph:
    graph = nx.Graph()
    graph.add_node("A", xy=(0.0, 0.0), kind="end")
    graph.add_node("B", xy=(20.0, 0.0), kind="end")
    graph.add_edge("A", "B", u="A", polyline=np.array([[0.0, 0.0], [20.0, 0.0]]), length_m=20.0, min_clearance_m=1.0)
    return build_lanes(graph, agent_diameter_m=0.5, navigation_error_m=0.25, segment_length_m=2.0)


def test_occupancy_and_windows_are_recorded(tmp_path: Path) -> None:
    lanes = _lanes()
    forward = lanes.lanes["A-B/0"].segment_ids
    table = OccupancyTable()
    table.reserve_plan("r1", "p1", [(forward[0], 0.0, 2.0), (forward[1], 2.0, 4.0), ("j:B", 4.0, math.inf)])
    states = segment_states(lanes, table, 1.0, horizon_s=2.0)
    assert states[forward[0]] == 2 and states[forward[1]] == 1 and states["j:B"] == 0
    path = tmp_path / "traffic.rrd"
    rec = rr.RecordingStream("corridor-test", recording_id="traffic")
    rec.save(str(path))
    log_lanes(rec, lanes)
    for t_s in (0.0, 1.0, 3.0, 5.0):
        log_occupancy(rec, lanes, table, t_s=t_s)
    log_reserved_windows(rec, lanes, table.reservations(), horizon_s=10.0)
    rec.flush()
    rec.disconnect()
    paths = entity_paths(path)
    assert {"world/lanes", "world/segments", "world/segments/junctions", "reservations/r1"} <= paths
    assert "sim_time" in timelines(path)
    assert scalar_series(path, "metrics/reservations") == [3.0] * 4
    assert scalar_series(path, "metrics/occupied_segments") == [1.0, 1.0, 1.0, 1.0]
