"""can-odrive drive faults over python-can's virtual bus with simulated ODrive nodes.

Each fault must stop both wheels within 2 control ticks of being detectable, say why in
`health()`, and never raise out of read()/command().
"""
from __future__ import annotations

import math
import random
import time
import uuid

import can
import pytest

from agent.hal import odrive_protocol as proto
from agent.hal.can_odrive import CanODrive
from sim.drives import SimulatedDrives
from sim.lab.swarmlab import wait_for

TICK_S = 0.1
HEARTBEAT_S = 0.1
LEFT, RIGHT = 3, 4
WATCHDOG_S = 0.2  # the HAL's own; the drives' (drive_watchdog_s) is 0.3 s by default


@pytest.fixture
def bench():
    """(hal, drives, injector bus) on a fresh virtual channel."""
    channel = f"faults-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel)
    injector = can.Bus(interface="virtual", channel=channel)
    drives = SimulatedDrives(drive_bus, [LEFT, RIGHT], heartbeat_period_s=HEARTBEAT_S).start()
    hal = CanODrive(interface="virtual", channel=channel, left_node_id=LEFT,
                    right_node_id=RIGHT, heartbeat_period_s=HEARTBEAT_S, watchdog_s=WATCHDOG_S)
    hal.open()
    yield hal, drives, injector
    hal.close()
    drives.stop()
    injector.shutdown()
    drive_bus.shutdown()


def run_agent_loop(hal: CanODrive, seconds: float, v: float = 0.3) -> list:
    """What the runtime does each tick: read, command. Returns the applied commands."""
    applied = []
    for _ in range(round(seconds / TICK_S)):
        hal.read()
        hal.health()
        applied.append(hal.command(v, 0.0))
        time.sleep(TICK_S)
    return applied


def both_commanded_zero(drives: SimulatedDrives) -> bool:
    return all(drives.axis(node).input_velocity_rev_s == 0.0 for node in (LEFT, RIGHT))


def ticks_until_stopped(hal: CanODrive, drives: SimulatedDrives, limit_s: float) -> float:
    """Keep running the agent loop; seconds until both axes are commanded zero."""
    start = time.monotonic()
    while time.monotonic() - start < limit_s:
        hal.read()
        hal.command(0.3, 0.0)
        if both_commanded_zero(drives):
            return time.monotonic() - start
        time.sleep(TICK_S)
    return math.inf


def test_heartbeat_lost_stops_wheels_and_says_why(bench):
    hal, drives, _ = bench
    run_agent_loop(hal, 1.0)
    assert not both_commanded_zero(drives)
    drives.stop_heartbeats(RIGHT)
    elapsed = ticks_until_stopped(hal, drives, 2.0)
    # detectable after 3 heartbeat periods; acted on within 2 ticks of that
    assert elapsed <= 3 * HEARTBEAT_S + 2 * TICK_S
    health = hal.health()
    assert not health.ok
    assert "right drive (node 4)" in health.reason and "heartbeat lost" in health.reason
    assert run_agent_loop(hal, 0.3) == [(0.0, 0.0)] * 3  # holds, no exception
    assert both_commanded_zero(drives)


def test_axis_error_stops_both_wheels(bench):
    hal, drives, _ = bench
    run_agent_loop(hal, 0.8)
    drives.set_axis_error(LEFT, proto.AxisError.DRV_FAULT)
    elapsed = ticks_until_stopped(hal, drives, 2.0)
    assert elapsed <= HEARTBEAT_S + 2 * TICK_S
    health = hal.health()
    assert not health.ok and "left drive (node 3)" in health.reason
    assert "DRV_FAULT" in health.reason
    time.sleep(0.4)
    assert abs(drives.axis(RIGHT).velocity_rev_s) < 0.01


def test_garbage_from_a_drive_stops_wheels(bench):
    hal, drives, _ = bench
    run_agent_loop(hal, 0.8)
    drives.send_garbage(RIGHT)
    elapsed = ticks_until_stopped(hal, drives, 2.0)
    # its estimates are NaN: stale (a hold) after the encoder bound, before the heartbeat timeout
    assert elapsed <= hal.encoder_timeout_s + HEARTBEAT_S + 2 * TICK_S
    health = hal.health()
    assert not health.ok and "right drive (node 4): encoder estimates stale" in health.reason, health
    assert "malformed frames" in health.reason
    time.sleep(3 * HEARTBEAT_S + 0.1)  # then its heartbeats (short frames) count as lost: latched
    health = hal.health()
    assert not health.ok and "heartbeat lost" in health.reason and "malformed frames" in health.reason
    assert hal.counters["malformed_frames"] > 5


