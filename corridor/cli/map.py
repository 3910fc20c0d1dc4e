"""`corridor map`: maps and lanes out, in the formats of the field (all in the map frame).

    corridor map save OUT.yaml --state DIR [--map M]      the map explored by `host`/`up --state DIR`
                                                        as a ROS map_server YAML + trinary PGM
    corridor map lanes --map M [--state DIR] [--agents N] --nav-graph F.yaml --geojson F.geojson
                                                        the lanes, segments and docks the host lays
                                                        out (on the explored map of DIR, else on
                                                        the map itself) as an Open-RMF nav graph
                                                        and as GeoJSON

`corridor plan --map OUT.yaml` reads a saved map back to the same area of navigation;
`corridor explore --save-map OUT.yaml` saves the map an in-process exploration built.
Frame: map frame = grid coordinates + the map's origin (a map_server YAML's `origin`, else 0, 0).
Exit codes: 0 written; 2 bad input (a missing state, a map that does not load, an unwritable path).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from corridor.cli.main import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="map_command", required=True, metavar="ACTION")
    save = sub.add_parser("save", help="the explored map of a host state as ROS map_server YAML + PGM")
    save.add_argument("out", type=Path, help="the .yaml to write (the .pgm goes beside it)")
    save.add_argument("--state", metavar="DIR", required=True, help="the host's --state directory")
    _map_flags(save)
    lanes = sub.add_parser("lanes", help="lanes, segments and docks as an Open-RMF nav graph and GeoJSON")
    _map_flags(lanes)
    lanes.add_argument(
        "--state", metavar="DIR", default=None,
        help="lay the lanes out on the map explored in this host state (default: %(default)s: on the map itself)",
    )  # fmt: skip
    lanes.add_argument("--agents", type=int, default=6, help="fleet size the docks are for (default: %(default)s)")
    lanes.add_argument("--nav-graph", type=Path, default=None, help="Open-RMF nav graph .yaml (default: %(default)s)")
    lanes.add_argument("--geojson", type=Path, default=None, help="GeoJSON file (default: %(default)s)")
    lanes.add_argument("--json", action="store_true", help="one JSON summary as the last stdout line")


def _map_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", default="hall", help="the map the state was explored on (default: %(default)s)")
    parser.add_argument(
        "--resolution", type=float, default=None, help="metres per cell (image maps) (default: %(default)s)"
    )


def explored_grid(state_dir: str) -> Any:
    """The projection grid (1 free, 0 unknown, −1 obstacle) a host saved in its state directory."""
    from corridor.host.store import Store, StoreError

    if not (Path(state_dir) / "state.db").is_file():
        raise UsageError(f"--state {state_dir!r} holds no host state (no state.db)")
    try:
        with Store(state_dir) as store:
            grid = store.load_array("map/grid")
    except StoreError as error:
        raise UsageError(str(error)) from None
    if grid is None:
        raise UsageError(f"--state {state_dir!r}: the host saved no explored map yet (it saves it when missions start)")
    return grid


def run(args: argparse.Namespace) -> int:
    from corridor.cli.common import load_workspace_or_exit
    from corridor.export import ExportError

    workspace = load_workspace_or_exit(args.map, args.resolution)
    try:
        if args.map_command == "save":
            return _save(args, workspace)
        return _lanes(args, workspace)
    except ExportError as error:
        raise UsageError(str(error)) from None


def _save(args: argparse.Namespace, workspace: Any) -> int:
    from corridor.export import write_ros_map

    if args.out.suffix.lower() not in {".yaml", ".yml"}:
        raise UsageError(f"the map is saved as .yaml (+ .pgm), got {str(args.out)!r}")
    grid = explored_grid(args.state)
    if grid.shape != workspace.grid_shape:
        raise UsageError(
            f"--state grid is {grid.shape}, map {workspace.name!r} is {workspace.grid_shape}: wrong --map?"
        )
    yaml_path, pgm_path = write_ros_map(
        args.out, grid, resolution_m=workspace.resolution_m, origin_m=workspace.origin_m
    )
    print(f"corridor map save: {yaml_path} + {pgm_path} ({grid.shape[1]} x {grid.shape[0]} cells)")
    return 0


def _lanes(args: argparse.Namespace, workspace: Any) -> int:
    import numpy as np

    from corridor.cli.common import emit_json
    from corridor.export import write_geojson, write_nav_graph
    from corridor.host.fleet import FleetConfig
    from corridor.traffic.fleet_types import build_typed_layout

    if args.nav_graph is None and args.geojson is None:
        raise UsageError("give --nav-graph F.yaml and/or --geojson F.geojson")
    if args.agents < 1:
        raise UsageError(f"--agents must be at least 1, got {args.agents}")
    grid = explored_grid(args.state) if args.state else np.where(workspace.occupied, -1, 1).astype(np.int8)
    try:
        fleet = FleetConfig()
        layout = build_typed_layout(
            grid, resolution_m=workspace.resolution_m, specs=[fleet.agent_types[fleet.default_type]],
            n_agents=args.agents, segment_length_m=fleet.segment_length_m, planners=False,
        )  # fmt: skip
    except ValueError as error:
        raise UsageError(f"map {workspace.name!r}: {error}") from None
    written: dict[str, Any] = {}
    if args.nav_graph is not None:
        written["nav_graph"] = str(
            write_nav_graph(
                args.nav_graph, layout.lanes, layout.docks, origin_m=workspace.origin_m, name=workspace.name
            )
        )
    if args.geojson is not None:
        written["geojson"] = str(write_geojson(args.geojson, layout.lanes, layout.docks, origin_m=workspace.origin_m))
    summary = {
        "map": workspace.name, "segments": len(layout.lanes.segments), "lanes": len(layout.lanes.lanes),
        "docks": len(layout.docks), "frame": "map", "origin_m": list(workspace.origin_m), **written,
    }  # fmt: skip
    print(
        f"corridor map lanes: {summary['segments']} segments, {summary['lanes']} lanes, {summary['docks']} docks -> "
        + ", ".join(written.values()),
        file=sys.stderr if args.json else sys.stdout,
    )
    if args.json:
        emit_json(summary)
    return 0
