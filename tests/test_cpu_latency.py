"""agent/cpu_latency.py: the PM QoS request is written as the kernel's binary form, held
while the context is open and ended by closing; on the real device (root) the kernel's
applied latency follows it; a device that cannot be opened leaves the run going, with why."""
from __future__ import annotations

import os
import struct
from pathlib import Path

import pytest

from agent.cpu_latency import MAX_CPU_LATENCY_US, PM_QOS_DEVICE, CpuLatencyRequest, current_cpu_latency_us


def test_the_request_is_a_native_s32_written_once_and_closed_on_exit(tmp_path):
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    with CpuLatencyRequest(25, device) as request:
        assert request.held and request.error is None
        assert struct.unpack("=i", device.read_bytes()) == (25,)
        descriptor = request._descriptor
        os.fstat(descriptor)  # open while held
    assert not request.held
    with pytest.raises(OSError):
        os.fstat(descriptor)  # closed: the kernel ends the request with the file


def test_a_device_that_cannot_be_opened_is_reported_not_raised(tmp_path):
    with CpuLatencyRequest(0, tmp_path / "missing" / "cpu_dma_latency") as request:
        assert not request.held
        assert "cannot open" in request.error and "missing" in request.error


@pytest.mark.parametrize("latency_us", [-1, MAX_CPU_LATENCY_US + 1])
def test_a_latency_out_of_range_names_the_range(latency_us):
    with pytest.raises(ValueError, match=r"\[0, 1000000\] us"):
        CpuLatencyRequest(latency_us)


@pytest.mark.skipif(not os.access(PM_QOS_DEVICE, os.W_OK), reason="needs root and /dev/cpu_dma_latency")
def test_the_kernel_applies_the_request_while_it_is_held():
    before = current_cpu_latency_us()
    wanted = min(before - 1, 7)  # below whatever else may hold a request now
    if wanted < 0:
        pytest.skip(f"another holder asks for {before} us already")
    with CpuLatencyRequest(wanted) as request:
        assert request.held
        assert current_cpu_latency_us() == wanted
    assert current_cpu_latency_us() == before
