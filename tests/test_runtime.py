"""The tick loop with a fake clock and the in-memory transport (``agent.transport.memory``):
alignment, gather deadline, stale -> hold, dead -> drop, e-stop latch, skipped ticks, start-up.

The HAL is the real single-integrator backend driven by the same fake clock. The units the
loop is made of have their own tests without ticks (tests/test_clock.py, test_schedule.py,
test_peers.py, test_startup.py, test_following.py, test_drive.py, test_hal_health.py,
test_views.py, test_stats.py). Everything over real Zenoh between real processes is in
tests/test_integration_launch.py.
"""
from __future__ import annotations

import io
import json
import logging
import math
from collections import Counter
from dataclasses import dataclass
from typing import Iterable

import numpy as np
import pytest

from agent.clock import RobotClock
from agent.config import parse_agent_config
from agent.hal.single_integrator import SingleIntegratorHal
from agent.logs import configure_logging
from agent.runtime import AgentRuntime
from agent.transport.memory import InMemoryTransport as FakeTransport

T0 = 1_000_000.0


class FakeClock:
    """Wall clock that only moves when the loop sleeps or waits."""

    def __init__(self, now: float) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(seconds, 0.0)


@dataclass(frozen=True)
class Peer:
    alive: bool
    vanished_s: float | None = None


def make_config(**overrides) -> object:
    data = {
        "id": "a",
        "swarm": "test",
        "tick_s": 0.1,
        "t0": T0,
        "stale_after_ticks": 3,
        "dead_after_s": 1.0,
        "swarm_params": {"comm_range": 4.0, "hysteresis": 0.05},
        "controller": {"law": "paper", "gain": 1.0, "max_speed": 1.0},
    }
    data.update(overrides)
    return parse_agent_config(data, "test")


@pytest.fixture()
def log_lines():
    stream = io.StringIO()
    configure_logging("a", "debug", stream)

    def lines() -> list[dict]:
        return [json.loads(line) for line in stream.getvalue().splitlines()]

    yield lines
    logging.getLogger("tether").handlers.clear()


def make_runtime(config=None, start=T0 - 0.05, position=(0.0, 0.0), hal_class=SingleIntegratorHal,
                 transport_class=FakeTransport):
    """A runtime on a fake clock: ``hal_class`` (a single integrator or a subclass) at
    ``position``, ``transport_class`` (the in-memory transport or a subclass)."""
    config = config or make_config()
    clock = FakeClock(start)
    transport = transport_class(clock)
    hal = hal_class(initial_pose=(*position, 0.0), max_speed_mps=config.controller.max_speed,
                    clock=RobotClock(config.t0, config.time_scale, clock)).open()
    runtime = AgentRuntime(config, transport, hal, clock=clock, sleep=clock.sleep)
    return runtime, transport, clock, hal


def follow(transport: FakeTransport, robot: str, pos: tuple[float, float], links=("a",), until: int | None = None):
    """A neighbour standing at ``pos`` that answers every tick (up to ``until``)."""

    def on_wait(tick: int) -> None:
        if until is None or tick <= until:
            transport.put(robot, tick, pos, links)

    transport.on_wait = on_wait


def steps(runtime: AgentRuntime, clock: FakeClock, ticks: Iterable[int]) -> list:
    """Run ``ticks`` one by one at their start times (without run()'s stop on exit)."""
    reports = []
    for tick in ticks:
        clock.now = max(clock.now, runtime.schedule.tick_start_s(tick))
        reports.append(runtime.step(tick))
    return reports


def test_ticks_start_on_the_wall_clock_grid_and_robot_time_runs_scaled():
    runtime, transport, clock, _ = make_runtime(make_config(time_scale=4.0), start=T0 - 0.3)
    runtime.run(max_ticks=5)
    assert [m.tick for m in transport.published] == [0, 1, 2, 3, 4]
    # robot time of tick k is t0 + k h whatever the scale; wall period is h / scale
    assert [m.t for m in transport.published] == pytest.approx([T0 + k * 0.1 for k in range(5)])
    assert max(runtime.stats.start_lateness_s) == pytest.approx(0.0, abs=1e-9)
    assert runtime.schedule.period_s == pytest.approx(0.025)
    assert [t.t for t in transport.truths] == pytest.approx([m.t for m in transport.published])


