"""The messages of corridor (DESIGN §2): frozen dataclasses that validate themselves.

Every message carries `agent_id`, `seq` and `stamp_ns`; on the wire (see `codec.py`) they are
msgpack maps with `schema` (the version) and `type` added. Construction validates every field, so a
message that exists is a valid one, whether it was built in code or decoded from the wire:

- numbers are of the declared kind (`bool` is not a number), finite unless the field says
  otherwise (a parked reservation ends at +inf) and within the field's range;
- strings are bounded, ids follow `protocol.keys.ID_PATTERN`, enumerations are checked;
- sequences have bounded length; cross-field rules (a scan has exactly `n_sensors` ranges, each in
  [0, max_range_m]; a plan's arrays have one length) are checked in `_check`.

A violation raises `FieldError` (a `ProtocolError`) naming the message type and the field.

Bounds by meaning, not only by type: a coordinate is within ±`MAX_COORD_M` (100 km, far beyond any
map, far below where float arithmetic on grids overflows), a mission time within [0, `MAX_TIME_S`],
a speed within `MAX_SPEED_MPS`, a `seq` below 2^53. What needs the host's map and clock (inside
the map plus a margin, within a window of the mission clock) is `traffic.admission`.

Incarnations: every sender picks an `incarnation` when it starts (wall-clock ns, so a restarted
process has a larger one); `seq` counts within one incarnation (`protocol.sequence`). The field
has a default (0: a sender that does not know about incarnations), so older payloads decode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from corridor.protocol.errors import FieldError
from corridor.protocol.keys import ID_PATTERN

SCHEMA_VERSION = 1
MAX_SENSORS = 64
MAX_STRING = 256
MAX_PLAN_POINTS = 20_000
MAX_FLEET = 4096
MAX_COORD_M = 1e5  # |x|, |y| of any pose or plan point (100 km)
MAX_TIME_S = 1e7  # any mission time (~116 days of simulated time)
MAX_SPEED_MPS = 100.0
MAX_SEQ = 2**53
MAX_DROP_ROWS = 4 * MAX_FLEET  # rows of the drop table in HostStatus

AGENT_MODES = frozenset({"idle", "exploring", "executing", "parked", "fault", "done"})
HOST_PHASES = frozenset({"starting", "exploring", "planning", "executing", "done", "failed"})


def _spec(kind: str, default: Any = None, **limits: Any) -> Any:
    if default is None:
        return field(metadata={"kind": kind, **limits})
    if isinstance(default, tuple):
        return field(default_factory=lambda: default, metadata={"kind": kind, **limits})
    return field(default=default, metadata={"kind": kind, **limits})


def real(*, lo: float = -math.inf, hi: float = math.inf, allow_inf: bool = False) -> Any:
    return _spec("float", lo=lo, hi=hi, allow_inf=allow_inf)


def coord() -> Any:
    return real(lo=-MAX_COORD_M, hi=MAX_COORD_M)


def integer(*, lo: int = 0, hi: int = 2**63 - 1, default: int | None = None) -> Any:
    return _spec("int", default, lo=lo, hi=hi)


def text(*, max_len: int = MAX_STRING, choices: frozenset[str] | None = None, identifier: bool = False) -> Any:
    return _spec("str", max_len=max_len, choices=choices, identifier=identifier)


def optional_id(*, default: str = "") -> Any:
    """An id field that may be empty (absent from older peers): its default, or a valid id."""
    return field(default=default, metadata={"kind": "str", "max_len": 64, "choices": None, "optional_id": True})


def flag() -> Any:
    return _spec("bool")


def reals(*, max_len: int, lo: float = -math.inf, hi: float = math.inf, allow_inf: bool = False) -> Any:
    return _spec("floats", max_len=max_len, lo=lo, hi=hi, allow_inf=allow_inf)


def texts(*, max_len: int, identifier: bool = False, default: tuple[str, ...] | None = None) -> Any:
    return _spec("strs", default, max_len=max_len, identifier=identifier)


def integers(*, max_len: int, lo: int = 0, hi: int = 2**63 - 1, default: tuple[int, ...] | None = None) -> Any:
    return _spec("ints", default, max_len=max_len, lo=lo, hi=hi)


def _check_real(name: str, field_name: str, value: Any, meta: dict[str, Any]) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FieldError(name, field_name, f"expected a number, got {type(value).__name__}")
    if math.isnan(value) or (math.isinf(value) and not meta["allow_inf"]):
        raise FieldError(name, field_name, f"expected a finite number, got {value}")
    if not meta["lo"] <= value <= meta["hi"]:
        raise FieldError(name, field_name, f"{value} is outside [{meta['lo']}, {meta['hi']}]")


def _check_text(name: str, field_name: str, value: Any, meta: dict[str, Any]) -> None:
    if not isinstance(value, str):
        raise FieldError(name, field_name, f"expected a string, got {type(value).__name__}")
    if len(value) > meta["max_len"]:
        raise FieldError(name, field_name, f"string longer than {meta['max_len']} characters")
    if (meta.get("identifier") or (meta.get("optional_id") and value)) and not ID_PATTERN.fullmatch(value):
        raise FieldError(name, field_name, f"{value!r} is not a valid id (1-64 of A-Z a-z 0-9 _ . -)")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise FieldError(name, field_name, f"{value!r} is not one of {sorted(choices)}")


def _check_int(name: str, field_name: str, value: Any, meta: dict[str, Any]) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise FieldError(name, field_name, f"expected an integer, got {type(value).__name__}")
    if not meta["lo"] <= value <= meta["hi"]:
        raise FieldError(name, field_name, f"{value} is outside [{meta['lo']}, {meta['hi']}]")


def _validate(message: Message) -> None:
    name = message.TYPE
    for spec in fields(message):
        meta = dict(spec.metadata)
        value = getattr(message, spec.name)
        kind = meta.get("kind")
        if kind == "float":
            _check_real(name, spec.name, value, meta)
        elif kind == "int":
            _check_int(name, spec.name, value, meta)
        elif kind == "str":
            _check_text(name, spec.name, value, meta)
        elif kind == "bool":
            if not isinstance(value, bool):
                raise FieldError(name, spec.name, f"expected a boolean, got {type(value).__name__}")
        elif kind in ("floats", "strs", "ints"):
            if not isinstance(value, tuple):
                raise FieldError(name, spec.name, f"expected an array, got {type(value).__name__}")
            if len(value) > meta["max_len"]:
                raise FieldError(name, spec.name, f"{len(value)} values, more than {meta['max_len']}")
            check = {"floats": _check_real, "strs": _check_text, "ints": _check_int}[kind]
            item_meta = {**meta, "max_len": MAX_STRING} if kind == "strs" else meta
            for index, item in enumerate(value):
                check(name, f"{spec.name}[{index}]", item, item_meta)
    message._check()


@dataclass(frozen=True, slots=True, kw_only=True)
class Message:
    """Header common to every message."""

    TYPE: ClassVar[str] = ""

    agent_id: str = text(identifier=True)
    seq: int = integer(hi=MAX_SEQ)
    stamp_ns: int = integer()
    incarnation: int = integer(default=0)  # chosen by the sender at start (wall-clock ns); 0: unknown

    def __post_init__(self) -> None:
        _validate(self)

    def _check(self) -> None:
        """Cross-field rules; subclasses override."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Scan(Message):
    """agent → host: 16 (n_sensors) sonar ranges taken at a pose after a move (or at the start)."""

    TYPE: ClassVar[str] = "scan"

    step: int = integer(hi=1_000_000)
    x_m: float = coord()
    y_m: float = coord()
    heading_rad: float = real(lo=-100.0, hi=100.0)
    n_sensors: int = integer(lo=1, hi=MAX_SENSORS)
    max_range_m: float = real(lo=1e-3, hi=1000.0)
    ranges_m: tuple[float, ...] = reals(max_len=MAX_SENSORS, lo=0.0)
    contact: bool = flag()
    travelled_m: float = real(lo=0.0, hi=MAX_COORD_M)
    agent_type: str = optional_id()  # the agent announces its type (issue 14); "" = the host's default

    def _check(self) -> None:
        if len(self.ranges_m) != self.n_sensors:
            raise FieldError(self.TYPE, "ranges_m", f"expected {self.n_sensors} values, got {len(self.ranges_m)}")
        for index, value in enumerate(self.ranges_m):
            if value > self.max_range_m:
                raise FieldError(self.TYPE, f"ranges_m[{index}]", f"{value} is beyond max_range_m {self.max_range_m}")


