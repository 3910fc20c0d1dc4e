"""The Rerun recording as a user gets it: read back with rerun.chunk.RrdReader, blueprint included.

One `corridor up` run with missions (module fixture) is checked for the default blueprint, the
timelines of every layer, one colour per agent, junction outlines, per-plan reservations, the
fixed PF scale, the legend and the chunk count; `corridor explore` and `corridor plan` recordings
for their blueprints and map layer; a SIGKILLed recorder for a readable file.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from corridor.host.record_traffic import PALETTE, agent_colour
from corridor.host.recorder import HIDDEN, Recorder, grid_map
from corridor.traffic.pfmap import PFParams
from tests.e2e.cli import REPO, corridor
from tests.rrd import (
    archetypes,
    blueprint_value,
    blueprint_views,
    chunk_count,
    component_values,
    entity_paths,
    entity_timelines,
    hidden_entities,
)

FAST = ("--time-scale", "20", "--speed", "1.0")


def _rgba(colour: tuple[int, int, int]) -> int:
    r, g, b = colour
    return (r << 24) | (g << 16) | (b << 8) | 0xFF


@pytest.fixture(scope="module")
def up_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    record = tmp_path_factory.mktemp("up") / "demo.rrd"
    done = corridor("up", "--agents", "3", "--missions", "1", "--record", str(record), *FAST, timeout_s=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return record


def test_up_recording_has_the_default_blueprint(up_recording: Path) -> None:
    views = blueprint_views(up_recording)
    kinds = sorted(views.values())
    assert kinds.count("3D") == 1 and "2D" in kinds and "TextLog" in kinds and "TextDocument" in kinds, views
    assert kinds.count("TimeSeries") == 2, views  # map quality, counts: not one panel per scalar
    assert any(name.startswith("map") for name, kind in views.items() if kind == "3D")
    assert any(name.startswith("reservations") for name, kind in views.items() if kind == "2D")
    assert blueprint_value(up_recording, "TimePanelBlueprint:timeline") == ["sim_time"]  # it has missions
    assert set(HIDDEN) <= hidden_entities(up_recording)
    assert "world/truth" not in hidden_entities(up_recording)


def test_up_recording_layers_frames_and_timelines(up_recording: Path) -> None:
    entities = entity_paths(up_recording)
    for entity in (
        "world", "world/truth", "world/pf", "world/free", "world/lanes", "world/segments", "world/segments/junctions",
        "world/docks", "world/an/sim", "world/clearance", "reservations/r1", "reservations/now", "events", "legend",
    ):  # fmt: skip
        assert entity in entities, sorted(entities)
    assert "clearance" not in entities  # under world/, not at the root
    assert entity_timelines(up_recording, "world/truth") == {"static"}
    # The explored map shows on both timelines; missions only on sim_time, exploration only on step.
    assert {"step", "sim_time"} <= entity_timelines(up_recording, "world/free")
    assert {"step", "sim_time"} <= entity_timelines(up_recording, "world/pf")
    assert "step" not in entity_timelines(up_recording, "world/segments")
    assert "step" not in entity_timelines(up_recording, "events")
    assert "sim_time" not in entity_timelines(up_recording, "metrics/coverage")
    # Reservations are logged per plan on sim_time, not once as static.
    assert entity_timelines(up_recording, "reservations/r1") == {"log_time", "sim_time"}
    # Junction zones are outlines (line strips), not points drawn as spheres.
    assert archetypes(up_recording, "world/segments/junctions") == {"LineStrips3D"}
    # A legend: annotation contexts on the classed layers, and a markdown document.
    assert "AnnotationContext" in archetypes(up_recording, "world/segments")
    assert "AnnotationContext" in archetypes(up_recording, "world/lanes")
    legend = " ".join(str(v) for v in component_values(up_recording, "legend", "TextDocument:text"))
    assert "held now" in legend and "r1" in legend
    # Not thousands of tiny chunks.
    assert chunk_count(up_recording) <= 2 * len(entities), chunk_count(up_recording)


def test_one_colour_per_agent_everywhere(up_recording: Path) -> None:
    for agent_id in ("r1", "r2", "r3"):
        expected = _rgba(agent_colour(agent_id))
        for entity in (f"world/agents/{agent_id}", f"world/agents/{agent_id}/rays", f"world/agents/{agent_id}/path",
                       f"world/agents/{agent_id}/plan", f"reservations/{agent_id}"):  # fmt: skip
            colours = set(component_values(up_recording, entity, f"{_kind(up_recording, entity)}:colors"))
            assert colours == {expected}, (entity, colours)
    assert len({agent_colour(f"r{k}") for k in range(1, len(PALETTE) + 1)}) == len(PALETTE)


def _kind(path: Path, entity: str) -> str:
    (kind,) = archetypes(path, entity) & {"Points3D", "LineStrips3D", "LineStrips2D"}
    return kind


def test_pf_colour_scale_is_fixed(tmp_path: Path) -> None:
    """The same u value gets the same grey level whatever else the map holds."""
    path = tmp_path / "pf.rrd"
    with Recorder(path, pf=PFParams(), compact=False) as recorder:
        small = np.array([[1.0, 2.0]], dtype=np.float32)
        large = np.array([[1.0, 9.0]], dtype=np.float32)
        recorder._on_step(0)
        recorder.log_pf(small)
        recorder._on_step(1)
        recorder.log_pf(large)
    blobs = component_values(path, "world/pf", "GridMap:data")
    assert len(blobs) == 2 and blobs[0][0] == blobs[1][0]  # type: ignore[index]


def test_grid_map_puts_row_zero_at_the_bottom() -> None:
    values = np.array([[1, 2], [3, 4]], dtype=np.uint8)  # row 0 (y = 0) is [1, 2]
    data = grid_map(values, 1.0).as_component_batches()
    blob = next(b for b in data if "data" in str(b.component_descriptor()))
    # GridMap images run top row first: the top row (y = 1) comes first.
    assert bytes(blob.as_arrow_array().to_pylist()[0]) == bytes([3, 4, 1, 2])


def test_explore_recording_opens_on_step(tmp_path: Path) -> None:
    record = tmp_path / "explore.rrd"
    done = corridor("explore", "--steps", "5", "--quiet", "--record", str(record))
    assert done.returncode == 0, done.stderr
    assert blueprint_value(record, "TimePanelBlueprint:timeline") == ["step"]
    assert "3D" in blueprint_views(record).values()
    assert {"world/truth", "world/pf", "world/free", "world/agents/r1/rays", "legend"} <= entity_paths(record)


def test_plan_recording_has_the_map_layer_and_a_blueprint(tmp_path: Path) -> None:
    record = tmp_path / "plan.rrd"
    done = corridor("plan", "--record", str(record))
    assert done.returncode == 0, done.stderr
    assert {"world/truth", "world/an/default", "world/plan/safe/spline", "world/clearance"} <= entity_paths(record)
    views = blueprint_views(record)
    assert "3D" in views.values() and sum(1 for k in views.values() if k == "TimeSeries") == 2, views
    assert "world/plan" not in hidden_entities(record)


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from corridor.host.recorder import Recorder
    from corridor.traffic.world import hall
    recorder = Recorder(sys.argv[1])
    recorder.log_truth(hall())
    for step in range(5):
        recorder._on_step(step)
        recorder.log_metrics({"coverage": step / 10})
        recorder.log_pf(np.zeros((64, 96), dtype=np.float32))
    recorder.rec.flush()
    print("logged", flush=True)
    time.sleep(600)
    """
)