def test_gather_waits_until_the_deadline_for_a_missing_neighbour_and_counts_the_miss():
    runtime, transport, clock, _ = make_runtime()
    follow(transport, "b", (2.0, 0.0), until=0)  # answers tick 0 only
    runtime.run(max_ticks=2)
    tick, wanted, timeout = transport.waits[1]
    assert tick == 1 and wanted == {"b"}
    assert timeout == pytest.approx(0.4 * 0.1)  # default gather deadline 0.4 h from the tick start
    assert runtime.stats.gather_misses == 1
    assert runtime.links == {"b"}


def test_complete_gather_does_not_wait_for_states_and_steps_start_at_a_fixed_phase():
    from agent.schedule import STEP_HANDOVER_S

    runtime, transport, clock, _ = make_runtime()
    follow(transport, "b", (2.0, 0.0))
    runtime.run(max_ticks=3)
    assert runtime.stats.gather_misses == 0
    # every step is commanded at the gather deadline (0.4 h), never earlier or later, so the
    # previous step has just ended (a step lasts exactly one tick)
    expected = 0.4 * 0.1 - STEP_HANDOVER_S
    assert list(runtime.stats.loop_time_s) == pytest.approx([expected] * 3, abs=1e-9)


def test_published_position_is_where_the_step_in_progress_ends():
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0))
    steps(runtime, clock, range(5))
    clock.now += 1.0  # let the last step end (the HAL stops the wheels when it does)
    published = [m.pos[0] for m in transport.published]
    assert all(after > before for before, after in zip(published[1:], published[2:]))
    # tick k's state is read mid-step but reports where step k-1 ends; the last step then
    # adds exactly one tick of its velocity, however long nothing else happens
    # (the next step is commanded STEP_HANDOVER_S early: off by at most the velocity change
    # times that)
    from agent.schedule import STEP_HANDOVER_S

    bound = 2 * runtime.settings.max_speed * STEP_HANDOVER_S
    assert hal.truth().x_m == pytest.approx(published[-1] + runtime.velocity[0] * runtime.config.tick_s, abs=bound)


def test_robot_moves_towards_its_neighbour_with_the_brain_command():
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0))
    runtime.run(max_ticks=5)
    assert runtime.mode == "run"
    assert transport.published[-1].mode == "run"
    assert hal.truth().x_m > 0.0 and abs(hal.truth().y_m) < 1e-9
    assert transport.published[-1].vel[0] > 0.0


def test_stale_linked_neighbour_makes_the_robot_hold_and_it_resumes_when_heard_again():
    runtime, transport, clock, hal = make_runtime()
    heard = {"until": 2}

    def on_wait(tick: int) -> None:
        if tick <= heard["until"] or tick >= 9:
            transport.put("b", tick, (2.0, 0.0), ("a",))

    transport.on_wait = on_wait
    reports = [None] * 12
    runtime.run(max_ticks=0)
    for tick in range(12):
        clock.now = max(clock.now, runtime.schedule.tick_start_s(tick))
        reports[tick] = runtime.step(tick)
    modes = [r.mode for r in reports]
    # b's last state is tick 2: ages 1..3 are usable (stale_after 3), age 4 holds
    assert modes[:6] == ["run"] * 6
    assert modes[6:9] == ["hold"] * 3
    assert modes[9:] == ["run"] * 3
    assert all(r.velocity == (0.0, 0.0) for r in reports[6:9])
    assert reports[7].stale == {"b"}
    assert runtime.links == {"b"}  # holding keeps the link


