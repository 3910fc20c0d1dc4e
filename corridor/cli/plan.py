"""`corridor plan`: single-agent safe and fast paths on a known map (paper §3.1-3.2, Tables 2-3).

Loads the map (a built-in name or a map file), builds the area of navigation for one agent type,
the safe (centreline) and/or fast (visibility) roadmap, plans from --start to --goal (metres in the
map frame: the map's lower-left corner is at its `origin`, (0, 0) unless a map_server YAML says
otherwise, y up; default: a far-apart pair in the largest accessible component), fits the timed
C² splines under the paper's motion limits, and prints one row per path:
nodes, length, execution time, complexity (Cf), least clearance. `--json` makes the last stdout line
one JSON object `{"safe": {...}, "fast": {...}}` with the modes asked for. `--record F.rrd` writes
the map, AN, roadmaps, routes, splines and clearance to a Rerun file; `--out F.json` the paths
(waypoints, the timed spline sampled every --sample-step s, the frame, the limits), `--csv F.csv`
the samples as rows.

Exit codes: 0 ok; 2 bad input — a map that does not load, a malformed point, a start or goal
outside the AN or unreachable — with one line on stderr naming what.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from pathlib import Path
from typing import Any

MODES = ("safe", "fast", "both")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", default="hall", help="built-in map name or a .png/.bmp/.yaml/.map path (hall)")
    parser.add_argument("--resolution", type=float, default=None, help="metres per cell (image maps; overrides)")
    parser.add_argument("--start", default=None, help="start x,y in metres (default: far-apart pair)")
    parser.add_argument("--goal", default=None, help="goal x,y in metres (default: far-apart pair)")
    parser.add_argument("--mode", choices=MODES, default="both", help="which path(s) to plan (both)")
    parser.add_argument("--agent-radius", type=float, default=None, help="robot radius in metres (0.4)")
    parser.add_argument("--v-max", type=float, default=3.0, help="max velocity m/s (Tables 2-3: 3)")
    parser.add_argument("--accel", type=float, default=1.0, help="acceleration m/s² (1)")
    parser.add_argument("--decel", type=float, default=1.0, help="deceleration m/s² (1)")
    parser.add_argument("--turn-time", type=float, default=1.0, help="seconds per orientation change (1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last stdout line")
    parser.add_argument("--record", type=Path, default=None, help="write a Rerun recording (.rrd)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write the paths as JSON: waypoints, the timed spline sampled, the frame (default: %(default)s)",
    )
    parser.add_argument(
        "--csv", type=Path, default=None, help="write the sampled splines as CSV (map frame) (default: %(default)s)"
    )
    parser.add_argument(
        "--sample-step",
        type=float,
        default=0.1,
        help="seconds between spline samples in --out/--csv (default: %(default)s)",
    )
    parser.add_argument(
        "--state", type=Path, default=None,
        help="a host state directory: plan on the AN of the map the host explored, beside the true --map",
    )  # fmt: skip
    parser.add_argument("--type", default=None, help="agent type (built-in or from --agent-types): its radius and e(x)")
    parser.add_argument("--agent-types", type=Path, default=None, help="agent-type file (.yaml/.json)")


def parse_point(text: str, *, label: str) -> tuple[float, float]:
    from corridor.cli.main import UsageError

    parts = text.replace(" ", "").split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        x, y = float(parts[0]), float(parts[1])
    except ValueError:
        raise UsageError(f"--{label} must be x,y in metres (e.g. 3.5,2), got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise UsageError(f"--{label} must be finite, got {text!r}")
    return x, y


def _positive(value: float | None, flag: str, *, allow_zero: bool = False) -> None:
    from corridor.cli.main import UsageError

    if value is None:
        return
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise UsageError(f"{flag} must be {'>= 0' if allow_zero else 'positive'}, got {value}")


def run(args: argparse.Namespace) -> int:
    from corridor.cli.main import UsageError
    from corridor.maps import load_workspace
    from corridor.traffic.navarea import AgentType, NavigationAreaError, area_from_workspace
    from corridor.traffic.roadmap import (
        PlanningError,
        build_fast_roadmap,
        build_safe_roadmap,
        far_apart_pair,
        plan_fast,
        plan_safe,
    )
    from corridor.traffic.spline import MotionLimits, SplineError, fit_spline
    from corridor.traffic.world import WorkspaceError

    if args.record is not None:
        from corridor.cli.checks import check_output_file

        check_output_file(args.record, flag="--record", suffix=".rrd")
    _positive(args.resolution, "--resolution")
    _positive(args.agent_radius, "--agent-radius")
    _positive(args.v_max, "--v-max")
    _positive(args.accel, "--accel")
    _positive(args.decel, "--decel")
    _positive(args.turn_time, "--turn-time", allow_zero=True)
    _positive(args.sample_step, "--sample-step")
    for flag, target in (("--out", args.out), ("--csv", args.csv)):
        if target is not None:
            from corridor.cli.checks import check_output_file

            check_output_file(target, flag=flag)
    try:
        workspace = load_workspace(args.map, resolution_m=args.resolution)
    except WorkspaceError as error:
        raise UsageError(str(error)) from None
    from corridor.cli.common import note_default_resolution

    note_default_resolution(args.map, args.resolution)
    spec = _agent_spec(args)
    if args.state is not None:
        from corridor.cli.plan_explored import run_explored

        return run_explored(
            args, workspace=workspace, spec=spec, modes=("safe", "fast") if args.mode == "both" else (args.mode,),
            limits=MotionLimits(v_max_mps=args.v_max, accel_mps2=args.accel, decel_mps2=args.decel,
                                turn_time_s=args.turn_time),
            start=parse_point(args.start, label="start") if args.start is not None else None,
            goal=parse_point(args.goal, label="goal") if args.goal is not None else None,
        )  # fmt: skip
    if args.type is not None:
        agent_type = spec.navigation_type()
    else:
        agent_type = AgentType() if args.agent_radius is None else AgentType(radius_m=args.agent_radius)
    try:
        an = area_from_workspace(workspace, agent_type)
    except NavigationAreaError as error:
        raise UsageError(f"map {workspace.name!r}: {error}") from None
    # --start/--goal are in the map frame (the map's origin applies); planning runs in the grid frame.
    start = workspace.from_map(*parse_point(args.start, label="start")) if args.start is not None else None
    goal = workspace.from_map(*parse_point(args.goal, label="goal")) if args.goal is not None else None
    if start is None or goal is None:
        pair = far_apart_pair(an)
        if start is None and goal is None:
            start, goal = pair
        elif start is None:
            start = _farthest(pair, goal)
        else:
            goal = _farthest(pair, start)
    assert start is not None and goal is not None
    modes = ("safe", "fast") if args.mode == "both" else (args.mode,)
    limits = MotionLimits(
        v_max_mps=args.v_max, accel_mps2=args.accel, decel_mps2=args.decel, turn_time_s=args.turn_time
    )
    safe_roadmap = build_safe_roadmap(an)  # the fast roadmap borrows its narrow passages
    fast_roadmap = build_fast_roadmap(an, safe_roadmap=safe_roadmap) if "fast" in modes else None
    routes = []
    paths = []
    try:
        for mode in modes:
            if mode == "safe":
                route = plan_safe(an, safe_roadmap, start, goal)
            else:
                assert fast_roadmap is not None
                route = plan_fast(an, fast_roadmap, start, goal)
            routes.append(route)
            paths.append(fit_spline(route, an, limits))
    except PlanningError as error:
        raise UsageError(str(error)) from None
    except SplineError as error:
        print(f"corridor plan: {error}", file=sys.stderr)
        return 1
    summary: dict[str, Any] = {}
    for route, path in zip(routes, paths, strict=True):
        report = path.report
        summary[route.mode] = {
            "nodes": report.nodes,
            "length_m": round(report.length_m, 3),
            "execution_time_s": round(report.execution_time_s, 3),
            "complexity": round(report.complexity, 3),
            "min_clearance_m": round(report.min_clearance_m, 3),
            # null: the C² spline; "dense_knots" / "polyline" (C⁰, stops at every vertex): the
            # fallbacks of fit_spline when no regular spline stayed inside the AN.
            "fallback": path.fallback or None,
        }
    recording = None
    if args.record is not None:
        shown = safe_roadmap if "safe" in modes else None
        from corridor.host.record_planning import save_planning

        recording = save_planning(
            args.record,
            an,
            safe_roadmap=shown,
            fast_roadmap=fast_roadmap,
            routes=routes,
            paths=paths,
            workspace=workspace,
        )
    if args.out is not None or args.csv is not None:
        _write_paths(args, workspace, start, goal, routes, paths, summary, limits)
    with contextlib.redirect_stdout(sys.stderr if args.json else sys.stdout):  # --json: stdout is JSON only
        _print_table(workspace.name, an, workspace.to_map(*start), workspace.to_map(*goal), summary, limits, recording)
    if args.json:
        print(json.dumps(summary))
    return 0


def _write_paths(
    args: argparse.Namespace,
    workspace: Any,
    start: tuple[float, float],
    goal: tuple[float, float],
    routes: list[Any],
    paths: list[Any],
    summary: dict[str, Any],
    limits: Any,
) -> None:
    """--out (JSON) and --csv: every path in the map frame."""
    import numpy as np

    from corridor.cli.main import UsageError
    from corridor.export import ExportError, write_csv, write_json
    from corridor.traffic.formats import plan_csv_rows, plan_document

    entries = []
    for route, path in zip(routes, paths, strict=True):
        times = np.append(np.arange(0.0, path.duration_s, args.sample_step), path.duration_s)
        sample = path.sample(times)
        entries.append({
            "mode": route.mode, "report": summary[route.mode], "waypoints_m": route.waypoints_m,
            "samples": {"t": times, "x": sample.positions_m[:, 0], "y": sample.positions_m[:, 1],
                        "vx": sample.velocities_mps[:, 0], "vy": sample.velocities_mps[:, 1]},
        })  # fmt: skip
    document = plan_document(
        map_name=workspace.name, resolution_m=workspace.resolution_m, origin_m=workspace.origin_m,
        start_m=workspace.to_map(*start), goal_m=workspace.to_map(*goal), paths=entries,
        limits={"v_max_mps": limits.v_max_mps, "accel_mps2": limits.accel_mps2, "decel_mps2": limits.decel_mps2,
                "turn_time_s": limits.turn_time_s},
    )  # fmt: skip
    try:
        if args.out is not None:
            write_json(args.out, document)
        if args.csv is not None:
            write_csv(args.csv, plan_csv_rows(document))
    except ExportError as error:
        raise UsageError(str(error)) from None


def _agent_spec(args: argparse.Namespace) -> Any:
    """The --type (default `sim`) from the built-in types and --agent-types; UsageError if unknown."""
    from dataclasses import replace

    from corridor.agent_types_io import load_agent_types
    from corridor.cli.main import UsageError
    from corridor.traffic.agent_types import AgentTypeError

    try:
        specs = load_agent_types(args.agent_types)
    except AgentTypeError as error:
        raise UsageError(str(error)) from None
    name = "sim" if args.type is None else args.type
    if name not in specs:
        raise UsageError(f"--type {name!r} is not a known agent type ({', '.join(sorted(specs))})")
    spec = specs[name]
    if args.agent_radius is not None:
        try:
            spec = replace(spec, radius_m=args.agent_radius)
        except AgentTypeError as error:
            raise UsageError(str(error)) from None
    return spec


def _farthest(
    pair: tuple[tuple[float, float], tuple[float, float]], point: tuple[float, float] | None
) -> tuple[float, float]:
    assert point is not None
    return max(pair, key=lambda p: math.hypot(p[0] - point[0], p[1] - point[1]))


def _print_table(
    map_name: str,
    an: Any,
    start: tuple[float, float],
    goal: tuple[float, float],
    summary: dict[str, Any],
    limits: Any,
    recording: str | None,
) -> None:
    print(
        f"map {map_name}: agent type {an.agent_type.name!r} (radius {an.agent_type.radius_m:g} m), "
        f"AN {an.area_m2:.1f} m² in {len(an.components)} component(s)"
    )
    print(
        f"start ({start[0]:.2f}, {start[1]:.2f}) -> goal ({goal[0]:.2f}, {goal[1]:.2f}); "
        f"v_max {limits.v_max_mps:g} m/s, accel {limits.accel_mps2:g} m/s², "
        f"decel {limits.decel_mps2:g} m/s², "
        f"{limits.turn_time_s:g} s per orientation change"
    )
    header = f"{'path':<6}{'nodes':>7}{'length [m]':>13}{'time [s]':>11}{'complexity':>13}{'clearance [m]':>15}"
    print(header)
    for mode, row in summary.items():
        print(
            f"{mode:<6}{row['nodes']:>7d}{row['length_m']:>13.2f}{row['execution_time_s']:>11.2f}"
            f"{row['complexity']:>13.2f}{row['min_clearance_m']:>15.2f}"
            + (f"  (fallback: {row['fallback']})" if row["fallback"] else "")
        )
    if recording is not None:
        print(f"recording: {recording}")
