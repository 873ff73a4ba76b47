"""agent/stats.py: what the loop counts, the summary of the stats log line, its period."""
from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.stats import Every, RuntimeStats, Samples, percentiles, transport_counters


def test_modes_are_counted_hal_fault_holds_separately():
    stats = RuntimeStats()
    for mode, fault in (("run", False), ("hold", False), ("hold", True), ("estop", True), ("estop", False)):
        stats.count_mode(mode, fault)
    assert (stats.hold_ticks, stats.hal_fault_ticks, stats.estop_ticks) == (2, 1, 2)


def test_summary_gives_percentiles_in_milliseconds_and_none_before_any_sample():
    stats = RuntimeStats(ticks=3)
    summary = stats.summary()
    assert summary["ticks"] == 3 and summary["jitter_p50_ms"] is None and summary["latency_p99_ms"] is None
    stats.start_lateness_s.extend([0.001, 0.002, 0.003])
    stats.latency_s.extend([0.0005] * 99 + [0.1])
    summary = stats.summary()
    assert summary["jitter_p50_ms"] == pytest.approx(2.0)
    assert summary["latency_p50_ms"] == pytest.approx(0.5)
    assert summary["latency_p99_ms"] > 0.5
    assert list(summary) == ["ticks", "skipped_ticks", "gather_misses", "hold_ticks", "estop_ticks",
                             "hal_fault_ticks", "decide_errors", "links_broken", "dead_declared",
                             "jitter_p50_ms", "jitter_p99_ms", "loop_p50_ms", "loop_p99_ms",
                             "latency_p50_ms", "latency_p99_ms"]


@settings(max_examples=200, deadline=None)
@given(capacity=st.integers(1, 8), values=st.lists(st.floats(-1e3, 1e3), max_size=30))
def test_samples_keep_the_last_capacity_values_oldest_first_as_a_bounded_deque(capacity, values):
    samples, reference = Samples(capacity), deque(maxlen=capacity)
    for value in values:
        samples.append(value)
        reference.append(value)
        assert len(samples) == len(reference)
    assert samples.array().tolist() == list(reference) == list(samples)
    samples.array().fill(0.5)  # a copy: what the summary partitions leaves the ring as it was
    assert samples.array().tolist() == list(reference)


def test_samples_refuse_a_capacity_below_one():
    with pytest.raises(ValueError, match="capacity"):
        Samples(0)


@dataclass
class Statistics:
    states_received: int = 5
    states_accepted: int = 4
    rejections: Counter = field(default_factory=lambda: Counter({"old_seq": 1}))
    injected_drops: dict = field(default_factory=lambda: {"drop": 2, "partition": 0})
    callback_errors: int = 0
    duplicates: int = 3


class WithStatistics:
    def __init__(self, fail: bool = False) -> None:
        self.fail = fail

    def statistics(self) -> Statistics:
        if self.fail:
            raise RuntimeError("closed")
        return Statistics()


def test_transport_counters_only_nonzero_drops_and_nothing_without_statistics():
    assert transport_counters(WithStatistics()) == {
        "states_received": 5, "states_accepted": 4, "rejected": {"old_seq": 1}, "duplicates": 3,
        "injected_drops": {"drop": 2}, "callback_errors": 0, "estop_rejected": {}, "tokens_ignored": 0}
    assert transport_counters(object()) == {}
    assert transport_counters(WithStatistics(fail=True)) == {}


def test_every_is_due_once_per_period():
    every = Every(10.0, start_s=100.0)
    assert [every.due(t) for t in (105.0, 110.0, 115.0, 119.9, 120.0)] == [False, True, False, False, True]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(min_value=-1e3, max_value=1e3, allow_nan=False), min_size=1, max_size=300),
       st.lists(st.floats(min_value=0.0, max_value=100.0), min_size=1, max_size=4))
def test_percentiles_are_numpys_linear_percentiles(values, quantiles):
    expected = np.percentile(np.array(values), quantiles)
    got = percentiles(np.array(values), tuple(quantiles))
    assert got == pytest.approx(list(expected), rel=1e-12, abs=1e-9)