def test_start_up_completes_under_loss_without_one_complete_gather():
    # b and c are heard on alternate ticks only (as at 30-50 % loss): no tick's gather is
    # ever complete, yet both are heard and both list "a", so "a" starts within a few ticks;
    # c starts 3.99 m away (inside r, outside r - omega): the link must form at start-up.
    runtime, transport, clock, _ = make_runtime()
    transport.peers["b"] = Peer(True)
    transport.peers["c"] = Peer(True)

    def on_wait(tick: int) -> None:
        if tick % 2 == 0:
            transport.put("b", tick, (2.0, 0.0), links=("a",) if tick >= 2 else ())
        else:
            transport.put("c", tick, (0.0, 3.99), links=("a",) if tick >= 3 else ())

    transport.on_wait = on_wait
    reports = steps(runtime, clock, range(8))
    assert all(report.gather_missing for report in reports)  # never a complete gather
    assert runtime.links == {"b", "c"}
    first_run = next(report.tick for report in reports if report.mode == "run")
    assert first_run <= 4  # once both are heard and list "a" (tick 3), not after startup_ticks


def test_start_up_waits_for_the_neighbour_to_list_us_back():
    runtime, transport, clock, _ = make_runtime()
    follow(transport, "b", (2.0, 0.0), links=())  # b hears nobody (yet)
    reports = steps(runtime, clock, range(6))
    assert runtime.links == {"b"}
    assert all(report.mode == "hold" for report in reports)
    follow(transport, "b", (2.0, 0.0), links=("a",))
    assert steps(runtime, clock, [6])[0].mode == "run"


def test_dead_neighbour_is_dropped_loudly_after_dead_after(log_lines):
    # b's token stays (anyone can declare one): silence alone is death.
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0), until=3)
    runtime.run(max_ticks=4)
    assert runtime.links == {"b"}
    assert "b" in transport.alive_peers()
    last_heard = transport.latest_states()["b"][1]
    reports = []
    tick = 4
    while clock() - last_heard < 2.0:
        clock.now = max(clock.now, runtime.schedule.tick_start_s(tick))
        reports.append(runtime.step(tick))
        tick += 1
    dead_reports = [r for r in reports if r.dead]
    assert len(dead_reports) == 1 and dead_reports[0].dead == {"b"}
    dead_tick = dead_reports[0].tick
    assert runtime.schedule.tick_start_s(dead_tick) - last_heard >= 1.0 - 0.1 - 1e-9  # not before dead_after
    assert runtime.schedule.tick_start_s(dead_tick) - last_heard <= 1.0 + 0.1 + 1e-9  # within one tick after
    assert runtime.links == frozenset()
    assert reports[-1].mode == "run"  # no stale link left to hold for
    events = [e for e in log_lines() if e["event"] == "neighbour_dead"]
    assert len(events) == 1 and events[0]["level"] == "error" and events[0]["neighbour"] == "b"
    assert events[0]["robot"] == "a"


def test_nobody_is_declared_dead_while_the_robot_itself_is_cut_off(log_lines):
    # A client whose router restarts sees every token vanish at once: it must hold on its
    # (stale) links, not drop them, and pick up again when the router is back.
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0), until=3)
    steps(runtime, clock, range(4))
    transport.network_up = False
    transport.peers["b"] = Peer(False, vanished_s=clock())
    reports = steps(runtime, clock, range(4, 40))  # 3.6 s > dead_after (1 s)
    assert runtime.links == {"b"} and runtime.stats.dead_declared == 0
    assert all(report.mode == "hold" for report in reports[3:])  # stale after 3 ticks
    transport.network_up = True
    transport.peers["b"] = Peer(True)
    follow(transport, "b", (2.0, 0.0))
    assert steps(runtime, clock, [40])[0].mode == "run"
    events = [line["event"] for line in log_lines() if line["event"] in ("isolated", "reconnected")]
    assert events == ["isolated", "reconnected"]


