"""Reading maps and scenarios from files: the I/O half of `corridor.traffic.world` and
`corridor.traffic.grid`, which stay pure (they parse text and arrays, never open a file).

Error handling: every loader raises `WorkspaceError` (maps) or `ScenarioError` (scenarios) naming
the file and what was wrong; none returns a partial map.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from corridor.traffic.grid import ScenarioError, ScenarioTask, parse_scen
from corridor.traffic.world import (
    BUILTIN_MAPS,
    IMAGE_SUFFIXES,
    BoolGrid,
    Workspace,
    WorkspaceError,
    builtin_workspace,
    parse_movingai_grid,
    workspace_from_top_first,
)

__all__ = [
    "DEFAULT_IMAGE_RESOLUTION_M", "load_image", "load_movingai", "load_ros_map", "load_workspace", "needs_resolution",
    "read_movingai_grid", "read_scen", "ros_free_cells",
]  # fmt: skip


def load_workspace(spec: str | Path, *, resolution_m: float | None = None) -> Workspace:
    """A built-in name, or a path to a PNG/BMP, PGM+YAML (give the .yaml) or MovingAI .map file.

    Error handling: raises WorkspaceError naming the file and the problem (missing file, unknown
    format, malformed header, no free cell); never returns a partial map.
    """
    text = str(spec)
    builtin = builtin_workspace(text, resolution_m=resolution_m)
    if builtin is not None:
        return builtin
    path = Path(text)
    if not path.exists():
        names = ", ".join(sorted(BUILTIN_MAPS))
        raise WorkspaceError(f"map {text!r} does not exist (not a file, and not a built-in map: {names})")
    if not path.is_file():
        raise WorkspaceError(f"map {text!r} is not a file")
    suffix = path.suffix.lower()
    if suffix == ".map":
        return load_movingai(path, resolution_m=resolution_m)
    if suffix in {".yaml", ".yml"}:
        return load_ros_map(path, resolution_m=resolution_m)
    if suffix in IMAGE_SUFFIXES or suffix == ".pgm":
        return load_image(path, resolution_m=DEFAULT_IMAGE_RESOLUTION_M if resolution_m is None else resolution_m)
    raise WorkspaceError(f"map {text!r}: unknown format {suffix!r} (use .png/.bmp, .yaml + .pgm, or .map)")


def read_movingai_grid(path: str | Path) -> BoolGrid:
    """The blocked cells of a MovingAI `.map`, **as in the file**: row 0 is the top row (y = row in
    `.scen` files), column = x. True = blocked.

    Error handling: raises WorkspaceError on a missing file or a malformed header/body.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii", errors="strict")
    except (FileNotFoundError, IsADirectoryError):
        raise WorkspaceError(f"map {str(path)!r} does not exist") from None
    except UnicodeDecodeError as error:
        raise WorkspaceError(f"map {str(path)!r}: not an ASCII MovingAI map ({error.reason})") from None
    return parse_movingai_grid(text, label=f"map {str(path)!r}")


def load_movingai(path: str | Path, *, resolution_m: float | None = None) -> Workspace:
    return workspace_from_top_first(
        Path(path).stem, read_movingai_grid(path), resolution_m=1.0 if resolution_m is None else resolution_m
    )


def _read_grey(path: Path, *, label: str) -> NDArray[np.float64]:
    """Grey levels in [0, 1] of an image file. Raises WorkspaceError starting with `label`."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("L"), dtype=np.float64) / 255.0
    except FileNotFoundError:
        raise WorkspaceError(f"{label} does not exist") from None
    except (UnidentifiedImageError, OSError) as error:
        raise WorkspaceError(f"{label}: not a readable image ({error})") from None


def load_image(path: str | Path, *, resolution_m: float, threshold: float = 0.5, negate: bool = False) -> Workspace:
    """Dark pixels (grey level below `threshold`, 0..1) are obstacles."""
    path = Path(path)
    grey = _read_grey(path, label=f"map {str(path)!r}")
    occupancy = grey if negate else 1.0 - grey
    occupied = occupancy > threshold
    return workspace_from_top_first(path.stem, occupied, resolution_m=resolution_m)


ROS_MODES = ("trinary", "scale", "raw")


def _read_pixels(path: Path, *, label: str) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """Grey levels 0..255 (top row first) and the alpha channel (0..255) when the image has one."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            alpha = None
            if image.mode in ("RGBA", "LA") or (image.mode == "P" and "transparency" in image.info):
                alpha = np.asarray(image.convert("RGBA"), dtype=np.float64)[..., 3]
            return np.asarray(image.convert("L"), dtype=np.float64), alpha
    except FileNotFoundError:
        raise WorkspaceError(f"{label} does not exist") from None
    except (UnidentifiedImageError, OSError) as error:
        raise WorkspaceError(f"{label}: not a readable image ({error})") from None


