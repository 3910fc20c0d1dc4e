"""A long run's recording rotates its files (host.record_sinks): real Recorders write real files
on a layout of every seeded map family, read back with rerun's own reader (`RrdReader`) and
checked by `rerun rrd verify`.

Each rotated file must open on its own: the blueprint, the static map and layout (truth, AN,
roadmap, lanes, docks, legend) and the latest explored map, then its own stretch of the time
series; together the files hold every tick, in order, none lost. `keep` deletes the oldest; a
second run on the same name continues the numbering instead of overwriting.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

import corridor.host.recorder as recorder_module
from corridor.host.record_sinks import recording_files, rerun_cli, rotated_path
from corridor.host.recorder import Recorder, Rotation
from corridor.traffic.pfmap import PFParams
from tests.e2e.service_recording import LAYOUT_ENTITIES, SITES, run_service
from tests.rrd import blueprint_views, entity_paths, entity_timelines, scalar_series


@pytest.fixture(autouse=True)
def flush_at_every_tick(monkeypatch: pytest.MonkeyPatch) -> None:
    """The recorder flushes (and so checks rotation) at every tick, not every 2 wall seconds."""
    monkeypatch.setattr(recorder_module, "FLUSH_EVERY_S", 0.0)


def verify(path: Path) -> None:
    binary = rerun_cli()
    assert binary is not None
    done = subprocess.run([binary, "rrd", "verify", str(path)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, (path, done.stderr[-2000:])


@pytest.mark.parametrize("family", sorted(SITES))
def test_every_rotated_file_holds_the_layout_and_its_own_series(tmp_path: Path, family: str) -> None:
    base = tmp_path / "host.rrd"
    ticks = 40
    with Recorder(base, pf=PFParams(), timeline="sim_time", rotation=Rotation(max_bytes=1)) as recorder:
        run_service(recorder, family, ticks)
    files = [Path(f) for f in recorder.files]
    assert len(files) >= 3, files  # 1 byte: a new file as soon as one holds more than its copied start
    assert files == [rotated_path(base, i) for i in range(len(files))]
    assert files[1].name == "host.0001.rrd" and recording_files(base) == files
    seen: list[float] = []
    for k, path in enumerate(files):
        verify(path)  # footer written, compacted, readable
        entities = entity_paths(path)
        assert LAYOUT_ENTITIES <= entities, (path.name, LAYOUT_ENTITIES - entities)
        assert {"world/pf", "world/agents/r1", "world/segments", "metrics/tick"} <= entities, path.name
        assert entity_timelines(path, "world/truth") == {"static"} and entity_timelines(path, "world/lanes") == {
            "static"
        }
        assert "3D" in blueprint_views(path).values(), path.name
        ticks_here = scalar_series(path, "metrics/tick")
        assert ticks_here == sorted(ticks_here) and ticks_here, (path.name, ticks_here)
        if k > 0:  # the file starts with the latest value before it, then goes on
            assert ticks_here[0] == seen[-1], (path.name, ticks_here[:3], seen[-1])
        if k < len(files) - 1:  # rotated because it holds new data (the last may be opened at the very end)
            assert len(ticks_here) >= (1 if k == 0 else 2), (path.name, ticks_here)
        seen.extend(ticks_here if k == 0 else ticks_here[1:])
    assert seen == [float(k) for k in range(ticks)]  # every tick once, in order: nothing lost
    # one recording id: the viewer pools files of one recording id into one recording
    assert len({entry.recording_id for path in files for entry in RrdReader(str(path)).recordings()}) == 1


def test_keep_deletes_the_oldest_files_and_time_rotates(tmp_path: Path) -> None:
    base = tmp_path / "service.rrd"
    rotation = Rotation(max_age_s=0.15, keep=2)
    with Recorder(base, pf=PFParams(), timeline="sim_time", rotation=rotation, compact=False) as recorder:
        run_service(recorder, "cave", 12, pause_s=0.1)
    written = [Path(f) for f in recorder.files]
    assert len(written) >= 4, written
    remaining = recording_files(base)
    assert remaining == written[-2:]
    assert sorted(recorder.rec.deleted) == sorted(written[:-2])
    assert not any(p.exists() for p in written[:-2])
    for path in remaining:
        assert LAYOUT_ENTITIES <= entity_paths(path), path.name
        assert scalar_series(path, "metrics/tick"), path.name
    assert scalar_series(remaining[-1], "metrics/tick")[-1] == 11.0


def test_a_second_run_continues_the_set_and_overwrites_nothing(tmp_path: Path) -> None:
    base = tmp_path / "host.rrd"
    with Recorder(base, pf=PFParams(), rotation=Rotation(max_bytes=1), compact=False) as first:
        run_service(first, "random_grid", 10)
    before = {p: p.read_bytes() for p in recording_files(base)}
    assert len(before) >= 2
    with Recorder(base, pf=PFParams(), rotation=Rotation(max_bytes=1), compact=False) as second:
        run_service(second, "random_grid", 6)
    assert Path(second.files[0]) == rotated_path(base, len(before))  # the next free number
    assert all(path.read_bytes() == data for path, data in before.items())
    assert LAYOUT_ENTITIES <= entity_paths(second.files[0])


def test_without_rotation_there_is_one_file(tmp_path: Path) -> None:
    base = tmp_path / "one.rrd"
    with Recorder(base, pf=PFParams(), compact=False) as recorder:
        run_service(recorder, "random_grid", 20)
    assert recorder.files == [str(base)] and recording_files(base) == [base]
    assert scalar_series(base, "metrics/tick") == [float(k) for k in range(20)]


@pytest.mark.parametrize("bad", [{"max_bytes": 0}, {"max_age_s": -1.0}, {"keep": 0}])
def test_bad_rotation_is_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        Rotation(**bad)  # type: ignore[arg-type]