def test_a_neighbour_that_died_while_we_were_cut_off_is_declared_dead_on_reconnection():
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0), until=3)
    steps(runtime, clock, range(4))
    transport.network_up = False
    transport.peers["b"] = Peer(False, vanished_s=clock())
    steps(runtime, clock, range(4, 30))
    assert runtime.links == {"b"}
    transport.network_up = True  # back, and b's token does not come back
    report = steps(runtime, clock, [30])[0]
    assert report.dead == {"b"} and runtime.links == frozenset()


def test_a_token_alone_never_keeps_a_silent_neighbour_alive():
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0), until=1)
    runtime.run(max_ticks=60)
    assert "b" in transport.alive_peers()  # its token is there all along
    assert runtime.stats.dead_declared == 1 and runtime.links == frozenset()
    assert runtime.mode == "run"


def test_estop_latches_a_stop_within_the_tick_until_reset():
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0))
    steps(runtime, clock, range(3))
    assert hal.truth().v_mps > 0.0
    transport.estop = True
    report = runtime.step(3)
    assert report.mode == "estop" and report.velocity == (0.0, 0.0)
    assert hal.truth().v_mps == 0.0  # wheels stopped in the tick the latch was seen
    x = hal.truth().x_m
    for tick in range(4, 10):
        clock.now = runtime.schedule.tick_start_s(tick)
        assert runtime.step(tick).mode == "estop"
    assert hal.truth().x_m == pytest.approx(x)
    assert transport.published[-1].mode == "estop"
    transport.estop = False
    clock.now = runtime.schedule.tick_start_s(10)
    assert runtime.step(10).mode == "run"


def test_estop_arriving_during_the_gather_wins_over_the_command():
    runtime, transport, clock, hal = make_runtime()

    def on_wait(tick: int) -> None:
        transport.put("b", tick, (2.0, 0.0), ("a",))
        if tick == 2:
            transport.estop = True

    transport.on_wait = on_wait
    runtime.run(max_ticks=3)
    assert runtime.mode == "estop"
    assert hal.truth().v_mps == 0.0


def test_late_loop_skips_whole_ticks_and_counts_them():
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0))
    original = transport.on_wait

    def slow(tick: int) -> None:
        original(tick)
        if tick == 2:
            clock.now += 0.35  # a 350 ms stall

    transport.on_wait = slow
    runtime.run(max_ticks=4)
    # tick 2 ends at t0 + 0.55: ticks 3 and 4 are gone, tick 5 is in progress and runs
    assert runtime.stats.skipped_ticks == 2
    assert [m.tick for m in transport.published] == [0, 1, 2, 5]


def test_startup_holds_until_every_alive_peer_was_heard_in_one_tick():
    runtime, transport, clock, hal = make_runtime()
    transport.peers["c"] = Peer(True)  # alive, not heard yet

    def on_wait(tick: int) -> None:
        transport.put("b", tick, (2.0, 0.0), ("a",))
        if tick >= 3:
            transport.put("c", tick, (0.0, 3.98), ("a",))  # within r but not r - omega

    transport.on_wait = on_wait
    runtime.run(max_ticks=5)
    modes = [m.mode for m in transport.published]
    assert modes[1:4] == ["hold", "hold", "hold"]
    assert runtime.links == {"b", "c"}  # the initial rule d < r linked c
    assert runtime.mode == "run"


def test_startup_hold_is_bounded():
    runtime, transport, clock, hal = make_runtime(make_config(startup_ticks=4))
    transport.peers["c"] = Peer(True)
    follow(transport, "b", (2.0, 0.0))
    runtime.run(max_ticks=8)
    assert runtime.mode == "run"
    assert runtime.stats.hold_ticks == 4


