"""`corridor plan --state DIR`: Tables 2-3 on the map the host explored, beside the true map.

The host's state directory (host.store; written by `corridor host/up --state DIR` when the mission
phase starts) holds the 2D projection of its PF map (`map/grid`: 1 free, 0 unknown, −1 obstacle)
and the PF map's per-cell evidence (`pf/visited`, `pf/obstacle_evidence`). This reads them
(read-only use of the store), derives the map's quality (traffic.map_error), builds the agent
type's AN on the surely-free cells — exactly what the host plans on — and plans the same start and
goal on it and on the AN of the true map (`--map`, which must be the map the host explored: same
grid size). The difference is the cost of the error of navigation and of the map: path length and
execution time explored vs true.

Output: the usual table for the explored map, then the true map's rows; `--json` gives
`{"safe"|"fast": explored rows, "true": {...}, "an_m2": {"explored", "true"}, "shrink": {...},
"state": {...}, "failure": null}`.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from corridor.cli.main import UsageError

GRID_ARRAY = "map/grid"
VISITED_ARRAY = "pf/visited"
EVIDENCE_ARRAY = "pf/obstacle_evidence"


def load_explored(state_dir: Path) -> dict[str, Any]:
    """The arrays and metadata of a host state directory; UsageError when it holds no map."""
    import numpy as np

    from corridor.host.store import Store, StoreError

    if not (state_dir / "state.db").is_file():
        raise UsageError(f"--state {str(state_dir)!r} holds no host state (no state.db)")
    try:
        with Store(state_dir) as store:
            grid = store.load_array(GRID_ARRAY)
            visited = store.load_array(VISITED_ARRAY)
            evidence = store.load_array(EVIDENCE_ARRAY)
            meta = store.load("map") or {}
    except StoreError as error:
        raise UsageError(str(error)) from None
    if grid is None:
        raise UsageError(
            f"--state {str(state_dir)!r} holds no explored map yet (the host saves it when missions start)"
        )
    return {
        "grid": np.asarray(grid, dtype=np.int8),
        "visited": None if visited is None else np.asarray(visited, dtype=np.bool_),
        "evidence": None if evidence is None else np.asarray(evidence, dtype=np.float64),
        "steps": meta.get("steps"),
        "scans": meta.get("scans"),
    }


def _rows(planner: Any, modes: tuple[str, ...], start: Any, goal: Any) -> dict[str, Any]:
    from corridor.traffic.roadmap import PlanningError
    from corridor.traffic.spline import SplineError

    out: dict[str, Any] = {}
    for mode in modes:
        try:
            report = planner.plan(start, goal, mode=mode).report
        except (PlanningError, SplineError) as error:
            out[mode] = {"error": str(error)[:300]}
            continue
        out[mode] = {
            "nodes": report.nodes,
            "length_m": round(report.length_m, 3),
            "execution_time_s": round(report.execution_time_s, 3),
            "complexity": round(report.complexity, 3),
            "min_clearance_m": round(report.min_clearance_m, 3),
        }
    return out


def run_explored(
    args: argparse.Namespace,
    *,
    workspace: Any,
    spec: Any,
    limits: Any,
    modes: tuple[str, ...],
    start: tuple[float, float] | None,
    goal: tuple[float, float] | None,
) -> int:
    """Plan on the explored AN and on the true AN (module docstring)."""
    from corridor.traffic.map_error import map_quality, navigation_areas
    from corridor.traffic.navarea import NavigationAreaError, area_from_workspace
    from corridor.traffic.pfmap import PFParams
    from corridor.traffic.roadmap import far_apart_pair
    from corridor.traffic.single_agent import build_planner

    state = load_explored(Path(args.state))
    grid = state["grid"]
    if grid.shape != workspace.occupied.shape:
        raise UsageError(
            f"--state holds a {grid.shape[1]} x {grid.shape[0]} map, --map {args.map!r} is "
            f"{workspace.width_cells} x {workspace.height_cells}: give the map the host explored"
        )
    quality = None
    if state["visited"] is not None and state["evidence"] is not None:
        pf = PFParams()
        quality = map_quality(
            visited=state["visited"], obstacle_evidence=state["evidence"], eta=pf.eta,
            radius_cells=pf.association_radius_cells,
        )  # fmt: skip
    kind = spec.navigation_type()
    try:
        typed = navigation_areas(grid, resolution_m=workspace.resolution_m, agent_types=[kind], quality=quality)
        true_an = area_from_workspace(workspace, kind)
    except NavigationAreaError as error:
        raise UsageError(f"agent type {spec.name!r}: {error}") from None
    explored_an = typed.areas[kind.name]
    if start is None or goal is None:
        pair = far_apart_pair(explored_an)
        start = pair[0] if start is None else start
        goal = pair[1] if goal is None else goal
    if not explored_an.contains(*start) or not explored_an.contains(*goal):
        raise UsageError(f"start {start} or goal {goal} lies outside the explored area of navigation")
    explored = _rows(build_planner(explored_an, limits=limits), modes, start, goal)
    true = _rows(build_planner(true_an, limits=limits), modes, start, goal)
    shrink = typed.reports[kind.name].as_dict()
    print(
        f"map {workspace.name}, explored by the host ({state['steps']} steps, {state['scans']} scans): agent type "
        f"{spec.name!r} (radius {spec.radius_m:g} m), AN {explored_an.area_m2:.1f} m² explored, "
        f"{true_an.area_m2:.1f} m² on the true map; shrink beyond the footprint {shrink['shrink_m2']} m² "
        f"(sensing {shrink['shrink_sensing_m2']}, map error {shrink['shrink_map_m2']})"
    )
    print(f"start ({start[0]:.2f}, {start[1]:.2f}) -> goal ({goal[0]:.2f}, {goal[1]:.2f})")
    print(
        f"{'path':<6}{'map':<10}{'nodes':>7}{'length [m]':>13}{'time [s]':>11}{'complexity':>13}{'clearance [m]':>15}"
    )
    for mode in modes:
        for label, rows in (("explored", explored), ("true", true)):
            row = rows[mode]
            if "error" in row:
                print(f"{mode:<6}{label:<10}  {row['error']}")
                continue
            print(
                f"{mode:<6}{label:<10}{row['nodes']:>7d}{row['length_m']:>13.2f}{row['execution_time_s']:>11.2f}"
                f"{row['complexity']:>13.2f}{row['min_clearance_m']:>15.2f}"
            )
    failure = next(
        (f"{mode} on the explored map: {explored[mode]['error']}" for mode in modes if "error" in explored[mode]), None
    )
    if args.json:
        summary: dict[str, Any] = dict(explored)
        summary.update(
            true=true,
            an_m2={"explored": round(explored_an.area_m2, 2), "true": round(true_an.area_m2, 2)},
            shrink=shrink,
            agent_type=spec.name,
            start=[round(v, 3) for v in start],
            goal=[round(v, 3) for v in goal],
            state={"steps": state["steps"], "scans": state["scans"]},
            failure=failure,
        )
        print(
            json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in summary.items()})
        )
    return 1 if failure else 0
