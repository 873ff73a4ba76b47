"""A CPU wake-up latency request (Linux PM QoS) held while an agent runs.

A tick loop sleeps most of each tick and wakes many times in it (its publish phase, every
neighbour's datagram). An idle CPU halts; on the machines we measured (a VM whose guest
idles with ``haltpoll``) the code that runs right after the wake-up runs several times
slower: decoding and checking one datagram state took 112 us after a 12 ms sleep against
18 us back to back (docs/benchmarks.md, Runtime findings). Writing a latency in
microseconds to ``/dev/cpu_dma_latency`` and keeping the file open asks the kernel to use
only idle states that are left within that time (0: never halt, poll); the request ends
when the file is closed, which the kernel does for a process that dies, so nothing outlives
the agent. The kernel applies the smallest request of all holders, system wide.

It costs power (idle CPUs poll instead of sleeping), so it is off unless configured
(``cpu_latency_us`` of the robot config, ``--cpu-latency-us``). Without the right to open the
device (not root, a container without it) the agent runs as it would without the request
and says so once.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path
from types import TracebackType

PM_QOS_DEVICE = Path("/dev/cpu_dma_latency")
MAX_CPU_LATENCY_US = 1_000_000
"""Largest request accepted [us]: above a second no idle state is excluded anyway."""


class CpuLatencyRequest:
    """``with CpuLatencyRequest(us):`` holds a PM QoS request of ``us`` microseconds.

    ``held`` says whether the kernel took it; ``error`` why not (one line), else None.
    """

    def __init__(self, latency_us: int, device: Path = PM_QOS_DEVICE) -> None:
        if not (0 <= latency_us <= MAX_CPU_LATENCY_US):
            raise ValueError(f"cpu latency must be within [0, {MAX_CPU_LATENCY_US}] us, got {latency_us}")
        self.latency_us = int(latency_us)
        self.device = Path(device)
        self.held = False
        self.error: str | None = None
        self._descriptor: int | None = None

    def __enter__(self) -> "CpuLatencyRequest":
        try:
            descriptor = os.open(self.device, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as error:
            self.error = f"cannot open {self.device}: {error.strerror}"
            return self
        try:
            os.write(descriptor, struct.pack("=i", self.latency_us))  # the binary form: a native s32
        except OSError as error:
            os.close(descriptor)
            self.error = f"cannot write {self.device}: {error.strerror}"
            return self
        self._descriptor, self.held = descriptor, True
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        if self._descriptor is not None:
            os.close(self._descriptor)  # the request ends here
            self._descriptor, self.held = None, False


def current_cpu_latency_us(device: Path = PM_QOS_DEVICE) -> int:
    """The latency the kernel applies now [us] (the smallest held request; 2e9 with none)."""
    return struct.unpack("=i", device.read_bytes()[:4])[0]
