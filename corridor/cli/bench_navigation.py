"""`corridor bench navigation`: the error of navigation, determined, on explored maps (issue 14).

One row per map family × exploration budget × fleet mix, all in-process (no Zenoh; what runs is
named in each row's `ran`):

    explore   traffic.exploration.run_exploration (Table 1 configuration, --agents agents, the
              budget's steps; it stops earlier when nothing reachable is left)
    map       the 2D projection of the PF map and its quality (views, disagreement:
              traffic.map_error); truly occupied cells the projection calls free ("false free")
              and how many the map-error model caught; eq-18 error |u − ū| on uncertain vs
              surely-free cells
    layout    traffic.fleet_types.build_typed_layout: one AN per type (radius + e(x) from the
              type's sonar model, on the surely-free cells), shared lanes and docks
    missions  traffic.fleet_run.run_fleet: --missions per agent by perfect agents on the same
              Dispatcher the host runs, checked by the validator; min separation margin; min
              obstacle margin per type of every executed pose against the TRUE map. An agent whose
              part of the explored AN (and lanes) has no dock to spare starts in a part that has
              one: `agents_moved_m` says how far from where exploration left it (printed as
              "started elsewhere"); one no part has room for is not placed (`agents_unplaced`),
              its missions stay undone and the row fails
    plans     per type, a far-apart pair in the explored AN planned (fast mode, the type's motion
              limits) on the explored AN and on the true map's AN: length and time, both

Families: `hall`, `rooms`, `warehouse` (built-in) and `floor` (traffic.mapgen.floor_plan with
--seed, doors of 3-5 cells: a 2-cell door at 0.5 m per cell is 1 m, narrower than the 0.86 m the
`sim` type's AN needs, so those rooms are closed to it by the model). Budgets: `few` (--few-steps)
and `full` (--full-steps, which explores each map until nothing reachable is left). Mixes: one
type (--one) and two types (--two).

A row fails when its min obstacle margin is negative, the validator finds a conflict, or missions
are left undone (stuck agents, or a layout without room for the fleet); the exit code is 1 when
any row failed. `--json`: one JSON object `{"rows": [...], "failure": ...}` on stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

from corridor.cli.main import UsageError

FAMILIES = ("hall", "rooms", "floor", "warehouse")
BUDGETS = ("few", "full")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--families", default=",".join(FAMILIES), help="map families, comma-separated")
    parser.add_argument("--budgets", default=",".join(BUDGETS), help="exploration budgets: few, full")
    parser.add_argument("--few-steps", type=int, default=20, help="move rounds of the `few` budget")
    parser.add_argument("--full-steps", type=int, default=300, help="move rounds of the `full` budget (cap)")
    parser.add_argument("--one", default="sim:6", help="the one-type mix")
    parser.add_argument("--two", default="small:4,large:2", help="the two-type mix")
    parser.add_argument("--missions", type=int, default=2, help="missions per agent")
    parser.add_argument("--seed", type=int, default=0, help="seed of exploration, missions and the floor plan")
    parser.add_argument("--agent-types", default=None, help="agent-type file (.yaml/.json) beside the built-ins")
    parser.add_argument("--no-map-error", action="store_true", help="take the projected free space as surely free")
    parser.add_argument(
        "--map-margin", choices=("error", "footprint"), default="error",
        help="keep r + e(x) (error) or only r (footprint) from cells the map knows poorly",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last stdout line")


def _workspace(family: str, seed: int) -> Any:
    from corridor.maps import load_workspace
    from corridor.traffic.mapgen import as_workspace, floor_plan

    if family == "floor":
        return as_workspace(floor_plan(seed=seed, door_cells=(3, 5)), name=f"floor-{seed}", resolution_m=0.5)
    return load_workspace(family)


def _check(args: argparse.Namespace) -> tuple[list[str], list[str], dict[str, Any], list[tuple[str, Any]]]:
    from corridor.agent_types_io import load_agent_types
    from corridor.traffic.agent_types import AgentTypeError, parse_mix

    families = [f for f in args.families.split(",") if f]
    budgets = [b for b in args.budgets.split(",") if b]
    if not families or any(f not in FAMILIES for f in families):
        raise UsageError(f"--families must name some of {', '.join(FAMILIES)}, got {args.families!r}")
    if not budgets or any(b not in BUDGETS for b in budgets):
        raise UsageError(f"--budgets must name some of {', '.join(BUDGETS)}, got {args.budgets!r}")
    if args.few_steps < 0 or args.full_steps < 0:
        raise UsageError("--few-steps and --full-steps must be >= 0")
    if args.missions < 1:
        raise UsageError(f"--missions must be >= 1, got {args.missions}")
    try:
        specs = load_agent_types(args.agent_types)
        mixes = [("one", parse_mix(args.one, known=specs)), ("two", parse_mix(args.two, known=specs))]
    except AgentTypeError as error:
        raise UsageError(str(error)) from None
    return families, budgets, specs, mixes


def _plans(layout: Any, truth_areas: dict[str, Any], specs: dict[str, Any]) -> dict[str, Any]:
    """Per type: one far-apart pair planned on the explored AN and on the true AN."""
    from corridor.traffic.roadmap import PlanningError, far_apart_pair
    from corridor.traffic.single_agent import build_planner
    from corridor.traffic.spline import SplineError

    out: dict[str, Any] = {}
    for name, an in layout.areas.items():
        start, goal = far_apart_pair(an)
        row: dict[str, Any] = {"start": [round(v, 2) for v in start], "goal": [round(v, 2) for v in goal]}
        for label, area in (("explored", an), ("true", truth_areas[name])):
            try:
                planned = build_planner(area, limits=specs[name].motion).plan(start, goal, mode="fast")
            except (PlanningError, SplineError) as error:
                row[label] = {"error": str(error)[:200]}
                continue
            report = planned.report
            row[label] = {"length_m": round(report.length_m, 2), "execution_time_s": round(report.execution_time_s, 2)}
        explored, true = row.get("explored", {}), row.get("true", {})
        if "length_m" in explored and "length_m" in true and true["length_m"] > 0:
            row["length_ratio"] = round(explored["length_m"] / true["length_m"], 3)
        out[name] = row
    return out


def _row(
    family: str, workspace: Any, budget: str, steps: int, mix_label: str, mix: Any, specs: dict[str, Any],
    args: argparse.Namespace,
) -> dict[str, Any]:  # fmt: skip
    import numpy as np

    from corridor.traffic.exploration import ExplorationConfig, run_exploration
    from corridor.traffic.fleet_run import run_fleet
    from corridor.traffic.fleet_types import build_typed_layout
    from corridor.traffic.map_error import MapErrorModel, map_quality
    from corridor.traffic.navarea import NavigationAreaError, areas_per_type
    from corridor.traffic.pfmap import project_free, true_pf

    started = time.perf_counter()
    config = ExplorationConfig(n_agents=mix.n_agents, steps=steps, seed=args.seed)
    result = run_exploration(workspace, config)
    snapshot = result.snapshot
    pf = config.pf
    grid = project_free(snapshot, threshold=pf.free_threshold, obstacle_share_max=pf.obstacle_share_max)
    quality = None
    if not args.no_map_error:
        quality = map_quality(
            visited=snapshot.visited, obstacle_evidence=snapshot.obstacle_evidence, eta=pf.eta,
            radius_cells=pf.association_radius_cells,
        )  # fmt: skip
    row: dict[str, Any] = {
        "family": family, "map": workspace.name, "budget": budget, "mix": mix_label,
        "types": dict(mix.counts), "steps": result.move_rounds, "finished_by": result.finished_by,
        "coverage": round(result.metrics.coverage, 4), "free_space_iou": round(result.metrics.free_space_iou, 4),
        "pf_rms_error": round(result.metrics.pf_rms_error, 4),
        "ran": "in-process: run_exploration, build_typed_layout, run_fleet (perfect agents), fast plans",
    }  # fmt: skip
    free = grid == 1
    false_free = free & workspace.occupied
    row["false_free_cells"] = int(false_free.sum())
    type_specs = [specs[name] for name in mix.type_names]
    try:
        layout = build_typed_layout(
            grid, resolution_m=workspace.resolution_m, specs=type_specs, n_agents=mix.n_agents, quality=quality,
            model=MapErrorModel(margin=args.map_margin), planners=False,
        )  # fmt: skip
    except (ValueError, NavigationAreaError) as layout_error:
        row.update(failure=f"layout: {layout_error}", wall_s=round(time.perf_counter() - started, 2))
        return row
    uncertain = free & (layout.grid != 1)
    row["false_free_caught"] = int((false_free & uncertain).sum())
    truth = true_pf(workspace, config.sonar, pf)
    error = np.abs(snapshot.u.astype(np.float64) - truth)
    for label, cells in (
        ("uncertain", uncertain & workspace.free),
        ("surely_free", free & ~uncertain & workspace.free),
    ):
        values = error[cells & np.isfinite(error)]
        row[f"eq18_abs_error_{label}"] = round(float(values.mean()), 3) if values.size else None
    row["an_m2"] = {name: round(an.area_m2, 1) for name, an in layout.areas.items()}
    row["an_parts"] = {name: len(a.components) for name, a in layout.accessibility.items()}
    row["narrow_gaps"] = {name: len(a.narrow_gaps) for name, a in layout.accessibility.items()}
    row["shrink"] = {name: report.as_dict() for name, report in layout.shrink.items()}
    row["lane_width_m"] = round(layout.lanes.lane_width_m, 3)
    row["lane_error_m"] = round(layout.lane_error_m, 3)
    row["docks"] = len(layout.docks)
    row["segments"] = len(layout.lanes.segments)
    ids = [f"r{i + 1}" for i in range(mix.n_agents)]
    type_of = mix.assign(ids)
    positions = {a: (result.trajectories[a][-1].x_m, result.trajectories[a][-1].y_m) for a in ids}
    run = run_fleet(
        layout, type_of=type_of, positions=positions, missions_per_agent=args.missions, seed=args.seed,
        truth=workspace,
    )  # fmt: skip
    assert run.obstacle is not None
    per_type = run.obstacle.per_type_m
    row.update(
        missions=run.missions, missions_completed=run.missions_completed, conflicts=run.conflicts,
        min_separation_margin_m=_finite(run.min_separation_margin_m),
        min_obstacle_margin_m={name: _finite(per_type.get(name, math.inf)) for name in mix.type_names},
        agents_stuck=list(run.agents_stuck), replans=run.replans,
        agents_moved_m={a: round(d, 2) for a, d in run.moved_m.items()}, agents_unplaced=list(run.unplaced),
    )  # fmt: skip
    truth_areas = areas_per_type(
        ~workspace.occupied, resolution_m=workspace.resolution_m,
        agent_types=tuple(spec.navigation_type() for spec in type_specs),
    )  # fmt: skip
    row["plans"] = _plans(layout, truth_areas, specs)
    row["failure"] = run.failure
    row["wall_s"] = round(time.perf_counter() - started, 2)
    return row


def _finite(value: float) -> float | None:
    return round(value, 3) if math.isfinite(value) else None


def _moved(row: dict[str, Any]) -> str:
    return " ".join(f"{a}@{d}m" for a, d in row.get("agents_moved_m", {}).items())


def _print_row(row: dict[str, Any]) -> None:
    head = f"{row['family']:<9} {row['budget']:<4} {row['mix']:<3} steps {row['steps']:>3} cov {row['coverage']:.3f}"
    if "an_m2" not in row:
        print(f"{head}  FAILED {row['failure']}", file=sys.stderr)
        return
    an = " ".join(f"{k}={v:.0f}" for k, v in row["an_m2"].items())
    margins = " ".join(f"{k}={v}" for k, v in row["min_obstacle_margin_m"].items())
    plans = " ".join(
        f"{k}={p.get('explored', {}).get('length_m', '-')}/{p.get('true', {}).get('length_m', '-')}"
        for k, p in row["plans"].items()
    )
    print(
        f"{head}  AN m² {an} ({sum(row['an_parts'].values())} parts)  docks {row['docks']}"
        f"  missions {row['missions_completed']}/{row['missions']}  conflicts {row['conflicts']}"
        f"  sep {row['min_separation_margin_m']}  obstacle {margins}  path m explored/true {plans}"
        + (f"  started elsewhere {moved}" if (moved := _moved(row)) else "")
        + (f"  FAILED {row['failure']}" if row["failure"] else ""),
        file=sys.stderr,
    )


def run(args: argparse.Namespace) -> int:
    families, budgets, specs, mixes = _check(args)
    rows: list[dict[str, Any]] = []
    for family in families:
        workspace = _workspace(family, args.seed)
        for budget in budgets:
            steps = args.few_steps if budget == "few" else args.full_steps
            for mix_label, mix in mixes:
                row = _row(family, workspace, budget, steps, mix_label, mix, specs, args)
                _print_row(row)
                rows.append(row)
    failed = [f"{r['family']}/{r['budget']}/{r['mix']}: {r['failure']}" for r in rows if r.get("failure")]
    summary = {"rows": rows, "failure": "; ".join(failed) if failed else None}
    print(f"{len(rows)} rows, {len(failed)} failed", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    return 1 if failed else 0