@dataclass(frozen=True, slots=True, kw_only=True)
class MoveCommand(Message):
    """host → agent: exploration move of eq (2): travel `distance_m` along `direction_rad`."""

    TYPE: ClassVar[str] = "move_command"

    step: int = integer(hi=1_000_000)
    direction_rad: float = real(lo=-100.0, hi=100.0)
    distance_m: float = real(lo=0.0, hi=1000.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class PlanCommand(Message):
    """host → agent: a reserved trajectory: timed samples of the spline plus the segment windows.

    `times_s` are mission times, strictly increasing: mission time is
    (wall-clock ns − `epoch_ns`) · 1e-9 · `time_scale` (simulated seconds; the host owns the epoch);
    `segment_ids[i]` is held over [t_in_s[i], t_out_s[i]] (t_out_s may be +inf for the
    final parking segment).
    """

    TYPE: ClassVar[str] = "plan_command"

    plan_id: str = text(identifier=True)
    mission_index: int = integer(hi=1_000_000)
    epoch_ns: int = integer()
    time_scale: float = real(lo=1e-3, hi=1e4)
    times_s: tuple[float, ...] = reals(max_len=MAX_PLAN_POINTS, lo=0.0, hi=MAX_TIME_S)
    xs_m: tuple[float, ...] = reals(max_len=MAX_PLAN_POINTS, lo=-MAX_COORD_M, hi=MAX_COORD_M)
    ys_m: tuple[float, ...] = reals(max_len=MAX_PLAN_POINTS, lo=-MAX_COORD_M, hi=MAX_COORD_M)
    segment_ids: tuple[str, ...] = texts(max_len=MAX_PLAN_POINTS)
    t_in_s: tuple[float, ...] = reals(max_len=MAX_PLAN_POINTS, lo=0.0, hi=MAX_TIME_S)
    t_out_s: tuple[float, ...] = reals(max_len=MAX_PLAN_POINTS, lo=0.0, hi=math.inf, allow_inf=True)

    def _check(self) -> None:
        if not self.times_s:
            raise FieldError(self.TYPE, "times_s", "a plan needs at least one sample")
        if not len(self.times_s) == len(self.xs_m) == len(self.ys_m):
            raise FieldError(self.TYPE, "xs_m", "times_s, xs_m and ys_m must have one length")
        if any(b <= a for a, b in zip(self.times_s, self.times_s[1:], strict=False)):
            raise FieldError(self.TYPE, "times_s", "times must be strictly increasing")
        if not len(self.segment_ids) == len(self.t_in_s) == len(self.t_out_s):
            raise FieldError(self.TYPE, "segment_ids", "segment_ids, t_in_s and t_out_s must have one length")
        for index, (t_in, t_out) in enumerate(zip(self.t_in_s, self.t_out_s, strict=True)):
            if t_out < t_in:
                raise FieldError(self.TYPE, f"t_out_s[{index}]", "a window may not end before it starts")


@dataclass(frozen=True, slots=True, kw_only=True)
class StopCommand(Message):
    """host → agent: the run is over (or the agent is dismissed); the agent exits cleanly."""

    TYPE: ClassVar[str] = "stop_command"

    reason: str = text()


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentState(Message):
    """agent → host, at a steady rate while executing: pose, speed and progress on its plan."""

    TYPE: ClassVar[str] = "agent_state"

    mode: str = text(choices=AGENT_MODES)
    x_m: float = coord()
    y_m: float = coord()
    heading_rad: float = real(lo=-100.0, hi=100.0)
    speed_mps: float = real(lo=0.0, hi=MAX_SPEED_MPS)
    sim_time_s: float = real(lo=0.0, hi=MAX_TIME_S)
    plan_id: str = text()
    progress: float = real(lo=0.0, hi=1.0)
    note: str = text()
    agent_type: str = optional_id()  # issue 11: an agent joining a running service says its type


@dataclass(frozen=True, slots=True, kw_only=True)
class HostStatus(Message):
    """host → all: what the host is doing (agent_id is the host's id, `host`)."""

    TYPE: ClassVar[str] = "host_status"

    phase: str = text(choices=HOST_PHASES)
    step: int = integer(hi=1_000_000)
    agents_alive: tuple[str, ...] = texts(max_len=MAX_FLEET, identifier=True)
    scans: int = integer()
    coverage: float = real(lo=0.0, hi=1.0)
    pf_rms_error: float = real(lo=0.0, hi=1e6)
    message: str = text(max_len=1024)
    # every message the host dropped so far, one row per (reason, agent): parallel arrays
    dropped_reasons: tuple[str, ...] = texts(max_len=MAX_DROP_ROWS, default=())
    dropped_agents: tuple[str, ...] = texts(max_len=MAX_DROP_ROWS, default=())
    dropped_counts: tuple[int, ...] = integers(max_len=MAX_DROP_ROWS, default=())

    def _check(self) -> None:
        if not len(self.dropped_reasons) == len(self.dropped_agents) == len(self.dropped_counts):
            raise FieldError(self.TYPE, "dropped_reasons", "the drop arrays must have one length")


@dataclass(frozen=True, slots=True, kw_only=True)
class PlanRequest(Message):
    """query payload for `host/plan`: a single-agent path on the host's map."""

    TYPE: ClassVar[str] = "plan_request"

    start_x_m: float = coord()
    start_y_m: float = coord()
    goal_x_m: float = coord()
    goal_y_m: float = coord()
    mode: str = text(choices=frozenset({"safe", "fast"}))
    agent_type: str = optional_id()  # plan on this type's area of navigation; "" = the host's default


@dataclass(frozen=True, slots=True, kw_only=True)
class PlanReply(Message):
    """reply of `host/plan`; `error` is empty on success, else says why (outside the AN, ...)."""

    TYPE: ClassVar[str] = "plan_reply"

    error: str = text(max_len=1024)
    nodes: int = integer(hi=10 * MAX_PLAN_POINTS)
    length_m: float = real(lo=0.0, hi=100 * MAX_COORD_M)
    execution_time_s: float = real(lo=0.0, hi=MAX_TIME_S)
    complexity: float = real(lo=0.0, hi=1e12)
    xs_m: tuple[float, ...] = reals(max_len=MAX_PLAN_POINTS, lo=-MAX_COORD_M, hi=MAX_COORD_M)
    ys_m: tuple[float, ...] = reals(max_len=MAX_PLAN_POINTS, lo=-MAX_COORD_M, hi=MAX_COORD_M)

    def _check(self) -> None:
        if len(self.xs_m) != len(self.ys_m):
            raise FieldError(self.TYPE, "ys_m", "xs_m and ys_m must have one length")


@dataclass(frozen=True, slots=True, kw_only=True)
class ReservationsRequest(Message):
    """query payload for `host/reservations`: filter by agent (empty: all) and time window."""

    TYPE: ClassVar[str] = "reservations_request"

    filter_agent_id: str = text()
    t_from_s: float = real(lo=0.0, hi=MAX_TIME_S)


@dataclass(frozen=True, slots=True, kw_only=True)
class ReservationsReply(Message):
    """reply of `host/reservations`: one row per reservation, in parallel arrays."""

    TYPE: ClassVar[str] = "reservations_reply"

    version: int = integer()
    segment_ids: tuple[str, ...] = texts(max_len=MAX_PLAN_POINTS * 4)
    agent_ids: tuple[str, ...] = texts(max_len=MAX_PLAN_POINTS * 4, identifier=True)
    plan_ids: tuple[str, ...] = texts(max_len=MAX_PLAN_POINTS * 4)
    t_in_s: tuple[float, ...] = reals(max_len=MAX_PLAN_POINTS * 4, lo=0.0, hi=MAX_TIME_S)
    t_out_s: tuple[float, ...] = reals(max_len=MAX_PLAN_POINTS * 4, lo=0.0, allow_inf=True)

    def _check(self) -> None:
        n = len(self.segment_ids)
        if not n == len(self.agent_ids) == len(self.plan_ids) == len(self.t_in_s) == len(self.t_out_s):
            raise FieldError(self.TYPE, "segment_ids", "all reservation arrays must have one length")


MAX_STOPS = 64
MAX_TASKS_LISTED = 4096
TASK_STATES = frozenset({"queued", "assigned", "active", "done", "failed", "cancelled"})


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskSubmit(Message):
    """query payload for `host/task/submit` (agent_id: the operator's id): an ordered list of stops,
    each `dock:<n>`, `place:<name>` or `xy:<x>,<y>` (metres); optionally one agent, a priority
    (higher first) and an earliest start (mission seconds)."""

    TYPE: ClassVar[str] = "task_submit"

    stops: tuple[str, ...] = texts(max_len=MAX_STOPS)
    assign_to: str = optional_id()
    priority: int = integer(lo=-1000, hi=1000, default=0)
    earliest_start_s: float = real(lo=0.0, hi=MAX_TIME_S)
    request_id: str = text(max_len=64)
    agent_type: str = optional_id()  # only agents of this type may take it ("" = any)

    def _check(self) -> None:
        if not self.stops:
            raise FieldError(self.TYPE, "stops", "a task needs at least one stop")


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskCancel(Message):
    """query payload for `host/task/cancel`."""

    TYPE: ClassVar[str] = "task_cancel"

    task_id: str = text(identifier=True)


@dataclass(frozen=True, slots=True, kw_only=True)
class FleetCommand(Message):
    """query payload for `host/fleet/command`: `dismiss` an agent (out of service after its task)."""

    TYPE: ClassVar[str] = "fleet_command"

    action: str = text(choices=frozenset({"dismiss"}))
    target: str = text(identifier=True)


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskReply(Message):
    """reply of submit, cancel and fleet commands: `error` empty on success, else why refused."""

    TYPE: ClassVar[str] = "task_reply"

    task_id: str = text(max_len=64)
    error: str = text(max_len=1024)


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskQuery(Message):
    """query payload for `host/task/query`: one task (`task_id`), or a list filtered by state and
    agent (empty: any), newest first, at most `limit`."""

    TYPE: ClassVar[str] = "task_query"

    task_id: str = text(max_len=64)
    state: str = text(max_len=16)
    assigned: str = text(max_len=64)
    limit: int = integer(lo=1, hi=MAX_TASKS_LISTED, default=100)


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskList(Message):
    """reply of `host/task/query`: one row per task in parallel arrays (and the book's counts)."""

    TYPE: ClassVar[str] = "task_list"

    error: str = text(max_len=1024)
    task_ids: tuple[str, ...] = texts(max_len=MAX_TASKS_LISTED)
    states: tuple[str, ...] = texts(max_len=MAX_TASKS_LISTED)
    agents: tuple[str, ...] = texts(max_len=MAX_TASKS_LISTED)
    stops: tuple[str, ...] = texts(max_len=MAX_TASKS_LISTED)  # comma-joined
    stop_index: tuple[int, ...] = integers(max_len=MAX_TASKS_LISTED)
    priorities: tuple[int, ...] = integers(max_len=MAX_TASKS_LISTED, lo=-1000, hi=1000)
    submitted_s: tuple[float, ...] = reals(max_len=MAX_TASKS_LISTED, lo=0.0, hi=MAX_TIME_S)
    finished_s: tuple[float, ...] = reals(max_len=MAX_TASKS_LISTED, lo=-1.0, hi=MAX_TIME_S)
    whys: tuple[str, ...] = texts(max_len=MAX_TASKS_LISTED)
    count_states: tuple[str, ...] = texts(max_len=16, default=())
    count_values: tuple[int, ...] = integers(max_len=16, default=())

    def _check(self) -> None:
        n = len(self.task_ids)
        arrays = (self.states, self.agents, self.stops, self.stop_index, self.priorities, self.submitted_s,
                  self.finished_s, self.whys)  # fmt: skip
        if any(len(a) != n for a in arrays):
            raise FieldError(self.TYPE, "task_ids", "all task arrays must have one length")
        if len(self.count_states) != len(self.count_values):
            raise FieldError(self.TYPE, "count_states", "count arrays must have one length")


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskEvent(Message):
    """host → all on `host/task/events`: one task transition."""

    TYPE: ClassVar[str] = "task_event"

    task_id: str = text(identifier=True)
    state: str = text(choices=TASK_STATES)
    assigned: str = text(max_len=64)
    stop_index: int = integer(hi=MAX_STOPS)
    stops_total: int = integer(hi=MAX_STOPS)
    why: str = text(max_len=1024)
    sim_time_s: float = real(lo=0.0, hi=MAX_TIME_S)


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        Scan,
        MoveCommand,
        PlanCommand,
        StopCommand,
        AgentState,
        HostStatus,
        PlanRequest,
        PlanReply,
        ReservationsRequest,
        ReservationsReply,
        TaskSubmit,
        TaskCancel,
        FleetCommand,
        TaskReply,
        TaskQuery,
        TaskList,
        TaskEvent,
    )
}
