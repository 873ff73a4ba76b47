"""What the agent's tick loop measured, and the counters of the ``stats`` log line.

``RuntimeStats.summary`` and ``transport_counters`` are the fields of the agent's ``stats``
and ``stopped`` log lines (read by ``bench/runtime.py`` and the tests).
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class Samples:
    """The last ``capacity`` samples of a timing [s], in a preallocated float64 ring: an
    append is one item store, and a summary copies one array instead of converting a deque of
    Python floats (with 400 000 samples that conversion was most of a 16 ms stats line in the
    tick loop)."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: must be >= 1, got {capacity}")
        self._values = np.empty(capacity)
        self._count = 0  # samples ever appended

    @property
    def capacity(self) -> int:
        return self._values.shape[0]

    def append(self, value: float) -> None:
        self._values[self._count % self._values.shape[0]] = value
        self._count += 1

    def extend(self, values: Iterable[float]) -> None:
        for value in values:
            self.append(value)

    def __len__(self) -> int:
        return min(self._count, self._values.shape[0])

    def array(self) -> np.ndarray:
        """A copy of the kept samples, oldest first."""
        capacity = self._values.shape[0]
        if self._count <= capacity:
            return self._values[:self._count].copy()
        start = self._count % capacity
        return np.concatenate([self._values[start:], self._values[:start]])

    def __iter__(self) -> Iterator[float]:
        return iter(self.array().tolist())


@dataclass
class RuntimeStats:
    """What the loop measured. Times in wall seconds."""

    ticks: int = 0
    skipped_ticks: int = 0
    """Ticks not run because the loop was late by more than a whole tick."""
    gather_misses: int = 0
    """Ticks where some awaited neighbour's tick-k state had not arrived by the deadline."""
    hold_ticks: int = 0
    estop_ticks: int = 0
    hal_fault_ticks: int = 0
    """Ticks held because the HAL reported bad health (or failed)."""
    decide_errors: int = 0
    links_broken: int = 0
    dead_declared: int = 0
    start_lateness_s: Samples = field(default_factory=lambda: Samples(100_000))
    """Per tick: how late the tick started after its nominal wall time (jitter)."""
    loop_time_s: Samples = field(default_factory=lambda: Samples(100_000))
    """Per tick: from the tick's nominal start to the HAL command."""
    latency_s: Samples = field(default_factory=lambda: Samples(200_000))
    """Per fresh neighbour state: receive time minus the sender's publish time (same clock)."""

    def count_mode(self, mode: str, hal_fault: bool) -> None:
        """Count a tick decided in ``mode`` (``estop``, ``hold`` or ``run``); a hold for a
        HAL fault also counts as a HAL fault tick."""
        if mode == "estop":
            self.estop_ticks += 1
        elif mode == "hold":
            self.hold_ticks += 1
            if hal_fault:
                self.hal_fault_ticks += 1

    def summary(self) -> dict[str, Any]:
        """The counters, and the 50th / 99th percentiles of the timings in milliseconds
        (None before the first sample)."""
        jitter, loop, latency = (_p50_p99_ms(values) for values in
                                 (self.start_lateness_s, self.loop_time_s, self.latency_s))
        return {
            "ticks": self.ticks,
            "skipped_ticks": self.skipped_ticks,
            "gather_misses": self.gather_misses,
            "hold_ticks": self.hold_ticks,
            "estop_ticks": self.estop_ticks,
            "hal_fault_ticks": self.hal_fault_ticks,
            "decide_errors": self.decide_errors,
            "links_broken": self.links_broken,
            "dead_declared": self.dead_declared,
            "jitter_p50_ms": jitter[0],
            "jitter_p99_ms": jitter[1],
            "loop_p50_ms": loop[0],
            "loop_p99_ms": loop[1],
            "latency_p50_ms": latency[0],
            "latency_p99_ms": latency[1],
        }


def percentiles(values: np.ndarray, quantiles_percent: tuple[float, ...]) -> list[float]:
    """``np.percentile(values, q)`` for each q (its default, linear interpolation between the
    two order statistics round the virtual index q/100 (n - 1)), by one ``np.partition``:
    ``np.percentile`` goes through ``np.unique``, whose first call imports ``numpy.ma``
    (17 ms hot, in the tick loop at the first stats line). ``values`` (n,) non-empty, finite;
    it is partitioned in place."""
    count = values.shape[0]
    positions = [q / 100.0 * (count - 1) for q in quantiles_percent]
    below = [min(int(np.floor(position)), count - 1) for position in positions]
    above = [min(index + 1, count - 1) for index in below]
    values.partition(sorted(set(below + above)))
    return [float(values[low] + (values[high] - values[low]) * (position - low))
            for position, low, high in zip(positions, below, above)]


def _p50_p99_ms(values: Samples) -> tuple[float | None, float | None]:
    """The 50th and 99th percentiles of ``values`` [s] in milliseconds, rounded to 1 us (None,
    None when empty). One copy of the samples and one selection for both (the stats line runs
    in the tick loop)."""
    if not len(values):
        return None, None
    p50, p99 = percentiles(values.array(), (50.0, 99.0))
    return round(p50 * 1000, 3), round(p99 * 1000, 3)


def transport_counters(transport: Any) -> dict[str, Any]:
    """The transport's receive counters for the log (``{}`` if it has no ``statistics()``
    or that fails): states received and accepted, rejections by reason, injected drops by
    kind (the nonzero ones), callback errors."""
    statistics = getattr(transport, "statistics", None)
    if statistics is None:
        return {}
    try:
        s = statistics()
    except Exception:
        return {}
    return {
        "states_received": s.states_received,
        "states_accepted": s.states_accepted,
        "rejected": dict(s.rejections),
        "duplicates": getattr(s, "duplicates", 0),
        "injected_drops": {k: v for k, v in s.injected_drops.items() if v},
        "callback_errors": s.callback_errors,
        "estop_rejected": dict(getattr(s, "estop_rejected", {}) or {}),
        "tokens_ignored": getattr(s, "tokens_ignored", 0),
        **({"datagrams": dict(s.datagrams)} if getattr(s, "datagrams", None) else {}),
    }


class Every:
    """True once every ``period_s`` [s] of a clock: ``due(now_s)`` (counting from ``start_s``)."""

    def __init__(self, period_s: float, start_s: float) -> None:
        self.period_s = period_s
        self.last_s = start_s

    def due(self, now_s: float) -> bool:
        """True if ``period_s`` has passed since the last time this was True (or the start)."""
        if now_s - self.last_s >= self.period_s:
            self.last_s = now_s
            return True
        return False
