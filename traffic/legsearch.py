"""The turn-aware route search shared by both roadmaps (paper eqs 19-21; DESIGN §3.5).

Weights and cost:
- eq (19), edge i:      W_i = w_length·L_i + w_clearance·L_i / c_i + w_density·TrD_i·L_i
  (L length, c minimum clearance, TrD traffic density of the edge).
- eq (20), node J:      Wn_J = w_turn · (180° − α_J) / 180°, with α_J the angle between the
  incoming and the outgoing edge at J (180° = straight on, so a U-turn costs w_turn). Nodes are
  decomposed into their edge-to-edge transitions: the search state is the directed edge ("leg")
  just travelled, so every transition's turn cost is exact.
- eq (21):              Cf = Σ W_i + Σ Wn_J over the route.

Search: A* over legs with the admissible heuristic w_length·|x − G|. Start and goal carry no turn
cost (their orientation is free).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import networkx as nx
import numpy as np
from numpy.typing import NDArray

from corridor.traffic.geometry import wrap_angle
from corridor.traffic.navarea import AreaOfNavigation

Points = NDArray[np.float64]
EdgeKey = tuple[int, int]

START = -1
GOAL = -2


@dataclass(frozen=True, slots=True, kw_only=True)
class Weights:
    """Weights of eqs (19)-(21), (24)-(25). Lengths in metres; `w_turn` is the cost of a U-turn."""

    w_length: float = 1.0
    w_clearance: float = 0.0
    w_density: float = 1.0
    w_turn: float = 10.0
    w_connect: float = 1.0

    def __post_init__(self) -> None:
        for label in ("w_length", "w_clearance", "w_density", "w_turn", "w_connect"):
            value = getattr(self, label)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"weight {label} must be finite and >= 0, got {value}")
        if self.w_length <= 0:
            raise ValueError("weight w_length must be positive")


@dataclass(slots=True)
class _Legs:
    """Directed legs. Parallel lists indexed by leg id; `out[node]` lists the legs leaving it."""

    source: list[int]
    target: list[int]
    length_m: list[float]
    cost: list[float]
    heading_out: list[float]
    heading_in: list[float]
    edge: list[EdgeKey]
    reverse: list[int]
    out: dict[int, list[int]]
    polylines: list[Points | None]
    by_edge: dict[EdgeKey, int]
    clearance: list[float]

    def add(
        self,
        *,
        source: int,
        target: int,
        length_m: float,
        cost: float,
        heading_out: float,
        heading_in: float,
        edge: EdgeKey,
        polyline: Points | None,
        reverse: int = -1,
        clearance: float = math.inf,
    ) -> int:
        leg = len(self.source)
        self.source.append(source)
        self.target.append(target)
        self.length_m.append(length_m)
        self.cost.append(cost)
        self.heading_out.append(heading_out)
        self.heading_in.append(heading_in)
        self.edge.append(edge)
        self.reverse.append(reverse)
        self.polylines.append(polyline)
        self.out.setdefault(source, []).append(leg)
        self.by_edge.setdefault(edge, leg)
        self.clearance.append(clearance)
        return leg

    def copy(self) -> _Legs:
        return _Legs(
            source=list(self.source),
            target=list(self.target),
            length_m=list(self.length_m),
            cost=list(self.cost),
            heading_out=list(self.heading_out),
            heading_in=list(self.heading_in),
            edge=list(self.edge),
            reverse=list(self.reverse),
            out={node: list(legs) for node, legs in self.out.items()},
            polylines=list(self.polylines),
            by_edge=dict(self.by_edge),
            clearance=list(self.clearance),
        )


def _empty_legs() -> _Legs:
    return _Legs([], [], [], [], [], [], [], [], {}, [], {}, [])


def _fast_legs(graph: nx.Graph, vertices: Points) -> _Legs:
    legs = _empty_legs()
    for u, v, data in graph.edges(data=True):
        dx, dy = vertices[v] - vertices[u]
        heading = math.atan2(dy, dx)
        length = float(data["length_m"])
        a = legs.add(
            source=u,
            target=v,
            length_m=length,
            cost=length,
            heading_out=heading,
            heading_in=heading,
            edge=(u, v),
            polyline=None,
        )
        b = legs.add(
            source=v,
            target=u,
            length_m=length,
            cost=length,
            heading_out=wrap_angle(heading + math.pi),
            heading_in=wrap_angle(heading + math.pi),
            edge=(v, u),
            polyline=None,
            reverse=a,
        )
        legs.reverse[a] = b
    return legs


def _heading(points: Points, *, lookahead_m: float) -> float:
    """Direction leaving points[0] along the polyline, averaged over `lookahead_m`."""
    distances = np.hypot(*(points - points[0]).T)
    beyond = np.nonzero(distances >= lookahead_m)[0]
    target = points[beyond[0]] if len(beyond) else points[-1]
    dx, dy = target - points[0]
    return math.atan2(dy, dx)


def _oriented(data: Mapping[str, Any], *, start: int) -> Points:
    points: Points = data["polyline"]
    return points if data["u"] == start else points[::-1]


def _safe_legs(graph: nx.Graph, an: AreaOfNavigation) -> _Legs:
    cached = graph.graph.get("_corridor_legs")
    if isinstance(cached, _Legs) and cached.polylines and len(cached.source) == 2 * graph.number_of_edges():
        return cached
    legs = _empty_legs()
    res = an.resolution_m
    for u, v, data in graph.edges(data=True):
        points = _oriented(data, start=u)
        length = float(data["length_m"])
        look_u = min(max(2 * res, _inner_distance(an, graph.nodes[u]["xy"])), length / 2)
        look_v = min(max(2 * res, _inner_distance(an, graph.nodes[v]["xy"])), length / 2)
        out_u = _heading(points, lookahead_m=look_u)
        out_v = _heading(points[::-1], lookahead_m=look_v)
        a = legs.add(
            source=u,
            target=v,
            length_m=length,
            cost=length,
            heading_out=out_u,
            heading_in=wrap_angle(out_v + math.pi),
            edge=(u, v),
            polyline=points,
            clearance=float(data["min_clearance_m"]),
        )
        b = legs.add(
            source=v,
            target=u,
            length_m=length,
            cost=length,
            heading_out=out_v,
            heading_in=wrap_angle(out_u + math.pi),
            edge=(v, u),
            polyline=points[::-1],
            reverse=a,
            clearance=float(data["min_clearance_m"]),
        )
        legs.reverse[a] = b
    graph.graph["_corridor_legs"] = legs
    return legs


def _inner_distance(an: AreaOfNavigation, xy: tuple[float, float]) -> float:
    col = min(max(int(xy[0] / an.resolution_m), 0), an.width_cells - 1)
    row = min(max(int(xy[1] / an.resolution_m), 0), an.height_cells - 1)
    return float(an.inner_distance_grid_m[row, col])


@dataclass(frozen=True, slots=True, kw_only=True)
class _Found:
    legs: tuple[int, ...]
    edge_cost: float
    turn_cost: float


def _turn_weight(weights: Weights, heading_in: float, heading_out: float) -> float:
    """eq (20): w_turn · (180° − α)/180°, α the angle between the two edges (deflection/π)."""
    deflection = abs(wrap_angle(heading_out - heading_in))
    return weights.w_turn * deflection / math.pi


def _search(
    legs: _Legs,
    *,
    goal_xy: tuple[float, float],
    node_xy: Mapping[int, tuple[float, float]] | Points,
    weights: Weights,
) -> _Found | None:
    """A* over legs from START to GOAL; a state is the leg just travelled (turns exact)."""
    gx, gy = goal_xy
    w_length = weights.w_length
    w_turn = weights.w_turn / math.pi
    target, cost, h_out, h_in, reverse, out = (
        legs.target,
        legs.cost,
        legs.heading_out,
        legs.heading_in,
        legs.reverse,
        legs.out,
    )
    heuristic_cache: dict[int, float] = {GOAL: 0.0}

    def heuristic(node: int) -> float:
        value = heuristic_cache.get(node)
        if value is None:
            x, y = node_xy[node]
            value = w_length * math.hypot(x - gx, y - gy)
            heuristic_cache[node] = value
        return value

    best: dict[int, float] = {}
    parent: dict[int, int] = {}
    turn_of: dict[int, float] = {}
    heap: list[tuple[float, float, int]] = []
    for leg in out.get(START, []):
        g = cost[leg]
        if g < best.get(leg, math.inf):
            best[leg] = g
            parent[leg] = -1
            turn_of[leg] = 0.0
            heapq.heappush(heap, (g + heuristic(target[leg]), g, leg))
    pi = math.pi
    two_pi = 2.0 * pi
    closed: set[int] = set()
    while heap:
        _, g, leg = heapq.heappop(heap)
        if leg in closed:
            continue
        closed.add(leg)
        node = target[leg]
        if node == GOAL:
            chain = [leg]
            while parent[chain[-1]] >= 0:
                chain.append(parent[chain[-1]])
            chain.reverse()
            turns = sum(turn_of[item] for item in chain)
            return _Found(legs=tuple(chain), edge_cost=g - turns, turn_cost=turns)
        arriving = h_in[leg]
        back = reverse[leg]
        for following in out.get(node, ()):
            if following == back or following in closed:
                continue
            deflection = abs((h_out[following] - arriving + pi) % two_pi - pi)
            turn = w_turn * deflection
            candidate = g + turn + cost[following]
            if candidate < best.get(following, math.inf):
                best[following] = candidate
                parent[following] = leg
                turn_of[following] = turn
                heapq.heappush(heap, (candidate + heuristic(target[following]), candidate, following))
    return None


def _bottleneck(legs: _Legs) -> float:
    """b*: the largest, over routes START → GOAL, of the least leg clearance (widest path)."""
    width: dict[int, float] = {}
    heap: list[tuple[float, int]] = []
    for leg in legs.out.get(START, []):
        width[leg] = legs.clearance[leg]
        heapq.heappush(heap, (-legs.clearance[leg], leg))
    done: set[int] = set()
    while heap:
        negative, leg = heapq.heappop(heap)
        if leg in done:
            continue
        done.add(leg)
        node = legs.target[leg]
        if node == GOAL:
            return -negative
        for following in legs.out.get(node, ()):
            candidate = min(-negative, legs.clearance[following])
            if candidate > width.get(following, -math.inf):
                width[following] = candidate
                heapq.heappush(heap, (-candidate, following))
    return 0.0


def _join(pieces: Sequence[Points]) -> Points:
    out: list[Points] = [pieces[0]]
    for piece in pieces[1:]:
        out.append(piece[1:] if np.allclose(piece[0], out[-1][-1]) else piece)
    joined = np.vstack(out)
    keep = np.concatenate([[True], np.hypot(*np.diff(joined, axis=0).T) > 1e-9])
    result: Points = joined[keep]
    return result
