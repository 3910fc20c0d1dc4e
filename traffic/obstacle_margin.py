"""Safety against the real world: the margin every reported pose keeps from the TRUE obstacles.

The area of navigation keeps an agent of radius r at r + e(x) from what the explored map calls an
obstacle; the margin exists for the errors of navigation and of the map. In simulation the ground
truth is known, so the claim can be checked: for every pose an agent reported,

    margin = d(pose, nearest true obstacle) − r_type

where d is the exact Euclidean distance from the point to the union of the occupied cells (each a
closed square) and to the outside of the map. Negative: the agent's disc overlapped a true
obstacle, the run failed. A pose inside an obstacle has d = 0 (margin −r).

Algorithm: the occupied cells that border free space (the only ones that can be nearest to a free
point) become boxes in a shapely STRtree, with four boxes for the map's outside; every pose's
nearest box and distance come from one vectorised `query_nearest`. Cached on the workspace.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy import ndimage

from corridor.traffic.world import Workspace

Points = NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentMargin:
    """The least margin of one agent's reported poses, and where it was."""

    agent_id: str
    type_name: str
    radius_m: float
    margin_m: float
    location_m: tuple[float, float]
    poses: int


@dataclass(frozen=True, slots=True, kw_only=True)
class ObstacleMarginReport:
    """Per agent and per type: the least distance to a true obstacle minus the type's radius."""

    agents: tuple[AgentMargin, ...]

    @property
    def per_type_m(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for agent in self.agents:
            out[agent.type_name] = min(out.get(agent.type_name, math.inf), agent.margin_m)
        return out

    @property
    def min_margin_m(self) -> float:
        """The least margin of any agent; +inf with no poses."""
        return min((a.margin_m for a in self.agents), default=math.inf)

    @property
    def ok(self) -> bool:
        return self.min_margin_m >= 0.0

    def violations(self) -> tuple[AgentMargin, ...]:
        return tuple(a for a in self.agents if a.margin_m < 0.0)


def _obstacle_tree(workspace: Workspace) -> shapely.STRtree:
    key = ("obstacle-margin-tree",)
    cached = workspace.derived.get(key)
    if isinstance(cached, shapely.STRtree):
        return cached
    occupied = workspace.occupied
    res = workspace.resolution_m
    border = occupied & ndimage.binary_dilation(~occupied, structure=np.ones((3, 3), dtype=np.bool_))
    rows, cols = np.nonzero(border)
    boxes = list(shapely.box(cols * res, rows * res, (cols + 1) * res, (rows + 1) * res))
    w, h, pad = workspace.width_m, workspace.height_m, 1.0
    boxes += [
        shapely.box(-pad, -pad, 0.0, h + pad),
        shapely.box(w, -pad, w + pad, h + pad),
        shapely.box(-pad, -pad, w + pad, 0.0),
        shapely.box(-pad, h, w + pad, h + pad),
    ]
    tree = shapely.STRtree(boxes)
    workspace.derived[key] = tree
    return tree


def distance_to_obstacles(workspace: Workspace, points_m: Points) -> NDArray[np.float64]:
    """Exact distance (metres) from each (N, 2) point to the nearest true obstacle or the map's edge."""
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    if not len(pts):
        return np.zeros(0)
    tree = _obstacle_tree(workspace)
    geoms = shapely.points(pts)
    (query_index, _), distance = tree.query_nearest(geoms, return_distance=True, all_matches=False)
    out = np.zeros(len(pts))
    out[query_index] = distance
    inside = np.zeros(len(pts), dtype=np.bool_)
    cols = np.floor(pts[:, 0] / workspace.resolution_m).astype(np.int64)
    rows = np.floor(pts[:, 1] / workspace.resolution_m).astype(np.int64)
    in_map = (cols >= 0) & (rows >= 0) & (cols < workspace.width_cells) & (rows < workspace.height_cells)
    inside[~in_map] = True
    inside[in_map] = workspace.occupied[rows[in_map], cols[in_map]]
    out[inside] = 0.0
    return out


def obstacle_margins(
    workspace: Workspace,
    tracks_m: Mapping[str, Points],
    *,
    radius_of: Mapping[str, float],
    type_of: Mapping[str, str] | None = None,
) -> ObstacleMarginReport:
    """The margin report of every agent's reported positions ((N, 2) world points per agent id).

    Error handling: raises KeyError naming an agent with a track but no radius.
    """
    agents: list[AgentMargin] = []
    for agent_id in sorted(tracks_m):
        pts = np.asarray(tracks_m[agent_id], dtype=np.float64).reshape(-1, 2)
        if not len(pts):
            continue
        if agent_id not in radius_of:
            raise KeyError(f"agent {agent_id!r} has a track but no radius")
        radius = float(radius_of[agent_id])
        margins = distance_to_obstacles(workspace, pts) - radius
        worst = int(np.argmin(margins))
        agents.append(
            AgentMargin(
                agent_id=agent_id,
                type_name=(type_of or {}).get(agent_id, "default"),
                radius_m=radius,
                margin_m=float(margins[worst]),
                location_m=(float(pts[worst, 0]), float(pts[worst, 1])),
                poses=len(pts),
            )
        )
    return ObstacleMarginReport(agents=tuple(agents))