def test_a_killed_recorder_leaves_a_readable_file(tmp_path: Path) -> None:
    record = tmp_path / "killed.rrd"
    with subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, str(record)], cwd=REPO, stdout=subprocess.PIPE, text=True
    ) as writer:
        try:
            assert writer.stdout is not None and writer.stdout.readline().strip() == "logged"
        finally:
            writer.send_signal(signal.SIGKILL)
            writer.wait(timeout=30)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "RRD file has no footer": expected after SIGKILL
        entities = entity_paths(record)
        assert {"world/truth", "world/pf", "metrics/coverage"} <= entities
        assert blueprint_views(record)
    repaired = tmp_path / "repaired.rrd"
    rerun = Path(sys.executable).with_name("rerun")
    fixed = subprocess.run([str(rerun), "rrd", "optimize", str(record), "-o", str(repaired)], capture_output=True)
    assert fixed.returncode == 0, fixed.stderr[-2000:]
    verify = subprocess.run([str(rerun), "rrd", "verify", str(repaired)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr[-2000:]


def test_a_closed_recording_verifies(up_recording: Path) -> None:
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run([str(rerun), "rrd", "verify", str(up_recording)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr[-2000:]


def test_live_serve_listens_on_loopback(tmp_path: Path) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    recorder = Recorder(None, serve_port=port)
    try:
        assert recorder.serve_uri is not None and str(port) in recorder.serve_uri
        deadline = time.monotonic() + 10
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the live recording server does not listen"
                time.sleep(0.2)
    finally:
        recorder.close()


@pytest.mark.parametrize(
    "flags",
    [("--rerun-serve", "0"), ("--rerun-serve", "70000"), ("--rerun-connect", "http://127.0.0.1:9876"),
     ("--record", "out.txt")],
)  # fmt: skip
def test_bad_live_recording_flags_are_usage_errors(flags: tuple[str, ...]) -> None:
    done = corridor("up", "--agents", "1", "--missions", "0", *flags)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().startswith("corridor up: error:")
