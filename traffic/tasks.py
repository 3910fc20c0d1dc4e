"""Tasks of a long-running service (issue 11), pure: the task book and its state machine.

A task is an ordered list of stops, each a dock of the layout (`dock:<n>`); a stop given as a
named place or as x,y in metres is resolved to the dock nearest to it when the task is submitted
(`resolve_stop`), since docks are the only places where a robot can stand without blocking a
through lane. A task may name its agent, has a priority (higher first) and an earliest start.

States (`TaskState`) and who moves a task between them:

    queued ──assign──▶ assigned ──first stop reached──▶ active (stop k of n) ──last stop──▶ done
       │                  │                                 │
       └──cancel──────────┴──────cancel─────────────────────┴──▶ cancelled
    assigned/active ──its agent lost or stuck──▶ queued again (from the stop it had reached),
                     or failed (why) when the task was pinned to that agent
    queued ──its stop can no longer be reached (a wreck on it)──▶ failed (why)

The book is bounded: finished tasks (done, failed, cancelled) stay queryable in memory up to
`keep_finished`; older ones are handed back by `take_archive` for the shell to append to its
store, so a service that runs for days keeps a flat book. `export`/`restore` carry the open tasks
and the recent finished ones across a host restart.
"""

from __future__ import annotations

import enum
import math
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any


class TaskState(enum.StrEnum):
    QUEUED = "queued"
    ASSIGNED = "assigned"
    ACTIVE = "active"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


OPEN = frozenset({TaskState.QUEUED, TaskState.ASSIGNED, TaskState.ACTIVE})
FINISHED = frozenset({TaskState.DONE, TaskState.FAILED, TaskState.CANCELLED})

MAX_STOP_DISTANCE_M = 3.0  # a place or x,y is served by a dock at most this far from it


