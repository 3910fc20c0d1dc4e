"""Codec round trips and every kind of bad payload, each raising the named ProtocolError."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import pytest

from corridor.protocol.codec import DEFAULT_MAX_BYTES, decode, encode
from corridor.protocol.errors import FieldError, PayloadTooLarge, ProtocolError, SchemaMismatch
from corridor.protocol.messages import (
    MESSAGE_TYPES,
    AgentState,
    FleetCommand,
    HostStatus,
    MoveCommand,
    PlanCommand,
    Scan,
    StopCommand,
    TaskCancel,
    TaskEvent,
    TaskList,
    TaskQuery,
    TaskReply,
    TaskSubmit,
)


def make_scan(**overrides: Any) -> Scan:
    values: dict[str, Any] = dict(
        agent_id="r1",
        seq=3,
        stamp_ns=10,
        step=2,
        x_m=1.5,
        y_m=2.5,
        heading_rad=0.3,
        n_sensors=16,
        max_range_m=10.0,
        ranges_m=tuple(float(i) / 2 for i in range(16)),
        contact=False,
        travelled_m=1.0,
    )
    values.update(overrides)
    return Scan(**values)


SAMPLES = [
    make_scan(),
    MoveCommand(agent_id="r2", seq=1, stamp_ns=2, step=4, direction_rad=-1.0, distance_m=3.5),
    PlanCommand(
        agent_id="r3",
        seq=1,
        stamp_ns=2,
        plan_id="p1",
        mission_index=0,
        epoch_ns=5,
        time_scale=2.0,
        times_s=(0.0, 1.0, 2.0),
        xs_m=(0.0, 1.0, 2.0),
        ys_m=(0.0, 0.0, 1.0),
        segment_ids=("a", "b"),
        t_in_s=(0.0, 1.0),
        t_out_s=(1.5, math.inf),
    ),
    StopCommand(agent_id="r1", seq=9, stamp_ns=1, reason="done"),
    AgentState(
        agent_id="r1",
        seq=5,
        stamp_ns=7,
        mode="executing",
        x_m=1.0,
        y_m=2.0,
        heading_rad=0.0,
        speed_mps=1.2,
        sim_time_s=3.0,
        plan_id="p1",
        progress=0.5,
        note="",
    ),
    HostStatus(
        agent_id="host",
        seq=1,
        stamp_ns=1,
        phase="exploring",
        step=3,
        agents_alive=("r1", "r2"),
        scans=12,
        coverage=0.4,
        pf_rms_error=0.1,
        message="",
    ),
    TaskSubmit(agent_id="op", seq=1, stamp_ns=2, stops=("dock:3", "xy:1.5,2"), assign_to="r2", priority=5,
               earliest_start_s=10.0, request_id="q1", agent_type="large"),  # fmt: skip
    TaskCancel(agent_id="op", seq=2, stamp_ns=3, task_id="t7"),
    FleetCommand(agent_id="op", seq=3, stamp_ns=4, action="dismiss", target="r3"),
    TaskReply(agent_id="host", seq=4, stamp_ns=5, task_id="t7", error=""),
    TaskQuery(agent_id="op", seq=5, stamp_ns=6, task_id="", state="queued", assigned="", limit=10),
    TaskList(agent_id="host", seq=6, stamp_ns=7, error="", task_ids=("t1",), states=("done",), agents=("r1",),
             stops=("dock:1,dock:2",), stop_index=(2,), priorities=(0,), submitted_s=(1.0,), finished_s=(9.0,),
             whys=("",), count_states=("done",), count_values=(1,)),  # fmt: skip
    TaskEvent(agent_id="host", seq=7, stamp_ns=8, task_id="t1", state="active", assigned="r1", stop_index=1,
              stops_total=2, why="", sim_time_s=4.5),  # fmt: skip
]


def raw(message: Any) -> dict[str, Any]:
    body = msgpack.unpackb(encode(message), raw=False)
    assert isinstance(body, dict)
    return body


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: m.TYPE)
def test_round_trip(message: Any) -> None:
    assert decode(encode(message)) == message


def test_every_message_type_has_a_sample() -> None:
    assert {m.TYPE for m in SAMPLES} >= set(MESSAGE_TYPES) - {
        "plan_request",
        "plan_reply",
        "reservations_request",
        "reservations_reply",
    }


def test_expect_rejects_other_type() -> None:
    with pytest.raises(ProtocolError, match="expected a move_command"):
        decode(encode(make_scan()), expect=MoveCommand)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("ranges_m", [1.0] * 15, "expected 16 values, got 15"),
        ("ranges_m", [1.0] * 15 + [math.nan], r"ranges_m\[15\].*finite"),
        ("ranges_m", [1.0] * 15 + [math.inf], r"ranges_m\[15\].*finite"),
        ("ranges_m", [1.0] * 15 + [-0.1], r"ranges_m\[15\].*outside"),
        ("ranges_m", [1.0] * 15 + [10.5], r"ranges_m\[15\].*beyond max_range_m"),
        ("ranges_m", [1.0] * 15 + ["x"], r"ranges_m\[15\].*expected a number"),
        ("ranges_m", 3.0, "expected an array"),
        ("x_m", "1.0", "'x_m'.*expected a number"),
        ("x_m", True, "'x_m'.*expected a number"),
        ("x_m", math.nan, "'x_m'.*finite"),
        ("seq", -1, "'seq'.*outside"),
        ("seq", 1.5, "'seq'.*expected an integer"),
        ("contact", 1, "'contact'.*expected a boolean"),
        ("agent_id", "r1/../r2", "'agent_id'.*not a valid id"),
        ("agent_id", "", "'agent_id'.*not a valid id"),
        ("n_sensors", 0, "'n_sensors'.*outside"),
    ],
)
def test_bad_field_is_named(field: str, value: Any, match: str) -> None:
    body = raw(make_scan())
    body[field] = value
    with pytest.raises(FieldError, match=match) as info:
        decode(msgpack.packb(body))
    assert info.value.field.startswith(field)


def test_missing_and_unknown_fields() -> None:
    body = raw(make_scan())
    del body["y_m"]
    with pytest.raises(FieldError, match="'y_m': missing"):
        decode(msgpack.packb(body))
    body = raw(make_scan())
    body["extra"] = 1
    with pytest.raises(FieldError, match="'extra': unknown field"):
        decode(msgpack.packb(body))


def test_schema_version_and_type() -> None:
    body = raw(make_scan())
    body["schema"] = 99
    with pytest.raises(SchemaMismatch, match="schema version 99"):
        decode(msgpack.packb(body))
    body = raw(make_scan())
    del body["schema"]
    with pytest.raises(SchemaMismatch):
        decode(msgpack.packb(body))
    body = raw(make_scan())
    body["type"] = "teleport"
    with pytest.raises(ProtocolError, match="unknown message type 'teleport'"):
        decode(msgpack.packb(body))


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x93\x01\x02\x03", msgpack.packb("scan"), b"\x81\x01\x02"])
def test_garbage_is_a_protocol_error(payload: bytes) -> None:
    with pytest.raises(ProtocolError) as info:
        decode(payload)
    assert len(str(info.value)) < 200


def test_error_message_stays_short_for_big_garbage() -> None:
    with pytest.raises(ProtocolError) as info:
        decode(b"\x00" * 50_000)
    assert len(str(info.value)) < 200


def test_oversized_payload_rejected_before_parsing() -> None:
    body = raw(make_scan())
    body["note_padding"] = "x" * (DEFAULT_MAX_BYTES + 10)
    with pytest.raises(PayloadTooLarge):
        decode(msgpack.packb(body))
    with pytest.raises(PayloadTooLarge):
        decode(b"\x00" * (64 * 1024 * 1024))


def test_plan_cross_field_rules() -> None:
    good = SAMPLES[2]
    assert isinstance(good, PlanCommand)
    body = raw(good)
    body["times_s"] = [0.0, 2.0, 1.0]
    with pytest.raises(FieldError, match="strictly increasing"):
        decode(msgpack.packb(body))
    body = raw(good)
    body["t_out_s"] = [1.5]
    with pytest.raises(FieldError, match="one length"):
        decode(msgpack.packb(body))
    body = raw(good)
    body["t_in_s"] = [0.0, math.inf]
    with pytest.raises(FieldError, match=r"t_in_s\[1\].*finite"):
        decode(msgpack.packb(body))


def test_construction_validates_too() -> None:
    with pytest.raises(FieldError, match="ranges_m"):
        make_scan(ranges_m=(1.0,))


def test_task_messages_refuse_what_they_cannot_mean() -> None:
    with pytest.raises(FieldError, match="at least one stop"):
        TaskSubmit(agent_id="op", seq=1, stamp_ns=2, stops=(), earliest_start_s=0.0, request_id="")
    with pytest.raises(FieldError, match="priority"):
        TaskSubmit(agent_id="op", seq=1, stamp_ns=2, stops=("dock:1",), priority=10**6, earliest_start_s=0.0,
                   request_id="")  # fmt: skip
    with pytest.raises(FieldError, match="action"):
        FleetCommand(agent_id="op", seq=1, stamp_ns=2, action="explode", target="r1")
    with pytest.raises(FieldError, match="one length"):
        TaskList(agent_id="host", seq=1, stamp_ns=2, error="", task_ids=("t1",), states=(), agents=(), stops=(),
                 stop_index=(), priorities=(), submitted_s=(), finished_s=(), whys=())  # fmt: skip