def test_a_failing_decision_holds_for_the_tick_and_the_loop_goes_on(monkeypatch, log_lines):
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0))

    calls = Counter()

    def broken_decide(views, settings, rejoin_toward=None):
        calls["n"] += 1
        if calls["n"] == 2:
            return np.array([[math.nan, 0.0]])
        return np.zeros((1, 2))

    monkeypatch.setattr("agent.runtime.decide", broken_decide)
    runtime.run(max_ticks=4)
    assert runtime.stats.decide_errors == 1
    assert runtime.stats.ticks == 4
    assert hal.truth().v_mps == 0.0
    assert any(e["event"] == "decide_failed" for e in log_lines())


def test_stop_request_ends_the_loop_and_stops_the_wheels():
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0))
    original = transport.on_wait

    def stop_at_3(tick: int) -> None:
        original(tick)
        if tick == 3:
            runtime.request_stop()

    transport.on_wait = stop_at_3
    stats = runtime.run(max_ticks=100)
    assert stats.ticks == 4
    assert hal.truth().v_mps == 0.0


# ------------------------------------------------------------------ HAL health (issue 5)


def test_bad_hal_health_stops_the_wheels_in_that_tick_holds_and_says_why(log_lines):
    runtime, transport, clock, hal = make_runtime()
    follow(transport, "b", (2.0, 0.0))
    steps(runtime, clock, range(3))
    assert hal.truth().v_mps > 0.0
    hal.estop()  # a latched HAL fault (as a drive fault latches one), reason "e-stop"
    reports = steps(runtime, clock, range(3, 8))
    assert [r.mode for r in reports] == ["hold"] * 5
    assert all(r.velocity == (0.0, 0.0) for r in reports)
    assert hal.truth().v_mps == 0.0
    assert [m.mode for m in transport.published[3:8]] == ["hold"] * 5  # the state says so at once
    assert runtime.stats.hal_fault_ticks == 5 and runtime.hal_fault == "e-stop"
    faults = [e for e in log_lines() if e["event"] == "hal_fault"]
    assert len(faults) == 1 and faults[0]["reason"] == "e-stop" and faults[0]["level"] == "error"
    assert any(e["event"] == "mode" and e.get("reason") == "e-stop" for e in log_lines())
    assert runtime.links == {"b"}  # holding keeps the links
    assert hal.clear_fault().ok
    assert runtime.step(8).mode == "run" and runtime.hal_fault is None
    assert any(e["event"] == "hal_recovered" for e in log_lines())


class FailingReads(SingleIntegratorHal):
    """A backend whose read() raises from the 3rd call on (a driver bug)."""

    calls = 0

    def read(self):
        self.calls += 1
        if self.calls >= 3:
            raise OSError("driver went away")
        return super().read()


def test_a_hal_that_raises_never_ends_the_loop(log_lines):
    runtime, transport, clock, hal = make_runtime(hal_class=FailingReads)
    follow(transport, "b", (2.0, 0.0))
    stats = runtime.run(max_ticks=6)
    assert stats.ticks == 6
    assert runtime.mode == "hold" and hal.truth().v_mps == 0.0
    assert transport.published[-1].mode == "hold"
    held = runtime.drive.last_pose.control_point(runtime.lookahead_m)  # the last pose read
    assert transport.published[-1].pos == pytest.approx(held) and transport.published[-2].pos == transport.published[-1].pos
    assert any(e["event"] == "hal_read_failed" for e in log_lines())
    assert any(e["event"] == "hal_fault" and e["reason"] == "hal read failed" for e in log_lines())


class NeverReads(SingleIntegratorHal):
    """A backend whose every read() raises: no pose is ever known."""

    def read(self):
        raise OSError("no encoder answers")


