"""Writing maps, lanes and paths in the formats of the field (the I/O half of
`corridor.traffic.formats`, which builds the documents).

    write_ros_map(path.yaml, grid, resolution_m=, origin_m=)   ROS map_server YAML + trinary PGM
    write_nav_graph(path.yaml, lanes, docks, origin_m=, name=)  Open-RMF nav graph YAML
    write_geojson(path.geojson, lanes, docks, origin_m=)        GeoJSON FeatureCollection
    write_json(path, document), write_csv(path, rows)

Every writer creates the parent directory, writes to a temporary file next to the target and
renames it, so a failed write never leaves half a file; an unwritable path raises `ExportError`
naming it.
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.formats import lanes_geojson, nav_graph, pgm_bytes, ros_map_image, ros_map_metadata
from corridor.traffic.lanes import LaneGraph

__all__ = ["ExportError", "write_csv", "write_geojson", "write_json", "write_nav_graph", "write_ros_map"]


class ExportError(OSError):
    """A file could not be written: the message names it."""


def _write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        raise ExportError(f"cannot write {str(path)!r}: {error.strerror or error}") from None


def _yaml_text(document: Any) -> str:
    import yaml

    return str(yaml.safe_dump(document, sort_keys=False, default_flow_style=None, width=120))


def write_ros_map(
    yaml_path: str | Path, grid: NDArray[np.int8] | NDArray[np.bool_], *, resolution_m: float,
    origin_m: tuple[float, float],
) -> tuple[Path, Path]:  # fmt: skip
    """A map_server map: `<name>.pgm` beside `<name>.yaml`; returns both paths."""
    yaml_path = Path(yaml_path)
    if yaml_path.suffix.lower() not in {".yaml", ".yml"}:
        raise ExportError(f"a ROS map is saved as .yaml (+ .pgm), got {str(yaml_path)!r}")
    pgm_path = yaml_path.with_suffix(".pgm")
    _write_bytes(pgm_path, pgm_bytes(ros_map_image(grid), comment="corridor map (map_server trinary)"))
    meta = ros_map_metadata(pgm_path.name, resolution_m=resolution_m, origin_m=origin_m)
    _write_bytes(yaml_path, _yaml_text(meta).encode())
    return yaml_path, pgm_path


def write_nav_graph(
    path: str | Path, lanes: LaneGraph, docks: Iterable[str], *, origin_m: tuple[float, float], name: str
) -> Path:
    path = Path(path)
    document = nav_graph(lanes, docks, origin_m=origin_m, building_name=name)
    _write_bytes(path, _yaml_text(document).encode())
    return path


def write_geojson(path: str | Path, lanes: LaneGraph, docks: Iterable[str], *, origin_m: tuple[float, float]) -> Path:
    path = Path(path)
    _write_bytes(path, json.dumps(lanes_geojson(lanes, docks, origin_m=origin_m)).encode())
    return path


def write_json(path: str | Path, document: Any) -> Path:
    path = Path(path)
    _write_bytes(path, (json.dumps(document, indent=1) + "\n").encode())
    return path


def write_csv(path: str | Path, rows: Sequence[Sequence[Any]]) -> Path:
    path = Path(path)
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(rows)
    _write_bytes(path, buffer.getvalue().encode())
    return path
