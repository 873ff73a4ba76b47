"""A real `tether drives` process on python-can's udp_multicast bus, driven by a CanODrive
backend in this process: the cross-process CAN path, drive death, clean shutdown."""
from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.hal.can_odrive import CanODrive
from sim.lab.swarmlab import wait_for

GROUP = "239.74.163.2"  # python-can's UdpMulticastBus.DEFAULT_GROUP_IPv4
TETHER = Path(sys.executable).with_name("tether")


def tether_command(*args: str) -> list[str]:
    if TETHER.exists():
        return [str(TETHER), *args]
    return [sys.executable, "-m", "agent.cli", *args]


@pytest.fixture
def drives_process():
    """`tether drives` on a private UDP port (concurrent test runs never hear each other)."""
    port = random.randint(40000, 60000)
    process = subprocess.Popen(
        tether_command("drives", "--interface", "udp_multicast", "--channel", GROUP,
                       "--nodes", "0,1", "--heartbeat-ms", "100",
                       "--bus-option", f"port={port}"),
        stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    banner = process.stderr.readline()
    assert "nodes 0,1 on udp_multicast" in banner, banner
    yield process, port
    if process.poll() is None:
        process.kill()
        process.wait(timeout=5)


def test_backend_drives_a_real_drives_process(drives_process):
    process, port = drives_process
    with CanODrive(interface="udp_multicast", channel=GROUP, bus_options={"port": port},
                   startup_timeout_s=3.0) as hal:
        assert hal.health().ok, hal.health()
        for _ in range(15):
            hal.read()
            hal.command(0.3, 0.2)
            time.sleep(0.1)
        pose = hal.read()
        assert pose.x_m > 0.15 and pose.heading_rad > 0.1
        assert pose.v_mps == pytest.approx(0.3, abs=0.05)
        assert hal.health().ok

        # A junk datagram on the group (not a python-can packet) is counted, not fatal.
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            sock.sendto(b"\x00not msgpack", (GROUP, port))
        # the receive thread's moment, longer under load
        wait_for(lambda: hal.counters["receive_errors"] >= 1, 5.0, "the junk datagram counted")
        assert hal.health().ok
        assert hal.counters["receive_errors"] >= 1

        # SIGTERM: the drives process exits 0; the backend sees its heartbeats stop.
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=5) == 0
        deadline = time.monotonic() + 2.0
        while hal.health().ok and time.monotonic() < deadline:
            hal.read()
            hal.command(0.3, 0.0)
            time.sleep(0.1)
        health = hal.health()
        assert not health.ok and "heartbeat lost" in health.reason
        assert hal.command(0.3, 0.0) == (0.0, 0.0)


def test_bad_arguments_fail_with_one_line():
    result = subprocess.run(
        tether_command("drives", "--interface", "virtual", "--channel", "x", "--nodes", "0,x"),
        capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0
    assert "--nodes" in result.stderr


@pytest.mark.parametrize(("flag", "value", "message"), [
    ("--heartbeat-ms", "0", "--heartbeat-ms: must be in [1, 10000] ms, got 0.0"),
    ("--encoder-ms", "1e300", "--encoder-ms: must be in [1, 1000] ms, got 1e+300"),
    ("--encoder-ms", "nan", "--encoder-ms: must be in [1, 1000] ms, got nan"),
])
def test_periods_out_of_range_fail_with_one_line_naming_the_range(flag, value, message):
    result = subprocess.run(tether_command("drives", "--interface", "virtual", "--channel", "x", flag, value),
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert result.stderr.strip() == f"tether drives: {message}"


def test_unknown_interface_fails_with_one_line():
    result = subprocess.run(
        tether_command("drives", "--interface", "no-such-bus", "--channel", "x"),
        capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert "cannot open no-such-bus" in result.stderr
    assert result.stderr.strip().count("\n") == 0


# ------------------------------------------------------ issue 13: the drives as another process


@pytest.fixture
def drives_log(tmp_path):
    """`tether drives` on a private udp_multicast port, reporting into drives.log (sim.lab's
    Drives: the helper the reliability rows use)."""
    from sim.lab.swarmlab import Drives
    from sim.processes import free_udp_port

    port = free_udp_port()
    drives = Drives(tmp_path, port)
    yield drives, port
    drives.stop()


def test_the_backend_arms_the_drives_watchdog_in_another_process(drives_log):
    drives, port = drives_log
    with CanODrive(interface="udp_multicast", channel=GROUP, bus_options={"port": port},
                   startup_timeout_s=3.0) as hal:
        assert hal.health().ok, hal.health()
        time.sleep(0.1)
        armed = drives.events("armed")
        assert sorted(e["node"] for e in armed) == [0, 1]
        assert all(e["timeout_s"] == pytest.approx(hal.drive_watchdog_s) for e in armed)


def test_encoders_silenced_in_the_drives_process_hold_the_wheels(drives_log):
    """SIGRTMIN: the drives stop their encoder estimates, heartbeats go on. The backend holds
    (zero setpoints) within its freshness bound plus one heartbeat period; the drives' own
    report says when the last non-zero setpoint came."""
    drives, port = drives_log
    with CanODrive(interface="udp_multicast", channel=GROUP, bus_options={"port": port},
                   startup_timeout_s=3.0) as hal:
        for _ in range(10):
            hal.read()
            hal.command(0.4, 0.0)
            time.sleep(0.1)
        assert hal.health().ok, hal.health()
        drives.inject("encoder_stop")
        for _ in range(15):  # the loop keeps asking for 0.4 m/s for 1.5 s
            hal.read()
            hal.command(0.4, 0.0)
            time.sleep(0.1)
        health = hal.health()
        assert not health.ok and "encoder estimates stale" in health.reason, health
    reports = drives.stop()
    assert reports["fault_injected"]["kind"] == "encoder_stop"
    assert reports["fault_injected"]["recent_input_velocity_max_rev_s"] > 0.3  # it was driving
    zero_after = reports["setpoints_zero"]["after_s"]
    print(f"\nencoders silenced: setpoints zero {zero_after:.3f} s after (bound {hal.encoder_timeout_s:g} s "
          f"+ heartbeat 0.1 s)")
    assert zero_after <= hal.encoder_timeout_s + 0.1 + 0.05


def test_one_corrupt_estimate_from_the_drives_process_is_rejected_pose_unchanged(drives_log):
    """SIGRTMIN+1: the first node's next Encoder_Estimates says 1e30 turns."""
    drives, port = drives_log
    with CanODrive(interface="udp_multicast", channel=GROUP, bus_options={"port": port},
                   startup_timeout_s=3.0) as hal:
        for _ in range(8):
            hal.read()
            hal.command(0.3, 0.2)
            time.sleep(0.1)
        hal.stop()
        time.sleep(0.4)  # at rest
        before = hal.read()
        drives.inject("encoder_corrupt")
        # the signal, the drives' loop and the next cyclic estimate take a moment under load:
        # wait for the rejection itself, then for more true estimates after it
        wait_for(lambda: hal.read() and hal.counters["implausible_estimates"] >= 1, 5.0,
                 "the corrupt estimate rejected")
        time.sleep(0.2)
        after = hal.read()
        assert (after.x_m, after.y_m, after.heading_rad) == (before.x_m, before.y_m, before.heading_rad)
        assert abs(before.heading_rad) > 0.05  # it had turned: the pose is not a trivial zero
        assert hal.counters["implausible_estimates"] == 1
        assert hal.health().ok, hal.health()
    assert drives.stop()["fault_injected"]["kind"] == "encoder_corrupt"
