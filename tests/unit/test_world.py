"""traffic.world: every map source lands in the same frame (row 0 at the bottom, y up), and every
bad input is a WorkspaceError naming the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from corridor.maps import load_workspace
from corridor.traffic.world import WorkspaceError, builtin_names


def test_builtin_maps_are_closed_and_mostly_free() -> None:
    assert {"hall", "rooms", "warehouse"} <= set(builtin_names())
    for name in builtin_names():
        ws = load_workspace(name)
        grid = ws.occupied
        assert grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()  # walls
        assert 0.6 < ws.free.mean() < 0.95
    hall = load_workspace("hall")
    assert (hall.width_m, hall.height_m) == (48.0, 32.0)
    assert not hall.is_free_xy(20.0 * 0.5, 17.0 * 0.5)  # inside the rectangle (cells 14-26 × 12-22)
    assert hall.is_free_xy(5.0, 5.0)


def test_png_top_row_becomes_the_top_of_the_world(tmp_path: Path) -> None:
    pixels = np.full((4, 6), 255, dtype=np.uint8)
    pixels[0, 1] = 0  # dark pixel in the image's top row, second column
    Image.fromarray(pixels).save(tmp_path / "m.png")
    ws = load_workspace(tmp_path / "m.png", resolution_m=0.25)
    assert ws.occupied.shape == (4, 6) and ws.resolution_m == 0.25
    assert ws.occupied[3, 1] and ws.occupied.sum() == 1  # row 3 = top (y up)
    assert not ws.is_free_xy(1.5 * 0.25, 3.5 * 0.25)


def test_ros_map_server_thresholds(tmp_path: Path) -> None:
    pixels = np.array([[0, 254, 205], [254, 254, 254]], dtype=np.uint8)  # occupied, free, unknown
    Image.fromarray(pixels).save(tmp_path / "m.pgm")
    (tmp_path / "m.yaml").write_text(
        "image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    ws = load_workspace(tmp_path / "m.yaml")
    assert ws.resolution_m == 0.05
    # top image row is grid row 1: occupied, free, unknown (unknown is not free)
    assert ws.occupied[1].tolist() == [True, False, True]
    assert not ws.occupied[0].any()


def test_movingai_map(tmp_path: Path) -> None:
    (tmp_path / "m.map").write_text("type octile\nheight 2\nwidth 3\nmap\n.@T\n..G\n")
    ws = load_workspace(tmp_path / "m.map")
    assert ws.resolution_m == 1.0
    assert ws.occupied.tolist() == [[False, False, False], [False, True, True]]


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("nope.map", None, "does not exist"),
        ("m.txt", "x", "unknown format"),
        ("m.map", "type octile\nwidth 3\nmap\n...\n", "missing MovingAI header"),
        ("m.map", "type octile\nheight 3\nwidth 3\nmap\n...\n", "expected 3 rows of 3 cells"),
        ("m.map", "type octile\nheight 1\nwidth 2\nmap\n@@\n", "no free cell"),
        ("m.png", "not an image", "not a readable image"),
        ("m.yaml", "resolution: 0.1\n", "needs 'image' and 'resolution'"),
        ("m.yaml", "image: missing.pgm\nresolution: 0.1\n", "missing.pgm.*does not exist"),
    ],
)
def test_bad_maps_are_named_errors(tmp_path: Path, name: str, content: str | None, match: str) -> None:
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    with pytest.raises(WorkspaceError, match=match) as info:
        load_workspace(path)
    assert path.stem in str(info.value)