def ros_free_cells(
    pixels: NDArray[np.float64], alpha: NDArray[np.float64] | None, *, mode: str, negate: bool,
    free_thresh: float, occupied_thresh: float,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:  # fmt: skip
    """(free, occupied) cells of a map_server image as nav2's map_server reads it: in trinary and
    scale mode occupancy = (255 − v)/255 (v/255 when negated), free below `free_thresh`, occupied
    above `occupied_thresh`, unknown between (scale mode: partly occupied, and unknown where the
    alpha channel is transparent); raw mode takes v as the occupancy in percent (0 free, ≥ 100 ×
    `occupied_thresh` occupied, 255 unknown)."""
    if mode == "raw":
        free = pixels <= 100 * free_thresh
        occupied = (pixels >= 100 * occupied_thresh) & (pixels <= 100)
        return free, occupied
    occupancy = pixels / 255.0 if negate else (255.0 - pixels) / 255.0
    free = occupancy < free_thresh
    occupied = occupancy > occupied_thresh
    if mode == "scale" and alpha is not None:
        transparent = alpha < 255
        free &= ~transparent
        occupied &= ~transparent
    return free, occupied


def load_ros_map(yaml_path: str | Path, *, resolution_m: float | None = None) -> Workspace:
    """ROS map_server map: YAML metadata + PGM (or PNG) image, in the map frame of its `origin`.

    Error handling: raises WorkspaceError naming the file and the field (missing image or
    resolution, a non-numeric value, an unknown mode, a rotated origin, thresholds out of order).
    """
    import yaml

    yaml_path = Path(yaml_path)
    label = f"map {str(yaml_path)!r}"
    try:
        meta = yaml.safe_load(yaml_path.read_text())
    except yaml.YAMLError as error:
        raise WorkspaceError(f"{label}: invalid YAML ({error})") from None
    except (OSError, UnicodeDecodeError) as error:
        raise WorkspaceError(f"{label}: cannot read ({error})") from None
    if not isinstance(meta, dict) or "image" not in meta or "resolution" not in meta:
        raise WorkspaceError(f"{label}: a map_server YAML needs 'image' and 'resolution'")
    try:
        resolution = float(meta["resolution"]) if resolution_m is None else resolution_m
        occupied_thresh = float(meta.get("occupied_thresh", 0.65))
        free_thresh = float(meta.get("free_thresh", 0.196))
        negate = bool(int(meta.get("negate", 0)))
        origin = [float(v) for v in meta.get("origin", [0.0, 0.0, 0.0])]
    except (TypeError, ValueError):
        raise WorkspaceError(f"{label}: resolution/origin/thresholds/negate must be numbers") from None
    mode = str(meta.get("mode", "trinary"))
    if mode not in ROS_MODES:
        raise WorkspaceError(f"{label}: mode must be one of {', '.join(ROS_MODES)}, got {mode!r}")
    if len(origin) not in (2, 3) or not all(np.isfinite(origin)):
        raise WorkspaceError(f"{label}: origin must be [x, y, yaw] in metres and radians, got {meta.get('origin')!r}")
    if len(origin) == 3 and abs(origin[2]) > 1e-9:
        raise WorkspaceError(f"{label}: a rotated origin (yaw {origin[2]:g} rad) is not supported; use yaw 0")
    if not 0.0 <= free_thresh < occupied_thresh <= 1.0:
        raise WorkspaceError(
            f"{label}: thresholds must satisfy 0 <= free_thresh < occupied_thresh <= 1, "
            f"got free {free_thresh:g}, occupied {occupied_thresh:g}"
        )
    image_path = Path(str(meta["image"]))
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    pixels, alpha = _read_pixels(image_path, label=f"{label}: image {str(image_path)!r}")
    free, _ = ros_free_cells(
        pixels, alpha, mode=mode, negate=negate, free_thresh=free_thresh, occupied_thresh=occupied_thresh
    )
    return workspace_from_top_first(yaml_path.stem, ~free, resolution_m=resolution, origin_m=(origin[0], origin[1]))


def needs_resolution(spec: str | Path) -> bool:
    """True for image maps, which carry no scale: without --resolution they are read at
    DEFAULT_IMAGE_RESOLUTION_M (and the CLI says so on stderr)."""
    return Path(str(spec)).suffix.lower() in IMAGE_SUFFIXES | {".pgm"}


DEFAULT_IMAGE_RESOLUTION_M = 1.0


def read_scen(path: str | Path) -> list[ScenarioTask]:
    """All tasks of a MovingAI `.scen` file; see `corridor.traffic.grid.parse_scen`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"scenario {str(path)!r} does not exist") from None
    except (UnicodeDecodeError, IsADirectoryError) as error:
        raise ScenarioError(f"scenario {str(path)!r}: not a text file ({error})") from None
    return parse_scen(text, label=f"scenario {str(path)!r}")