def test_garbage_frames_on_the_bus_are_counted_and_ignored(bench):
    hal, drives, injector = bench
    rng = random.Random(5)
    run_agent_loop(hal, 0.3)
    for _ in range(300):
        node = rng.choice([LEFT, RIGHT, 9])
        cmd = rng.choice([0x01, 0x09, 0x1F, 0x0D])
        # Malformed only: a well-formed heartbeat with random bits would be a real report.
        length = rng.choice([0, 3, 7, 8]) if cmd not in (0x01, 0x09) \
            else rng.choice([0, 3, 7])
        data = bytes(rng.getrandbits(8) for _ in range(length))
        if cmd == 0x09 and rng.random() < 0.5:
            data = struct_nan()
        injector.send(can.Message(arbitration_id=node << 5 | cmd, data=data,
                                  is_extended_id=rng.random() < 0.2))
    applied = run_agent_loop(hal, 1.0)
    assert hal.counters["malformed_frames"] > 20
    assert hal.health().ok, hal.health()
    assert applied[-1][0] > 0.2  # still driving
    pose = hal.read()
    assert math.isfinite(pose.x_m) and pose.x_m > 0.1


def struct_nan() -> bytes:
    return bytes.fromhex("0000c07f00000000")


def test_recovers_after_clear_fault(bench):
    hal, drives, _ = bench
    run_agent_loop(hal, 0.5)
    drives.stop_heartbeats()
    time.sleep(0.5)
    assert not hal.health().ok
    drives.resume_heartbeats()
    assert hal.clear_fault().ok
    applied = run_agent_loop(hal, 0.5)
    assert applied[-1][0] > 0
    assert drives.axis(LEFT).input_velocity_rev_s > 0


def test_estop_disarms_the_drives(bench):
    hal, drives, _ = bench
    run_agent_loop(hal, 0.5)
    hal.estop()
    time.sleep(0.3)
    for node in (LEFT, RIGHT):
        axis = drives.axis(node)
        assert axis.axis_error & proto.AxisError.ESTOP_REQUESTED
        assert axis.axis_state == proto.AxisState.IDLE
    assert hal.health().reason == "e-stop"
    assert hal.clear_fault().ok
    assert drives.axis(LEFT).axis_state == proto.AxisState.CLOSED_LOOP_CONTROL


def test_receive_thread_enforces_watchdog_when_agent_stalls(bench):
    hal, drives, _ = bench
    run_agent_loop(hal, 0.5)
    time.sleep(WATCHDOG_S + 0.1)  # the agent stops calling the HAL at all
    assert both_commanded_zero(drives)
    assert hal.counters["watchdog_stops"] == 1
    # the HAL's watchdog acted first and its receive thread keeps feeding the drives' with
    # zero setpoints: they never disarm while this process lives
    time.sleep(hal.drive_watchdog_s + 0.2)
    assert drives.axis(LEFT).watchdog_expiries == 0 and drives.axis(RIGHT).watchdog_expiries == 0
    assert hal.health().ok


def test_no_drives_means_unhealthy_never_raises():
    channel = f"empty-{uuid.uuid4().hex}"
    with CanODrive(interface="virtual", channel=channel, startup_timeout_s=0.2) as hal:
        time.sleep(0.35)
        health = hal.health()
        assert not health.ok and "no heartbeat since open" in health.reason
        assert hal.command(0.5, 0.0) == (0.0, 0.0)
        pose = hal.read()
        assert (pose.x_m, pose.y_m) == (0.0, 0.0)


def test_odometry_from_encoder_estimates(bench):
    hal, drives, _ = bench
    run_agent_loop(hal, 1.5)
    assert hal.read().v_mps == pytest.approx(0.3, abs=0.02)
    # At rest, the last estimates say where the wheels stand (while moving, the pose lags the
    # axes by the estimates' age, which a loaded machine stretches).
    hal.stop()
    wait_for(lambda: all(drives.axis(node).velocity_rev_s == 0.0 for node in (LEFT, RIGHT)), 5.0, "the wheels to stop")
    # the estimates that say so reach the HAL (on a loaded machine, more than a few periods later)
    wait_for(lambda: hal.read().v_mps == 0.0, 5.0, "the estimates to say the wheels stand", poll_s=0.01)
    pose = hal.read()
    wheel_turns = drives.axis(LEFT).position_rev
    assert pose.v_mps == pytest.approx(0.0, abs=1e-9)
    assert pose.x_m == pytest.approx(wheel_turns * 2 * math.pi * hal.params.wheel_radius_m, abs=1e-3)


def test_mirrored_motor_direction():
    channel = f"mirror-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel)
    with SimulatedDrives(drive_bus, [0, 1]) as drives, \
            CanODrive(interface="virtual", channel=channel, left_direction=-1) as hal:
        run_agent_loop(hal, 0.8)
        assert drives.axis(0).input_velocity_rev_s < 0 < drives.axis(1).input_velocity_rev_s
        pose = hal.read()
        assert pose.x_m > 0.05 and abs(pose.heading_rad) < 0.01
    drive_bus.shutdown()