class TaskRefused(ValueError):
    """A submission or cancellation the book does not take; the message says why."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Task:
    task_id: str
    stops: tuple[str, ...]  # dock segment ids, in order
    requested: tuple[str, ...]  # the stops as submitted
    assign_to: str = ""  # "" = any agent
    priority: int = 0
    earliest_start_s: float = 0.0
    submitted_s: float = 0.0
    serial: int = 0  # submission order (ties of priority)
    state: TaskState = TaskState.QUEUED
    agent: str = ""
    stop_index: int = 0  # stops reached so far
    why: str = ""
    assigned_s: float = math.nan
    finished_s: float = math.nan

    def to_doc(self) -> dict[str, Any]:
        return {
            "task_id": self.task_id, "stops": list(self.stops), "requested": list(self.requested),
            "assign_to": self.assign_to, "priority": self.priority, "earliest_start_s": self.earliest_start_s,
            "submitted_s": self.submitted_s, "serial": self.serial, "state": str(self.state), "agent": self.agent,
            "stop_index": self.stop_index, "why": self.why,
            "assigned_s": None if math.isnan(self.assigned_s) else self.assigned_s,
            "finished_s": None if math.isnan(self.finished_s) else self.finished_s,
        }  # fmt: skip

    @staticmethod
    def from_doc(doc: Mapping[str, Any]) -> Task:
        return Task(
            task_id=str(doc["task_id"]), stops=tuple(doc["stops"]), requested=tuple(doc["requested"]),
            assign_to=str(doc["assign_to"]), priority=int(doc["priority"]),
            earliest_start_s=float(doc["earliest_start_s"]), submitted_s=float(doc["submitted_s"]),
            serial=int(doc["serial"]), state=TaskState(doc["state"]), agent=str(doc["agent"]),
            stop_index=int(doc["stop_index"]), why=str(doc["why"]),
            assigned_s=math.nan if doc["assigned_s"] is None else float(doc["assigned_s"]),
            finished_s=math.nan if doc["finished_s"] is None else float(doc["finished_s"]),
        )  # fmt: skip


@dataclass(slots=True)
class TaskBook:
    """Every task the service knows (module docstring). Ids are `t<serial>`."""

    keep_finished: int = 2000
    tasks: OrderedDict[str, Task] = field(default_factory=OrderedDict)  # open + recent finished, by serial
    serial: int = 0
    counts: dict[str, int] = field(default_factory=lambda: {str(s): 0 for s in TaskState})  # ever, by final state
    _archive: list[Task] = field(default_factory=list)
    _finished: int = 0  # finished tasks held in `tasks`
    _docs: dict[str, tuple[Task, dict[str, Any]]] = field(default_factory=dict)  # see `export`
    # the task each recent request made (`request_key`: the requester and its request id), so a
    # submission sent again (its reply was lost, or late) makes no second task; the newest
    # `keep_requests` are kept (a client retries within seconds), and persisted with the book
    requests: OrderedDict[str, str] = field(default_factory=OrderedDict)
    keep_requests: int = 1024
    _requests_doc: list[tuple[str, str]] | None = None  # `requests` as exported, until it changes

    # -- submission ----------------------------------------------------------------------------
    def submit(
        self,
        stops: Sequence[str],
        *,
        requested: Sequence[str],
        now_s: float,
        assign_to: str = "",
        priority: int = 0,
        earliest_start_s: float = 0.0,
        request_key: str = "",
    ) -> Task:
        if not stops:
            raise TaskRefused("a task needs at least one stop")
        if request_key:
            self._requests_doc = None
            self.requests[request_key] = f"t{self.serial + 1}"
            while len(self.requests) > self.keep_requests:
                self.requests.popitem(last=False)
        self.serial += 1
        task = Task(
            task_id=f"t{self.serial}", stops=tuple(stops), requested=tuple(requested), assign_to=assign_to,
            priority=priority, earliest_start_s=earliest_start_s, submitted_s=now_s, serial=self.serial,
        )  # fmt: skip
        self.tasks[task.task_id] = task
        self.counts[str(TaskState.QUEUED)] += 1
        return task

    def made_by(self, request_key: str) -> str | None:
        """The id of the task a recent request made (None: none, or too long ago)."""
        return self.requests.get(request_key) if request_key else None

    def get(self, task_id: str) -> Task | None:
        return self.tasks.get(task_id)

    def ready(self, now_s: float) -> list[Task]:
        """Queued tasks whose earliest start has come, highest priority first, then oldest."""
        found = [t for t in self.tasks.values() if t.state == TaskState.QUEUED and t.earliest_start_s <= now_s]
        found.sort(key=lambda t: (-t.priority, t.serial))
        return found

    def open_tasks(self) -> list[Task]:
        return [t for t in self.tasks.values() if t.state in OPEN]

    def of_agent(self, agent_id: str) -> Task | None:
        return next(
            (t for t in self.tasks.values() if t.agent == agent_id and t.state in OPEN - {TaskState.QUEUED}),
            None,
        )

    # -- transitions ---------------------------------------------------------------------------
    def _set(self, task: Task, **changes: Any) -> Task:
        new = replace(task, **changes)
        self.tasks[task.task_id] = new
        if new.state in FINISHED and task.state not in FINISHED:
            self.counts[str(new.state)] += 1
            self._finished += 1
            self._trim()
        return new

    def assign(self, task_id: str, agent_id: str, now_s: float) -> Task:
        task = self.tasks[task_id]
        return self._set(task, state=TaskState.ASSIGNED, agent=agent_id, assigned_s=now_s)

    def reached(self, task_id: str, now_s: float) -> Task:
        """Its agent reached the next stop: active (stop k of n), or done after the last."""
        task = self.tasks[task_id]
        k = task.stop_index + 1
        if k >= len(task.stops):
            return self._set(task, state=TaskState.DONE, stop_index=k, finished_s=now_s)
        return self._set(task, state=TaskState.ACTIVE, stop_index=k)

    def requeue(self, task_id: str, why: str) -> Task:
        """Its agent is gone: queued again from the stop it had reached (pinned: failed)."""
        task = self.tasks[task_id]
        if task.assign_to:
            return self._set(task, state=TaskState.FAILED, why=why, finished_s=math.nan)
        return self._set(task, state=TaskState.QUEUED, agent="", why=why, assigned_s=math.nan)

    def fail(self, task_id: str, why: str, now_s: float) -> Task:
        return self._set(self.tasks[task_id], state=TaskState.FAILED, why=why, finished_s=now_s)

    def cancel(self, task_id: str, now_s: float) -> Task:
        task = self.tasks.get(task_id)
        if task is None:
            raise TaskRefused(f"no task {task_id!r} (or it finished long ago and is only in the archive)")
        if task.state in FINISHED:
            raise TaskRefused(f"task {task_id} is {task.state} already")
        return self._set(task, state=TaskState.CANCELLED, why="cancelled", finished_s=now_s)

    def remaining_stops(self, task: Task) -> tuple[str, ...]:
        return task.stops[task.stop_index :]

    # -- bounded -------------------------------------------------------------------------------
    def _trim(self) -> None:
        if self._finished <= self.keep_finished:
            return
        for task_id in list(self.tasks):
            if self._finished <= self.keep_finished:
                break
            task = self.tasks[task_id]
            if task.state in FINISHED:
                del self.tasks[task_id]
                self._archive.append(task)
                self._finished -= 1

    def take_archive(self) -> list[Task]:
        """Finished tasks that left the book since the last call (for the shell's store)."""
        taken, self._archive = self._archive, []
        return taken

    def query(self, *, state: str = "", agent: str = "", limit: int = 100) -> list[Task]:
        """Newest first, filtered by state and agent ("" = any)."""
        found: list[Task] = []
        for task in reversed(self.tasks.values()):
            if (not state or task.state == state) and (not agent or task.agent == agent or task.assign_to == agent):
                found.append(task)
                if len(found) >= limit:
                    break
        return found

    def open_counts(self) -> dict[str, int]:
        counts = {str(s): 0 for s in OPEN}
        for task in self.tasks.values():
            if task.state in OPEN:
                counts[str(task.state)] += 1
        return counts

    # -- persistence ---------------------------------------------------------------------------
    def export(self) -> dict[str, Any]:
        """The book as a document. A task's own document is made once per version of the task (a
        task is immutable: a change replaces it), not at every snapshot: the host snapshots its
        state before every turn's plans go out (measured with 300 agents and 2,000 queued tasks:
        the task documents were 4 % of the core thread). Treat the result as read-only."""
        docs, tasks = self._docs, []
        for task_id, task in self.tasks.items():
            cached = docs.get(task_id)
            if cached is None or cached[0] is not task:
                cached = docs[task_id] = (task, task.to_doc())
            tasks.append(cached[1])
        if self._requests_doc is None:
            self._requests_doc = list(self.requests.items())
        if len(docs) > 2 * len(self.tasks) + 64:  # tasks that left the book
            self._docs = {k: v for k, v in docs.items() if k in self.tasks}
        return {
            "serial": self.serial, "counts": dict(self.counts), "keep_finished": self.keep_finished, "tasks": tasks,
            "requests": self._requests_doc,
        }  # fmt: skip

    @staticmethod
    def restore(document: Mapping[str, Any]) -> TaskBook:
        book = TaskBook(keep_finished=int(document.get("keep_finished", 2000)))
        book.serial = int(document["serial"])
        book.counts.update({str(k): int(v) for k, v in document["counts"].items()})
        for doc in document["tasks"]:
            task = Task.from_doc(doc)
            book.tasks[task.task_id] = task
            book._finished += task.state in FINISHED
        book.requests.update((str(k), str(v)) for k, v in document.get("requests", ()))  # (older states: none)
        return book


# -- stops -------------------------------------------------------------------------------------
def resolve_stop(
    text: str,
    *,
    docks: Sequence[str],
    dock_xy: Callable[[str], tuple[float, float]],
    places: Mapping[str, tuple[float, float]],
) -> str:
    """`dock:<n>` | `place:<name>` | `xy:<x>,<y>` (or plain `<x>,<y>`) → a dock id, or TaskRefused."""
    text = text.strip()
    kind, _, value = text.partition(":")
    if not value and "," in text:
        kind, value = "xy", text
    if kind == "dock":
        if text not in docks:
            raise TaskRefused(f"unknown stop {text!r}: this layout has docks dock:0 … dock:{len(docks) - 1}")
        return text
    if kind == "place":
        if value not in places:
            known = ", ".join(sorted(places)) or "none are configured"
            raise TaskRefused(f"unknown place {value!r} (known places: {known})")
        return _nearest_dock(places[value], docks, dock_xy, what=f"place {value!r}")
    if kind == "xy":
        try:
            x_s, y_s = value.split(",")
            xy = (float(x_s), float(y_s))
        except ValueError:
            raise TaskRefused(f"bad stop {text!r}: write xy:<x>,<y> in metres") from None
        if not all(math.isfinite(v) for v in xy):
            raise TaskRefused(f"bad stop {text!r}: coordinates must be finite")
        return _nearest_dock(xy, docks, dock_xy, what=f"({xy[0]:.2f}, {xy[1]:.2f})")
    raise TaskRefused(f"bad stop {text!r}: use dock:<n>, place:<name> or xy:<x>,<y>")


def _nearest_dock(
    xy: tuple[float, float], docks: Iterable[str], dock_xy: Callable[[str], tuple[float, float]], *, what: str
) -> str:
    best, best_d = "", math.inf
    for dock in docks:
        dx, dy = dock_xy(dock)
        d = math.hypot(dx - xy[0], dy - xy[1])
        if d < best_d:
            best, best_d = dock, d
    if not best or best_d > MAX_STOP_DISTANCE_M:
        raise TaskRefused(
            f"no dock within {MAX_STOP_DISTANCE_M:.0f} m of {what} (nearest {best or 'none'} at {best_d:.1f} m): "
            "robots can stop only at docks"
        )
    return best
