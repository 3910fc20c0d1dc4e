"""`corridor bench missions`: whole seeded missions with the real host and agents, one row each.

Every row is one `corridor up` run (the host in its process, the agents in `corridor agent`
processes, all over Zenoh on loopback), for every combination of `--agents` × `--seeds` ×
`--time-scales` on `--map`, `--missions` missions per agent. With `--map-source truth` (default)
exploration is skipped (round 0 for the start poses, lanes on the true map); `explored` runs the
exploration first, as `corridor up` does by default.

Per row: map, agents, missions, time_scale, seed, missions_completed, conflicts,
min_separation_margin_m, replans, wall_s, sim_s, missions_per_sim_hour, failure. A row fails
when its run failed (`failure` not null: conflicts, negative margin, missions undone, lost or stuck
agents). Progress on stderr; `--json` prints one JSON object (`rows`, `failed_rows`) as the last
line. Exit code 1 when any row failed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from typing import Any

from corridor.cli.main import UsageError


def _ints(text: str) -> list[int]:
    """'3,6,12' or '1-10' or '1-3,7' → list of ints."""
    values: list[int] = []
    for part in text.split(","):
        lo, dash, hi = part.partition("-")
        if dash:
            values.extend(range(int(lo), int(hi) + 1))
        else:
            values.append(int(part))
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", default="hall", help="built-in map or map file (default: %(default)s)")
    parser.add_argument("--agents", default="3,6,12", help="fleet sizes, e.g. 3,6,12 (default: %(default)s)")
    parser.add_argument("--seeds", default="1-3", help="seeds, e.g. 1-10 or 1,4 (default: %(default)s)")
    parser.add_argument("--time-scales", default="10", help="time scales, e.g. 1,10,20 (default: %(default)s)")
    parser.add_argument("--missions", type=int, default=3, help="missions per agent (default: %(default)s)")
    parser.add_argument(
        "--map-source",
        choices=("explored", "truth"),
        default="truth",
        help="see `corridor host` (default: %(default)s)",
    )
    parser.add_argument("--row-timeout", type=float, default=900.0, help="wall seconds per row (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def _row(args: argparse.Namespace, agents: int, seed: int, scale: float) -> dict[str, Any]:
    command = [
        sys.executable, "-m", "corridor.cli.main", "up", "--agents", str(agents), "--missions", str(args.missions),
        "--map", args.map, "--seed", str(seed), "--time-scale", f"{scale:g}", "--map-source", args.map_source,
        "--no-record", "--json", "--mission-timeout", str(args.row_timeout),
    ]  # fmt: skip
    started = time.monotonic()
    done = subprocess.run(command, capture_output=True, text=True, timeout=args.row_timeout + 120.0, check=False)
    wall = time.monotonic() - started
    row: dict[str, Any] = {"map": args.map, "agents": agents, "missions": agents * args.missions,
                           "time_scale": scale, "seed": seed}  # fmt: skip
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if not lines:
        tail = done.stderr.strip().splitlines()[-1:] or ["no output"]
        row.update(missions_completed=0, conflicts=None, min_separation_margin_m=None, replans=None, wall_s=wall,
                   sim_s=None, missions_per_sim_hour=None, failure=f"exit {done.returncode}: {tail[0]}")  # fmt: skip
        return row
    summary = json.loads(lines[-1])
    sim_s = float(summary.get("mission_sim_s") or 0.0)
    completed = int(summary["missions_completed"])
    row.update(
        missions_completed=completed, conflicts=summary["conflicts"],
        min_separation_margin_m=summary["min_separation_margin_m"], replans=summary["replans"], wall_s=wall,
        sim_s=sim_s, missions_per_sim_hour=completed / sim_s * 3600.0 if sim_s > 0 else None,
        failure=summary["failure"],
    )  # fmt: skip
    return row


def run(args: argparse.Namespace) -> int:
    try:
        fleet_sizes, seeds = _ints(args.agents), _ints(args.seeds)
        scales = [float(v) for v in args.time_scales.split(",")]
    except ValueError:
        raise UsageError("--agents/--seeds: comma lists of integers or ranges a-b; --time-scales: numbers") from None
    if not fleet_sizes or min(fleet_sizes) < 1 or not seeds or not scales or min(scales) <= 0 or args.missions < 1:
        raise UsageError("fleet sizes, missions and time scales must be positive")
    from corridor.cli.common import load_workspace_or_exit

    load_workspace_or_exit(args.map, None)
    rows = []
    for agents in fleet_sizes:
        for scale in scales:
            for seed in seeds:
                row = _row(args, agents, seed, scale)
                rows.append(row)
                margin = row["min_separation_margin_m"]
                print(
                    f"{row['map']} agents {agents:>3} scale {scale:>4g} seed {seed:>2}: "
                    f"{row['missions_completed']}/{row['missions']} missions, conflicts {row['conflicts']}, "
                    f"margin {'-' if margin is None else f'{margin:.3f}'} m, replans {row['replans']}, "
                    f"{row['wall_s']:.1f} s" + (f"  FAILED: {row['failure']}" if row["failure"] else ""),
                    file=sys.stderr,
                    flush=True,
                )
    failed = sum(1 for row in rows if row["failure"])
    if args.json:
        print(json.dumps({"rows": rows, "failed_rows": failed}))
    return 1 if failed else 0
