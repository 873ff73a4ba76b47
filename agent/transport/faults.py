"""Deliberate degradation of received state samples: drops, partitions, added delay.

Sits between the network and a transport's table, so tests and ``tether launch --drop P``
can degrade the network on purpose. It acts on state (and beacon) samples only: e-stop,
liveliness and truth always pass, so a partitioned (``deaf_to``) peer goes stale, not dead;
kernel-level faults (the netns tests) are what exercise the liveliness lease.
"""
from __future__ import annotations

import random
import threading
import time
from collections import deque
from typing import Callable

from pydantic import BaseModel, ConfigDict

from agent.ranges import Seed, bounded


class FaultConfig(BaseModel):
    """Deliberate degradation of received state messages (tests, ``tether launch --drop``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    drop_probability: bounded(0.0, 1.0) = 0.0
    """Probability that one received state sample is dropped, independently per sample."""
    added_delay_s: bounded(0.0, 60.0, "s") = 0.0
    """Extra delay before a received state sample reaches the table, seconds."""
    deaf_to: frozenset[str] = frozenset()
    """Robot ids whose states this agent never hears (a one-way partition)."""
    seed: Seed | None = None
    """Seed of the drop decisions (None: from the OS)."""


class FaultLayer:
    """Decides, per received state sample, whether it is dropped and how long it is held.

    Thread-safe; :meth:`reconfigure` changes the faults of a running transport. Subclass
    and override :meth:`decide` for other fault patterns (e.g. bursts).
    """

    def __init__(self, config: FaultConfig = FaultConfig()) -> None:
        self._lock = threading.Lock()
        self._config = config
        self._random = random.Random(config.seed)

    @property
    def config(self) -> FaultConfig:
        """The faults in force."""
        return self._config

    @property
    def added_delay_s(self) -> float:
        """Delay added to every delivered state sample, seconds."""
        return self._config.added_delay_s

    def reconfigure(self, config: FaultConfig) -> None:
        """Replace the faults in force (the random stream is re-seeded if a seed is given)."""
        with self._lock:
            self._config = config
            if config.seed is not None:
                self._random = random.Random(config.seed)

    def decide(self, sender_id: str) -> str | None:
        """None to deliver a state sample from ``sender_id``, or the reason it is dropped:
        ``"partition"`` (sender in ``deaf_to``) or ``"drop"`` (random loss)."""
        with self._lock:
            if sender_id in self._config.deaf_to:
                return "partition"
            probability = self._config.drop_probability
            if probability > 0.0 and self._random.random() < probability:
                return "drop"
        return None


class DelayLine:
    """Holds ``(sender id, payload)`` items for a given delay, then hands them to
    ``deliver`` on one worker thread, in order. Bounded: when ``capacity`` items wait, the
    oldest is dropped. Times are ``time.monotonic()`` seconds.

    The worker thread starts with the delay line: create it only once whatever owns it is
    sure to call :meth:`stop` (which is safe to call twice).
    """

    def __init__(self, deliver: Callable[..., None], capacity: int = 4096) -> None:
        self._deliver = deliver
        self._items: deque[tuple[float, str, bytes, tuple]] = deque()
        self._capacity = capacity
        self._condition = threading.Condition()
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="tether-fault-delay", daemon=True)
        self._thread.start()

    def push(self, delay_s: float, sender_id: str, payload: bytes, *extra: object) -> bool:
        """Call ``deliver(sender_id, payload, *extra)`` after ``delay_s`` seconds. True if
        the line was full and its oldest item was dropped to make room."""
        with self._condition:
            overflowed = len(self._items) >= self._capacity
            if overflowed:
                self._items.popleft()
            self._items.append((time.monotonic() + delay_s, sender_id, payload, extra))
            self._condition.notify()
        return overflowed

    def _run(self) -> None:
        while True:
            with self._condition:
                while not self._stopped and not self._items:
                    self._condition.wait()
                if self._stopped:
                    return
                due_s, sender_id, payload, extra = self._items[0]
                wait_s = due_s - time.monotonic()
                if wait_s > 0:
                    self._condition.wait(wait_s)
                    continue
                self._items.popleft()
            self._deliver(sender_id, payload, *extra)

    def stop(self) -> None:
        """Drop what is still held and end the worker thread (waits up to 2 s)."""
        with self._condition:
            self._stopped = True
            self._condition.notify_all()
        self._thread.join(timeout=2.0)
