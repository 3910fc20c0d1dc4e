"""Single-agent planning in one call (paper §3.1-3.2): AN → both roadmaps → route → timed spline.

A `Planner` holds the immutable products of one map and one agent type (the AN, the safe and the
fast roadmap, the weights and the motion limits), built once; `plan` answers one query. This is
what a host-side planning service (`host/plan`) wraps: build the planner on a map snapshot in a
worker thread, then serve queries against it.

    planner = build_planner(area_of_navigation(grid, resolution_m=res, agent_type=kind))
    result = planner.plan((x0, y0), (x1, y1), mode="fast")   # PlannedPath
    result.report                                            # nodes, length, time, Cf, clearance

Error handling: `plan` raises StartOutsideArea / GoalOutsideArea / Unreachable (PlanningError,
a ValueError) naming the point. It does not give up on a spline: when no C² spline inside the AN
is found, `fit_spline` falls back (dense knots, then the route polyline itself, C⁰ at its
corners) and says so in `PlannedPath.path.fallback`.
"""

from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np

from corridor.traffic.navarea import AreaOfNavigation
from corridor.traffic.roadmap import (
    FastRoadmap,
    Route,
    RouteMode,
    Weights,
    build_fast_roadmap,
    build_safe_roadmap,
    plan_fast,
    plan_safe,
)
from corridor.traffic.spline import MotionLimits, PathReport, TimedPath, fit_spline

MODES: tuple[RouteMode, ...] = ("safe", "fast")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class PlannedPath:
    """One answered query: the graph-like route and its timed C² spline."""

    mode: RouteMode
    route: Route
    path: TimedPath

    @property
    def report(self) -> PathReport:
        return self.path.report


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Planner:
    """The AN and both roadmaps of one map and agent type, with the weights and limits to use."""

    an: AreaOfNavigation
    safe_roadmap: nx.Graph
    fast_roadmap: FastRoadmap
    weights: Weights
    limits: MotionLimits

    def plan(self, start_xy: tuple[float, float], goal_xy: tuple[float, float], *, mode: str = "fast") -> PlannedPath:
        """The `mode` ("safe" or "fast") path from start to goal (world metres)."""
        if mode == "safe":
            route = plan_safe(self.an, self.safe_roadmap, start_xy, goal_xy, weights=self.weights)
        elif mode == "fast":
            route = plan_fast(self.an, self.fast_roadmap, start_xy, goal_xy, weights=self.weights)
        else:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        return PlannedPath(mode=route.mode, route=route, path=fit_spline(route, self.an, self.limits))

    def sample_endpoints(self, count: int, *, seed: int) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        """`count` seeded (start, goal) pairs in the largest AN component, two cells inside it."""
        import shapely

        an = self.an
        rng = np.random.default_rng(seed)
        rows, cols = np.nonzero(an.mask & (an.inner_distance_grid_m >= 2 * an.resolution_m))
        xy = np.stack([(cols + 0.5) * an.resolution_m, (rows + 0.5) * an.resolution_m], axis=1)
        xy = xy[shapely.contains_xy(an.components[0], xy[:, 0], xy[:, 1])]
        if len(xy) < 2:
            return []
        pairs = []
        for _ in range(count):
            a, b = xy[rng.choice(len(xy), size=2, replace=False)]
            pairs.append(((float(a[0]), float(a[1])), (float(b[0]), float(b[1]))))
        return pairs


def build_planner(
    an: AreaOfNavigation, *, weights: Weights | None = None, limits: MotionLimits | None = None
) -> Planner:
    """Both roadmaps of an AN (the fast one borrows the safe one's narrow passages)."""
    safe_roadmap = build_safe_roadmap(an)
    return Planner(
        an=an,
        safe_roadmap=safe_roadmap,
        fast_roadmap=build_fast_roadmap(an, safe_roadmap=safe_roadmap),
        weights=Weights() if weights is None else weights,
        limits=MotionLimits() if limits is None else limits,
    )