def test_a_robot_that_never_read_a_pose_stops_its_wheels_publishes_nothing_and_goes_on(log_lines):
    runtime, transport, clock, hal = make_runtime(hal_class=NeverReads)
    follow(transport, "b", (2.0, 0.0))
    stats = runtime.run(max_ticks=5)
    assert (stats.ticks, stats.hold_ticks, stats.hal_fault_ticks) == (5, 5, 5)
    assert transport.published == []  # no state without a position to put in it
    assert hal.truth().v_mps == 0.0 and runtime.mode == "hold"
    modes = [e for e in log_lines() if e["event"] == "mode"]
    assert [(e["tick"], e["mode"], e["reason"]) for e in modes] == [(0, "hold", "no pose read from the HAL yet")]
    assert sum(e["event"] == "hal_read_failed" for e in log_lines()) >= 1


class FailingPublishes(FakeTransport):
    """A transport whose publish_state raises on ticks 1 and 2 (a session closing under us)."""

    def publish_state(self, message, beacon=False):
        if message.tick in (1, 2):
            raise RuntimeError("session closed")
        super().publish_state(message, beacon)


def test_a_failed_publish_is_logged_and_the_robot_keeps_deciding_and_publishing(log_lines):
    runtime, transport, clock, hal = make_runtime(transport_class=FailingPublishes)
    follow(transport, "b", (2.0, 0.0))
    stats = runtime.run(max_ticks=6)
    assert stats.ticks == 6 and stats.decide_errors == 0
    assert [m.tick for m in transport.published] == [0, 3, 4, 5]
    assert [m.seq for m in transport.published] == [0, 3, 4, 5]  # the lost states' numbers are not reused
    assert [e["tick"] for e in log_lines() if e["event"] == "publish_failed"] == [1, 2]


def test_a_wheeled_hal_publishes_its_control_point_and_drives_it():
    from agent.hal.sim_p3dx import SimP3DX

    config = make_config()
    clock = FakeClock(T0 - 0.05)
    transport = FakeTransport(clock)
    hal = SimP3DX(initial_pose=(-0.2, 0.0, 0.0), slip_std_m_per_sqrt_m=0.0, clock=clock).open()
    runtime = AgentRuntime(config, transport, hal, clock=clock, sleep=clock.sleep)
    assert runtime.lookahead_m == pytest.approx(0.2)
    follow(transport, "b", (2.0, 1.0))
    true_points = []
    publish_truth = transport.publish_truth

    def record_truth(message):
        true_points.append(hal.truth().control_point(0.2))  # the body's point at that instant
        publish_truth(message)

    transport.publish_truth = record_truth
    runtime.run(max_ticks=30)
    first = transport.published[0]
    assert first.pos == pytest.approx((0.0, 0.0), abs=1e-9)  # axle at -0.2, point 0.2 ahead
    truth = transport.truths[-1]
    assert truth.pos == pytest.approx(true_points[-1], abs=1e-2)
    last = transport.published[-1]
    assert last.pos[0] > 0.05 and last.pos[1] > 0.02  # towards b at (2, 1)


def test_startup_waits_for_an_expected_peer_that_discovery_has_not_found_yet(log_lines):
    # Under heavy loss a peer's session (and its liveliness token) can come up ticks late;
    # a robot that left without it would never link a pair at r - omega < d < r (measured in
    # the netns 30 % loss run: r5 left before r6 was discovered, and the swarm split).
    runtime, transport, clock, _ = make_runtime(make_config(expected_peers=["b", "c"]))

    def on_wait(tick: int) -> None:
        transport.put("b", tick, (2.0, 0.0), ("a",))
        if tick >= 4:
            transport.peers["c"] = Peer(True)
            transport.put("c", tick, (0.0, 3.98), ("a",))

    transport.on_wait = on_wait
    reports = steps(runtime, clock, range(7))
    assert [report.mode for report in reports[:4]] == ["hold"] * 4
    assert runtime.links == {"b", "c"}  # c linked at the start-up rule d < r
    assert reports[-1].mode == "run"
    assert not [line for line in log_lines() if line.get("event") == "startup_timeout"]


