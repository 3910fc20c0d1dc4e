"""The recording opened as a person would: Rerun's web viewer under headless Chromium.

`corridor explore --record` writes a recording of the hall; `rerun --web-viewer` serves it on
loopback (free ports), headless Chromium (software rasteriser) loads the page, and screenshots
come over the DevTools protocol until the map view shows the map (bounded: a busy 2-core machine
took up to ~3 minutes for the first frame). The accepted screenshot must show the hall where the
recording's ground truth says: dark where the truth has obstacles, light where it is free, better
than the same map flipped upside down would match; and every agent's colour. The screenshot is
kept under runs/artefacts/ and in the test's tmp dir (both printed).
"""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from PIL import Image

from corridor.host.record_traffic import agent_colour
from corridor.traffic.world import hall
from tests.e2e.cli import REPO, corridor
from tests.viewer import chromium_binary, headless_chromium, poll_screenshots, web_viewer

FIRST_FRAME_TIMEOUT_S = 300.0
AGENTS = ("r1", "r2", "r3", "r4", "r5", "r6")


def _rgb(png: bytes) -> NDArray[np.int16]:
    with Image.open(io.BytesIO(png)) as image:
        return np.asarray(image.convert("RGB"), dtype=np.int16)


def map_box(rgb: NDArray[np.int16]) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) of the hall's outer wall in the screenshot: the long dark runs."""
    dark = rgb.sum(axis=2) < 3 * 130  # obstacles: black, or grey where the translucent explored map covers them
    rows = dark.sum(axis=1)
    if rows.max() < 200:
        return None
    wall_rows = np.flatnonzero(rows > 0.6 * rows.max())
    y0, y1 = int(wall_rows.min()), int(wall_rows.max())
    if y1 - y0 < 100:
        return None
    cols = dark[y0 : y1 + 1].sum(axis=0)
    wall_cols = np.flatnonzero(cols > 0.6 * (y1 - y0))
    if len(wall_cols) < 2:
        return None
    x0, x1 = int(wall_cols.min()), int(wall_cols.max())
    return x0, y0, x1, y1


def truth_match(rgb: NDArray[np.int16], box: tuple[int, int, int, int], occupied: NDArray[np.bool_]) -> float:
    """Mean brightness at truly free cells minus at truly occupied cells (interior cells only, so
    edges do not count), sampling each cell's centre pixel. Row 0 of `occupied` is the bottom."""
    x0, y0, x1, y1 = box
    height, width = occupied.shape
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    px = np.round(x0 + (cols + 0.5) / width * (x1 - x0)).astype(int)
    py = np.round(y1 - (rows + 0.5) / height * (y1 - y0)).astype(int)
    brightness = rgb[py, px].sum(axis=2) / 3.0
    padded = np.pad(occupied, 1, constant_values=True)
    same = np.ones_like(occupied)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            same &= padded[1 + dr : 1 + dr + height, 1 + dc : 1 + dc + width] == occupied
    inner = same.copy()
    inner[[0, -1], :] = False
    inner[:, [0, -1]] = False
    return float(brightness[inner & ~occupied].mean() - brightness[inner & occupied].mean())


def colour_pixels(rgb: NDArray[np.int16], colour: tuple[int, int, int], *, tolerance: int = 30) -> int:
    return int((np.abs(rgb - np.array(colour, dtype=np.int16)).max(axis=2) <= tolerance).sum())


def shows_the_map(png: bytes) -> bool:
    rgb = _rgb(png)
    box = map_box(rgb)
    if box is None:
        return False
    x0, y0, x1, y1 = box
    aspect = (x1 - x0) / max(y1 - y0, 1)
    return abs(aspect - 1.5) < 0.15 and all(colour_pixels(rgb, agent_colour(a)) >= 10 for a in AGENTS)


def test_the_web_viewer_shows_the_map_where_the_truth_is(tmp_path: Path) -> None:
    if chromium_binary() is None:
        pytest.fail("headless Chromium is needed for this test: apt-get install -y chromium (.ci/run does this)")
    record = tmp_path / "explore.rrd"
    done = corridor("explore", "--steps", "8", "--quiet", "--record", str(record))
    assert done.returncode == 0, done.stderr
    with web_viewer(record, log_dir=tmp_path) as url, headless_chromium(log_dir=tmp_path) as ws:
        png, accepted = poll_screenshots(ws, url, shows_the_map, timeout_s=FIRST_FRAME_TIMEOUT_S)
    shot = tmp_path / "viewer-map.png"
    shot.write_bytes(png)
    artefacts = REPO / "runs" / "artefacts"
    artefacts.mkdir(parents=True, exist_ok=True)
    shutil.copy(shot, artefacts / "viewer-map.png")
    print(f"screenshot: {shot} and {artefacts / 'viewer-map.png'}")
    assert accepted, f"no frame showed the map within {FIRST_FRAME_TIMEOUT_S:.0f} s; last screenshot: {shot}"
    rgb = _rgb(png)
    box = map_box(rgb)
    assert box is not None
    occupied = hall().occupied
    match = truth_match(rgb, box, occupied)
    flipped = truth_match(rgb, box, occupied[::-1])
    assert match > 100.0, (match, box)  # obstacles dark, free space light, where the truth says
    assert match > flipped + 60.0, (match, flipped)  # and the right way up
    for agent_id in AGENTS:
        assert colour_pixels(rgb, agent_colour(agent_id)) >= 10, agent_id
