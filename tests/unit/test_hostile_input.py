"""Validation by meaning, incarnations and fair inboxes (issue 10), without Zenoh."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import msgpack
import numpy as np
import pytest

from corridor.protocol.codec import decode, encode
from corridor.protocol.errors import FieldError
from corridor.protocol.messages import AgentState, HostStatus, PlanCommand, Scan
from corridor.protocol.sequence import (
    ACCEPTED,
    FUTURE_INCARNATION,
    OLD_INCARNATION,
    SEQ_JUMP,
    STALE_SEQ,
    UNANNOUNCED_INCARNATION,
    SequenceGate,
)
from corridor.protocol.transport import BACKLOG, OVERFLOW, Inbox
from corridor.traffic.admission import (
    OUTSIDE_MAP,
    SENSOR_COUNT,
    SPEED_LIMIT,
    TELEPORT,
    TIME_BACKWARDS,
    TIME_WINDOW,
    DropLedger,
    Limits,
    MapExtent,
    Report,
    check_scan,
    check_state,
)
from corridor.traffic.execution import MAX_SEPARATION_SAMPLES, min_separation

NOW = 1_700_000_000 * 10**9


def scan(**overrides: Any) -> Scan:
    values: dict[str, Any] = dict(
        agent_id="r1", seq=1, stamp_ns=NOW, incarnation=NOW - 10**9, step=0, x_m=1.0, y_m=1.0, heading_rad=0.0,
        n_sensors=16, max_range_m=10.0, ranges_m=(1.0,) * 16, contact=False, travelled_m=0.0,
    )  # fmt: skip
    values.update(overrides)
    return Scan(**values)


def state(**overrides: Any) -> AgentState:
    values: dict[str, Any] = dict(
        agent_id="r1", seq=1, stamp_ns=NOW, mode="executing", x_m=1.0, y_m=1.0, heading_rad=0.0, speed_mps=1.0,
        sim_time_s=5.0, plan_id="p1", progress=0.5, note="",
    )  # fmt: skip
    values.update(overrides)
    return AgentState(**values)


# -- bounds by meaning in the messages -----------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "field", "value"),
    [
        (scan, "x_m", 1e300),
        (scan, "y_m", -4.7e18),
        (scan, "seq", 2**60),
        (state, "sim_time_s", 1e9),
        (state, "x_m", 1e6),
        (state, "speed_mps", 1e3),
    ],
)
def test_values_beyond_what_they_can_mean_are_refused(make: Any, field: str, value: Any) -> None:
    body = msgpack.unpackb(encode(make()))
    body[field] = value
    with pytest.raises(FieldError) as raised:
        decode(msgpack.packb(body))
    assert raised.value.field == field


def test_plan_points_are_bounded() -> None:
    with pytest.raises(FieldError, match="xs_m"):
        PlanCommand(
            agent_id="r1", seq=1, stamp_ns=1, plan_id="p", mission_index=0, epoch_ns=1, time_scale=1.0,
            times_s=(0.0, 1.0), xs_m=(0.0, 2e5), ys_m=(0.0, 0.0), segment_ids=(), t_in_s=(), t_out_s=(),
        )  # fmt: skip


def test_incarnation_defaults_and_older_payloads_decode() -> None:
    body = msgpack.unpackb(encode(scan()))
    del body["incarnation"]
    assert decode(msgpack.packb(body), expect=Scan).incarnation == 0
    assert decode(encode(scan()), expect=Scan).incarnation == NOW - 10**9


def test_host_status_carries_the_drop_table() -> None:
    status = HostStatus(
        agent_id="host", seq=1, stamp_ns=1, phase="exploring", step=0, agents_alive=("r1",), scans=0, coverage=0.0,
        pf_rms_error=0.0, message="", dropped_reasons=("seq_jump", "outside_map"), dropped_agents=("r1", "r2"),
        dropped_counts=(3, 4),
    )  # fmt: skip
    assert decode(encode(status), expect=HostStatus) == status
    with pytest.raises(FieldError):
        HostStatus(
            agent_id="host", seq=1, stamp_ns=1, phase="exploring", step=0, agents_alive=(), scans=0, coverage=0.0,
            pf_rms_error=0.0, message="", dropped_reasons=("x",), dropped_agents=(), dropped_counts=(),
        )  # fmt: skip


# -- incarnations ------------------------------------------------------------------------------


def test_seq_far_ahead_is_rejected_not_adopted() -> None:
    gate = SequenceGate()
    born = NOW - 10 * 10**9
    assert gate.admit("r1", born, 1, NOW) == ACCEPTED
    assert gate.admit("r1", born, 10**12, NOW) == SEQ_JUMP
    assert gate.admit("r1", born, 10**6, NOW + 10**6) == SEQ_JUMP
    assert gate.admit("r1", born, 2, NOW + 10**8) == ACCEPTED  # the real ones keep flowing
    assert gate.admit("r1", born, 2, NOW + 10**8) == STALE_SEQ
    assert gate.admit("r1", born, 50, NOW + 2 * 10**8) == ACCEPTED  # a few lost: fine


def test_first_message_cannot_lock_out_the_real_sender() -> None:
    gate = SequenceGate()
    born = NOW - 10 * 10**9
    assert gate.admit("r1", born, 10**12, NOW) == SEQ_JUMP  # more than it could have counted since born
    assert gate.admit("r1", 1, 10**12, NOW) == ACCEPTED  # a forged ancient life as the first message ...
    gate.announce("r1")
    assert gate.admit("r1", born, 5, NOW) == ACCEPTED  # ... is superseded by the real, newer one


def test_a_restarted_sender_is_readmitted_and_old_lives_are_stale() -> None:
    gate = SequenceGate()
    first, second = NOW - 100 * 10**9, NOW - 10**9
    for seq in range(1, 500):
        assert gate.admit("r1", first, seq, NOW) == ACCEPTED
    assert gate.admit("r1", second, 1, NOW) == UNANNOUNCED_INCARNATION  # a claim alone is not a restart
    gate.announce("r1")  # its liveliness token came again
    assert gate.admit("r1", second, 1, NOW) == ACCEPTED
    assert gate.restarts == {"r1": 1}
    assert gate.admit("r1", first, 500, NOW) == OLD_INCARNATION
    assert gate.admit("r1", NOW + 3600 * 10**9, 1, NOW) == FUTURE_INCARNATION
    assert gate.incarnation_of("r1") == second


# -- admission with the host's map and clock -----------------------------------------------------


def test_admission_by_map_clock_and_limits() -> None:
    extent = MapExtent(width_m=48.0, height_m=32.0, margin_m=1.0)
    grid_extent = MapExtent(width_m=48.0, height_m=32.0, margin_m=0.0)
    limits = Limits(max_speed_mps=3.0)
    scan_args = dict(n_sensors=16, max_range_m=10.0, expected_sensors=16, expected_max_range_m=10.0)
    assert check_scan(grid_extent, x_m=10.0, y_m=10.0, **scan_args) is None  # type: ignore[arg-type]
    assert check_scan(grid_extent, x_m=48.0, y_m=10.0, **scan_args) == OUTSIDE_MAP  # type: ignore[arg-type]
    assert check_scan(grid_extent, x_m=1e5, y_m=10.0, **scan_args) == OUTSIDE_MAP  # type: ignore[arg-type]
    bad_count = dict(scan_args, n_sensors=15)
    assert check_scan(grid_extent, x_m=1.0, y_m=1.0, **bad_count) == SENSOR_COUNT  # type: ignore[arg-type]

    def verdict(t: float, x: float, speed: float = 1.0, previous: Report | None = None) -> str | None:
        return check_state(extent, limits, now_s=100.0, t_s=t, x_m=x, y_m=5.0, speed_mps=speed, previous=previous)

    assert verdict(100.0, 10.0) is None
    assert verdict(48.5, 10.0) is None  # a little behind
    assert verdict(1e9, 10.0) == TIME_WINDOW  # a clock skewed by a day, or forged
    assert verdict(100.0, 60.0) == OUTSIDE_MAP
    assert verdict(100.0, 10.0, speed=50.0) == SPEED_LIMIT
    last = Report(t_s=99.0, x_m=10.0, y_m=5.0)
    assert verdict(100.0, 12.0, previous=last) is None
    assert verdict(100.0, 40.0, previous=last) == TELEPORT
    assert verdict(98.0, 10.0, previous=last) == TIME_BACKWARDS


def test_drop_ledger_is_bounded_in_agents() -> None:
    ledger = DropLedger(max_agents=3)
    for i in range(100):
        ledger.count("outside_map", f"x{i}")
    ledger.count("seq_jump", "x0", 5)
    assert ledger.total() == 105
    assert set(ledger.by_agent()) == {"x0", "x1", "x2", "*"}
    assert ledger.by_reason() == {"outside_map": 100, "seq_jump": 5}


def test_min_separation_is_bounded_whatever_the_span() -> None:
    """One report at sim time 1e9 asked for 149 GiB; the clock is capped instead."""
    far = {
        "a": (np.array([0.0, 10.0, 1e9]), np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0])),
        "b": (np.array([0.0, 10.0]), np.array([5.0, 5.0]), np.array([0.0, 0.0])),
    }
    result = min_separation(far, {"a": 0.25, "b": 0.25})
    assert math.isclose(result.margin_m, 4.5)
    assert MAX_SEPARATION_SAMPLES <= 200_000


# -- fair inboxes ------------------------------------------------------------------------------


async def test_a_flooding_sender_evicts_only_its_own_items() -> None:
    loop = asyncio.get_running_loop()
    inbox: Inbox[tuple[str, int]] = Inbox(loop, maxsize=100, per_sender=10, sender_of=lambda item: item[0])
    inbox.push_threadsafe(("r2", 0))
    for i in range(10_000):
        inbox.push_threadsafe(("r1", i))
    inbox.push_threadsafe(("r3", 0))
    await asyncio.sleep(0.05)
    got = []
    while (item := inbox.get_nowait()) is not None:
        got.append(item)
    assert ("r2", 0) in got and ("r3", 0) in got
    assert len([i for s, i in got if s == "r1"]) == 10  # at most its share
    drops = inbox.drops_by_sender()
    assert set(drops) <= {(OVERFLOW, "r1"), (BACKLOG, "r1")}
    assert inbox.offered == inbox.delivered + inbox.dropped + inbox.qsize() == 10_002


async def test_round_robin_between_senders() -> None:
    loop = asyncio.get_running_loop()
    inbox: Inbox[tuple[str, int]] = Inbox(loop, maxsize=1000, sender_of=lambda item: item[0])
    for i in range(5):
        inbox.push_threadsafe(("a", i))
    inbox.push_threadsafe(("b", 0))
    await asyncio.sleep(0.01)
    first_two = [await inbox.get(), await inbox.get()]
    assert {s for s, _ in first_two} == {"a", "b"}


def test_arrival_is_credited_only_when_the_track_leads_there() -> None:
    from corridor.traffic.admission import (
        ARRIVAL_EARLY,
        ARRIVAL_JUMP,
        ARRIVAL_OFF_PLAN,
        ARRIVAL_UNSEEN,
        check_arrival,
    )

    limits = Limits(max_speed_mps=3.0)

    def verdict(t: float, x: float, previous: Report | None) -> str | None:
        return check_arrival(limits, plan_end_s=50.0, plan_end_xy=(10.0, 5.0), t_s=t, x_m=x, y_m=5.0,
                             previous=previous)  # fmt: skip

    near = Report(t_s=49.9, x_m=9.9, y_m=5.0)
    assert verdict(50.0, 10.0, near) is None
    assert verdict(70.0, 10.0, near) is None  # late is fine
    assert verdict(50.0, 12.0, near) == ARRIVAL_OFF_PLAN
    assert verdict(30.0, 10.0, Report(t_s=29.9, x_m=9.9, y_m=5.0)) == ARRIVAL_EARLY
    assert verdict(50.0, 10.0, None) == ARRIVAL_UNSEEN
    assert verdict(50.0, 10.0, Report(t_s=49.9, x_m=40.0, y_m=5.0)) == ARRIVAL_JUMP


def test_thread_inbox_is_fair_and_counts_every_drop() -> None:
    from corridor.protocol.transport import ThreadInbox

    inbox: ThreadInbox[tuple[str, int]] = ThreadInbox(maxsize=100, per_sender=10, sender_of=lambda item: item[0])
    inbox.push(("r2", 0))
    for i in range(5000):
        inbox.push(("r1", i))
    inbox.push(("r3", 0))
    batch = inbox.get_batch(max_items=1000, timeout_s=0.0)
    assert ("r2", 0) in batch and ("r3", 0) in batch
    assert [i for s, i in batch if s == "r1"] == list(range(4990, 5000))  # its freshest ten
    assert inbox.drops_by_sender() == {(OVERFLOW, "r1"): 4990}
    assert inbox.offered == inbox.delivered + inbox.dropped + inbox.qsize() == 5002