def test_startup_timeout_is_logged_with_the_peers_never_heard(log_lines):
    runtime, transport, clock, _ = make_runtime(make_config(expected_peers=["b", "ghost"], startup_ticks=3))
    follow(transport, "b", (2.0, 0.0))
    reports = steps(runtime, clock, range(6))
    assert [report.mode for report in reports] == ["hold"] * 3 + ["run"] * 3
    timeouts = [line for line in log_lines() if line.get("event") == "startup_timeout"]
    assert len(timeouts) == 1 and timeouts[0]["unheard"] == ["ghost"], timeouts


def test_hears_everyone_until_it_moves_then_follows_only_robots_within_reach():
    runtime, transport, clock, _ = make_runtime(make_config(expected_peers=["b", "far", "ghost"], startup_ticks=3))
    follow(transport, "b", (2.0, 0.0))
    transport.put("far", 0, (40.0, 0.0))  # heard once (a beacon), never again
    steps(runtime, clock, range(12))
    assert runtime.moved
    # A transport hears every robot from the start; the first change comes after the first move.
    first_run = next(i for i, m in enumerate(transport.published) if m.mode == "run")
    assert transport.follows and transport.follows[0][0] > first_run
    followed = transport.follows[-1][1]
    # b is linked; ghost was never heard (it could be anywhere); far is 40 m away
    assert followed == {"b", "ghost"}
    # far's position ages: at r + V (age + 2 T) > 40 m (age > 33.6 s) it is followed again
    tick = 12 + int((40.0 - 4.0 - 2 * 1.2) / 0.1) + 2
    transport.put("b", tick - 1, (2.0, 0.0), links=["a"])
    steps(runtime, clock, [tick])
    assert "far" in transport.follows[-1][1]


def test_follow_all_never_narrows_what_the_transport_hears():
    runtime, transport, clock, _ = make_runtime(make_config(follow="all"))
    follow(transport, "b", (2.0, 0.0))
    steps(runtime, clock, range(12))
    assert runtime.moved and transport.follows == []  # a transport hears everyone until told otherwise


def test_one_state_in_every_beacon_period_is_also_a_beacon():
    runtime, transport, clock, _ = make_runtime(make_config(beacon_every_ticks=4))
    follow(transport, "b", (2.0, 0.0))
    steps(runtime, clock, range(16))
    assert len(transport.beacons) == 4
    assert [b - a for a, b in zip(transport.beacons, transport.beacons[1:])] == [4, 4, 4]


def test_tick_mode_estop_wins_then_a_hal_fault_a_stale_link_or_start_up_hold():
    from agent.runtime import tick_mode

    assert tick_mode(True, "heartbeat lost", frozenset({"b"}), True) == "estop"
    assert tick_mode(False, "heartbeat lost", frozenset(), False) == "hold"
    assert tick_mode(False, None, frozenset({"b"}), False) == "hold"
    assert tick_mode(False, None, frozenset(), True) == "hold"
    assert tick_mode(False, None, frozenset(), False) == "run"


def test_a_lost_neighbour_heard_again_out_of_range_is_pulled_back_in_and_linked_again(log_lines):
    # b is declared dead after a silence (a partition), then heard again 6 m away (r = 4 m):
    # nothing in the law pulls toward a robot it has no link to, so a moves toward b until
    # the link forms again, then forgets it was lost.
    config = make_config(controller={"law": "fast", "gain": 1.0, "max_speed": 1.0, "guard": True, "max_accel": 2.0})
    runtime, transport, clock, hal = make_runtime(config)
    follow(transport, "b", (2.0, 0.0), until=3)
    steps(runtime, clock, range(0, 4))
    assert runtime.links == {"b"}
    tick = 4
    while "b" not in runtime.death.dead:
        steps(runtime, clock, [tick])
        tick += 1
    assert runtime.lost == {"b"} and runtime.links == frozenset()
    start = hal.read().x_m
    far = start + 6.0
    transport.on_wait = lambda t: transport.put("b", t, (far, 0.0), ())
    reports = steps(runtime, clock, range(tick, tick + 80))
    linked_at = next(r.tick for r in reports if "b" in r.links)
    assert hal.read().x_m > start + 1.5  # it went toward b ...
    assert far - hal.read().x_m < 4.0  # ... into link range, and the link formed
    assert runtime.lost == set()
    events = [e for e in log_lines() if e["event"] in ("rejoin", "rejoined")]
    assert [e["event"] for e in events] == ["rejoin", "rejoined"]
    assert events[0]["neighbour"] == "b" and events[0]["distance_m"] > 5.0 and events[1]["tick"] == linked_at


