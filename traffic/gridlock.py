"""Gridlock analysis of the agents that hold segments to ∞, pure (issue 9): who is in whose way.

An agent that waits, parks or is done holds its segment to t = ∞ in the occupancy table, and the
planner treats such a hold (and the segments in conflict with it) as a wall. When every active
agent waits, only these holds are left, so whether anyone can move is a question about the lane
graph alone:

- the **open part** is the largest strongly connected part of the lane graph without the held
  zones (a zone: a held segment and those in conflict with it), counted by the free docks it holds;
- a **boxed-in** holder is one that still has to move (its `needs_move`) but cannot drive into the
  open part from where it stands (every way out is walled in, or another hold conflicts with its
  own segment);
- an **unreachable** free dock is a bay no agent holds that lies outside the open part.

`badness` is the number of both. At 0 every waiting agent can reach every free dock (the holds of
the others are the only obstacles in a fleet that stands still), so a fleet that is stuck at 0
lacks docks, not ways. `waiting_places` lists the lane segments an agent could move to, nearest
first (breadth-first from where it stands, around the holds), each with the badness the holds
would have with it there instead: the dispatcher sends one agent to a place that lowers it (step
aside) or to one that keeps it at 0 and frees a dock (vacate). Costs two breadth-first searches
per place looked at (Kosaraju from the root of the open part), no planning.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass

from corridor.traffic.lanes import LaneGraph


@dataclass(frozen=True, slots=True, kw_only=True)
class Holds:
    """Segments held to ∞ (segment → agent id) and the held ones whose agent still has to move."""

    by_segment: Mapping[str, str]
    needs_move: frozenset[str]  # segments of holders that will have to leave (waiting agents)


class GridlockMap:
    """The lane graph's adjacency (both ways) and zones, for repeated badness evaluations."""

    def __init__(self, lanes: LaneGraph, docks: Sequence[str]) -> None:
        self.lanes = lanes
        self.docks = tuple(docks)
        self.successors: dict[str, tuple[str, ...]] = {s: tuple(lanes.successor_ids(s)) for s in lanes.segments}
        predecessors: dict[str, list[str]] = {s: [] for s in lanes.segments}
        for s, targets in self.successors.items():
            for t in targets:
                predecessors.setdefault(t, []).append(s)
        self.predecessors = {s: tuple(p) for s, p in predecessors.items()}
        self.places = frozenset(s for s, seg in lanes.segments.items() if seg.kind == "lane")

    def zone(self, segment: str) -> set[str]:
        return {segment, *(str(c) for c in self.lanes.conflicting(segment))}

    def walled(self, held: Collection[str]) -> set[str]:
        found: set[str] = set()
        for segment in held:
            found |= self.zone(segment)
        return found

    def _reach(self, root: str, blocked: Collection[str], edges: Mapping[str, tuple[str, ...]]) -> set[str]:
        seen, frontier = {root}, [root]
        while frontier:
            for nxt in edges.get(frontier.pop(), ()):
                if nxt not in seen and nxt not in blocked:
                    seen.add(nxt)
                    frontier.append(nxt)
        return seen

    def open_part(self, blocked: Collection[str], free_docks: Sequence[str]) -> set[str]:
        """The strongly connected part of the graph without `blocked` that holds the most free
        docks (ties: the largest), found from the free docks' bays and, without any, every node."""
        best: set[str] = set()
        best_key = (-1, -1)
        done: set[str] = set()
        roots = [d for d in free_docks if d not in blocked] or [s for s in self.successors if s not in blocked]
        for root in roots:
            if root in done:
                continue
            part = self._reach(root, blocked, self.successors) & self._reach(root, blocked, self.predecessors)
            done |= part
            key = (sum(1 for d in free_docks if d in part), len(part))
            if key > best_key:
                best, best_key = part, key
            if not free_docks and len(best) * 2 > len(self.successors):
                break
        return best

    def badness(self, holds: Holds) -> int:
        """Boxed-in holders plus unreachable free docks (module docstring)."""
        held = set(holds.by_segment)
        blocked = self.walled(held)
        free_docks = [d for d in self.docks if d not in held]
        part = self.open_part(blocked, free_docks)
        bad = sum(1 for d in free_docks if d not in part)
        for segment in holds.needs_move:
            others = self.walled(held - {segment})
            if segment in others or not self._gets_out(segment, others, part):
                bad += 1
        return bad

    def _gets_out(self, segment: str, blocked: Collection[str], part: Collection[str]) -> bool:
        """Whether an agent on `segment` can drive into `part` around `blocked`."""
        seen, frontier = {segment}, [segment]
        while frontier:
            for nxt in self.successors.get(frontier.pop(), ()):
                if nxt in part:
                    return True
                if nxt not in seen and nxt not in blocked:
                    seen.add(nxt)
                    frontier.append(nxt)
        return False

    def waiting_places(
        self,
        holds: Holds,
        agent_segment: str,
        *,
        limit: int,
        keep: Callable[[str], bool] = lambda _s: True,
    ) -> Iterator[tuple[str, int]]:
        """Lane segments reachable from `agent_segment` around the other holds, nearest first (in
        segments), at most `limit` of them, each with the badness of the holds with the agent
        moved there (it then waits there: `needs_move` keeps it if it had it)."""
        rest = {s: a for s, a in holds.by_segment.items() if s != agent_segment}
        agent_id = holds.by_segment.get(agent_segment, "")
        moves = agent_segment in holds.needs_move
        blocked = self.walled(rest)
        seen, frontier, k = {agent_segment}, [agent_segment], 0
        found = 0
        while k < len(frontier) and found < limit:
            current = frontier[k]
            k += 1
            if current != agent_segment and current in self.places and keep(current):
                moved = Holds(
                    by_segment={**rest, current: agent_id},
                    needs_move=(holds.needs_move - {agent_segment}) | ({current} if moves else set()),
                )
                found += 1
                yield current, self.badness(moved)
            for nxt in self.successors.get(current, ()):
                if nxt not in seen and nxt not in blocked:
                    seen.add(nxt)
                    frontier.append(nxt)
