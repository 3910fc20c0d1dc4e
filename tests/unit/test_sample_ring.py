"""The host's measurement rings: the newest samples in order, in memory that does not grow."""

from __future__ import annotations

import tracemalloc

import pytest

from corridor.host.fleet import FleetMetrics, SampleRing


def test_newest_in_order_across_the_wrap() -> None:
    ring = SampleRing(5)
    assert len(ring.newest(3)) == 0 and len(ring) == 0
    ring.extend([1.0, 2.0, 3.0])
    assert ring.newest(2).tolist() == [2.0, 3.0] and ring.newest(10).tolist() == [1.0, 2.0, 3.0]
    ring.extend([4.0, 5.0, 6.0, 7.0])  # 1 and 2 are gone
    assert ring.count == 7 and len(ring) == 5
    assert list(ring) == [3.0, 4.0, 5.0, 6.0, 7.0]
    assert ring.newest(3).tolist() == [5.0, 6.0, 7.0]
    assert len(ring.newest(0)) == 0 and len(ring.newest(-4)) == 0


def test_capacity_must_be_positive() -> None:
    with pytest.raises(ValueError, match="capacity"):
        SampleRing(0)


def test_memory_does_not_grow_with_samples() -> None:
    """A deque(maxlen=200_000) grows by ~32 bytes a sample until full (3 MB for these 100,000):
    the soak's RSS slope. The ring's memory is all there from the start."""
    metrics = FleetMetrics()
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for i in range(100_000):
            metrics.loop_lag_ms.append(i * 1e-3)
        metrics.state_latency_ms.extend([0.5] * 1000)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 64_000, f"grew by {after - before} bytes"
    assert metrics.loop_lag_ms.newest(2).tolist() == [99.998, 99.999]