def test_a_pull_toward_a_lost_neighbour_out_of_reach_is_given_up_and_the_group_meets_again(log_lines):
    # a is linked to b and c; b goes silent, is declared dead and heard again 8 m from c
    # (r = 4 m). The guard keeps a's link to c, so a can never come within range of b:
    # without a give-up, a would pull toward b forever instead of meeting c.
    from agent.brain import REJOIN_GIVE_UP_S

    config = make_config(controller={"law": "fast", "gain": 1.0, "max_speed": 1.0, "guard": True, "max_accel": 2.0})
    runtime, transport, clock, hal = make_runtime(config)

    def answers(tick: int) -> None:
        transport.put("c", tick, (-2.0, 0.0), ("a",))
        if tick <= 3:
            transport.put("b", tick, (2.0, 0.0), ("a",))

    transport.on_wait = answers
    steps(runtime, clock, range(0, 4))
    assert runtime.links == {"b", "c"}
    tick = 4
    while "b" not in runtime.death.dead:
        steps(runtime, clock, [tick])
        tick += 1
    assert runtime.lost == {"b"} and runtime.links == {"c"}

    def answers_again(t: int) -> None:
        transport.put("c", t, (-2.0, 0.0), ("a",))
        transport.put("b", t, (6.0, 0.0), ())

    transport.on_wait = answers_again
    pulled_from = tick
    reports = steps(runtime, clock, range(tick, tick + int(REJOIN_GIVE_UP_S / 0.1) + 60))
    events = [e for e in log_lines() if e["event"] in ("rejoin", "rejoined", "rejoin_given_up")]
    assert [e["event"] for e in events] == ["rejoin", "rejoin_given_up"], events
    given_up = events[1]["tick"]
    assert given_up - pulled_from >= REJOIN_GIVE_UP_S / 0.1  # not before 10 s of pulling
    assert all("c" in r.links for r in reports) and runtime.lost == set()
    assert hal.read().x_m < -1.0  # pulled no more: a went back to meet c


def test_rejoin_progress_gives_up_only_after_the_window_without_approach():
    from agent.brain import RejoinProgress

    progress = RejoinProgress(give_up_ticks=10, progress_m=0.25)
    assert all(progress.keep_pulling("b", tick, 6.0 - 0.3 * tick) for tick in range(20))  # coming closer
    assert all(progress.keep_pulling("b", tick, 0.3) for tick in range(20, 29))  # 9 ticks at the closest
    assert not progress.keep_pulling("b", 29, 0.3)  # the 10th: given up
    assert progress.keep_pulling("b", 29, 0.04)  # 0.26 m closer: pulling again
    progress.forget("b")
    assert progress.keep_pulling("b", 100, 5.0)  # forgotten: a new window


def test_a_lost_neighbour_pulls_nothing_without_the_guard():
    runtime, transport, clock, hal = make_runtime()  # paper law, guard off
    follow(transport, "b", (2.0, 0.0), until=3)
    steps(runtime, clock, range(0, 4))
    tick = 4
    while "b" not in runtime.death.dead:
        steps(runtime, clock, [tick])
        tick += 1
    start = hal.read().x_m
    transport.on_wait = lambda t: transport.put("b", t, (start + 6.0, 0.0), ())
    steps(runtime, clock, range(tick, tick + 30))
    assert hal.read().x_m == pytest.approx(start)  # no link, no pull: the paper's law stands still
