"""The agent's tick loop (DESIGN.md section 2): read HAL -> publish -> gather -> brain -> HAL.

A thin shell around the pure core: the clock, the sleep, the transport and the HAL are
injected, so a fake clock and an in-memory transport make loop tests fast and exact, and the
same loop drives a simulated or a real base.

Timing: tick k starts at wall time ``t0 + k * tick_s / time_scale``. The robot's own clock
(state ``t``, sim backends) reads ``t0 + (wall - t0) * time_scale``, so tick k is robot time
``t0 + k * tick_s`` on every robot. A robot wakes for tick k at its ``publish_phase`` of the
tick (``t0 + (k + phase) h``: robots need not wake together); the gather deadline and every
step start, ``t0 + (k + gather_fraction) h``, are the same for all. The truth of tick k is the
true pose at that step start, where the tick-k state says the robot is (the simulator's x_k).

Safety rules applied here (decisions stay in ``agent.brain``):
- e-stop latched -> wheels stopped at once, mode ``estop``, until the transport's latch is reset;
- a linked neighbour with no state for ``stale_after_ticks`` -> hold (zero command, mode ``hold``);
- a linked neighbour whose liveliness token is gone and that was silent ``dead_after_s``
  -> declared dead, link removed, logged at ERROR;
- nothing a neighbour sends can raise out of the loop (the transport validates; a failing
  decision holds for that tick and is logged);
- HAL health bad (drive heartbeat lost, axis error, e-stopped drive, backend error) -> wheels
  stopped in that tick, mode ``hold``, the reason logged (``hal_fault``, ERROR) until the
  HAL reports healthy again (``hal_recovered``); a HAL that raises never ends the loop.

The HAL is any ``agent.hal.base.HAL`` backend: the law's q_i is the HAL's controlled point,
``read().control_point(hal.lookahead_m)`` (the axle itself for a point robot), and the
brain's velocity for q_i goes to ``command_velocity`` (the HAL maps it to the wheels).
"""
from __future__ import annotations

import json
import logging
import math
import time
import zlib
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Protocol

import numpy as np

from agent.brain import decide
from agent.config import AgentConfig
from agent.links import next_link_set, robots_to_follow
from agent.messages import StateMessage, TruthMessage
from agent.views import LocalViews

LOGGER_NAME = "tether.agent"
# The next step is commanded this long [s, robot time] before the current one ends, so a
# wheeled base never brakes between steps; the step is cut short by at most V times this
# (2 mm at 1 m/s), well inside the guard's margin.
STEP_HANDOVER_S = 0.002


# ------------------------------------------------------------------ structured logs


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ``ts`` (epoch s), ``level``, ``robot``, ``event``, fields."""

    def __init__(self, robot_id: str) -> None:
        super().__init__()
        self.robot_id = robot_id

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "robot": self.robot_id,
            "event": getattr(record, "event", None) or record.getMessage(),
        }
        entry.update(getattr(record, "fields", {}) or {})
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str, separators=(",", ":"))


def configure_logging(robot_id: str, level: str = "info", stream: Any = None) -> logging.Logger:
    """JSON lines on stderr (or ``stream``) for the ``tether`` loggers."""
    handler = logging.StreamHandler(stream)
    handler.setFormatter(JsonFormatter(robot_id))
    root = logging.getLogger("tether")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False
    # Modules that log under their own names (agent.hal.base's watchdog, ...) write the same
    # JSON lines, not Python's bare last-resort text (their level: the root's, warning).
    for name in ("agent", "sim"):
        logging.getLogger(name).handlers[:] = [handler]
    return logging.getLogger(LOGGER_NAME)


def log_event(logger: logging.Logger, level: int, event: str, **fields: Any) -> None:
    """Log one structured event."""
    logger.log(level, event, extra={"event": event, "fields": fields})


class Reachability:
    """Whether this node's Zenoh session has a router or peer, as an event on change.
    While isolated nobody may be declared dead (every token vanished because we are cut
    off); the agents and the monitor both use it."""

    def __init__(self) -> None:
        self.isolated = False
        self._ever_connected = False

    def update(self, connected: bool) -> str | None:
        """Record ``connected`` now; ``"isolated"`` or ``"reconnected"`` when that changed
        (not before the first session: that is start-up), else None."""
        event = None
        if connected == self.isolated:
            self.isolated = not connected
            if self._ever_connected:
                event = "isolated" if self.isolated else "reconnected"
        self._ever_connected = self._ever_connected or connected
        return event


# ------------------------------------------------------------------ what is injected


class TransportLike(Protocol):
    """What the loop needs of ``agent.transport.Transport`` (the real one, or a test double)."""

    def publish_state(self, message: StateMessage, beacon: bool = False) -> None: ...
    def publish_truth(self, message: TruthMessage) -> None: ...
    def wait_for_states(self, tick: int, robot_ids: Iterable[str], timeout_s: float) -> dict[str, tuple[StateMessage, float]]: ...
    def latest_states(self) -> dict[str, tuple[StateMessage, float]]: ...
    def alive_peers(self) -> set[str]: ...
    def peer_liveness(self) -> dict[str, Any]: ...
    def connected(self) -> bool: ...
    def estop_latched(self) -> bool: ...
    def follow(self, robot_ids: Iterable[str] | None) -> None: ...


class HalLike(Protocol):
    """What the loop needs of ``agent.hal.base.HAL`` (``truth()`` on simulated backends)."""

    lookahead_m: float

    def read(self) -> Any: ...  # agent.hal.base.PoseEstimate
    def command_velocity(self, velocity_x_mps: float, velocity_y_mps: float,
                         duration_s: float | None = None) -> Any: ...
    def stop(self) -> None: ...
    def obstacles(self) -> list[tuple[tuple[float, float], float]]: ...
    def health(self) -> Any: ...  # agent.hal.base.Health


# ------------------------------------------------------------------ records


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
    start_lateness_s: deque = field(default_factory=lambda: deque(maxlen=100_000))
    """Per tick: how late the tick started after its nominal wall time (jitter)."""
    loop_time_s: deque = field(default_factory=lambda: deque(maxlen=100_000))
    """Per tick: from the tick's nominal start to the HAL command."""
    latency_s: deque = field(default_factory=lambda: deque(maxlen=200_000))
    """Per fresh neighbour state: receive time minus the sender's publish time (same clock)."""

    def summary(self) -> dict[str, Any]:
        def percentile(values: deque, q: float) -> float | None:
            return None if not values else round(float(np.percentile(np.fromiter(values, float), q)) * 1000, 3)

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
            "jitter_p50_ms": percentile(self.start_lateness_s, 50),
            "jitter_p99_ms": percentile(self.start_lateness_s, 99),
            "loop_p50_ms": percentile(self.loop_time_s, 50),
            "loop_p99_ms": percentile(self.loop_time_s, 99),
            "latency_p50_ms": percentile(self.latency_s, 50),
            "latency_p99_ms": percentile(self.latency_s, 99),
        }


@dataclass(frozen=True)
class TickReport:
    """What one tick did."""

    tick: int
    mode: str
    velocity: tuple[float, float]
    links: frozenset[str]
    gather_missing: frozenset[str]
    stale: frozenset[str]
    dead: frozenset[str]
    broken: frozenset[str]


# ------------------------------------------------------------------ the loop


class AgentRuntime:
    """One robot's tick loop.

    :param config: the robot's config.
    :param transport: an open transport (``agent.transport.Transport``) whose receive times
        come from ``clock``.
    :param hal: an open ``agent.hal.base.HAL`` backend (``truth`` on simulated backends).
    :param clock: wall clock, seconds (default ``time.time``: ticks align across machines).
    :param sleep: sleep for a number of wall seconds (default ``time.sleep``).
    """

    def __init__(
        self,
        config: AgentConfig,
        transport: TransportLike,
        hal: HalLike,
        clock: Callable[[], float] = time.time,
        sleep: Callable[[float], None] = time.sleep,
        logger: logging.Logger | None = None,
    ) -> None:
        self.config = config
        self.transport = transport
        self.hal = hal
        self.clock = clock
        self.sleep = sleep
        self.logger = logger or logging.getLogger(LOGGER_NAME)
        self.settings = config.controller_settings()
        self.robot_id = config.id
        self.period_s = config.tick_wall_s
        self.stats = RuntimeStats()
        self.links: frozenset[str] = frozenset()
        self.dead: set[str] = set()
        self.mode = "run"
        self.velocity = np.zeros(2)
        # Robot time [s] at which the step in progress (the last command) ends; None: still.
        self._step_end_robot_s: float | None = None
        self.seq = 0
        self.moved = False
        self._startup_ticks = 0
        self._startup_timeout_logged = False
        self._reachability = Reachability()
        self._known_alive: set[str] = set()
        self._stop_requested = False
        self._estop_logged = False
        self._last_heard_s: dict[str, float] = {}
        self._obstacle_centers, self._obstacle_radii = config.obstacle_arrays()
        self._last_stats_log_s = clock()
        self.lookahead_m = float(getattr(hal, "lookahead_m", 0.0))
        """Distance of the controlled point q_i ahead of the axle [m]."""
        self.hal_fault: str | None = None
        """Why the HAL is unhealthy (None while it is healthy)."""
        self._last_pose: Any = None
        # Beacon ticks are spread over the swarm by id (a stable hash, not Python's salted one).
        self._beacon_phase = zlib.crc32(config.id.encode()) % config.beacon_every_ticks
        self._followed: frozenset[str] | None = None  # None: every robot (start-up)

    # -------------------------------------------------------------- timing

    def tick_start_s(self, tick: int) -> float:
        """Nominal wall time at which ``tick`` starts [s]."""
        return self.config.t0 + tick * self.period_s

    def wake_s(self, tick: int) -> float:
        """Wall time at which this robot reads its HAL and publishes for ``tick`` [s]."""
        return self.tick_start_s(tick) + self.config.publish_phase * self.period_s

    def robot_time_s(self, tick: int) -> float:
        """Robot time of ``tick`` [s]: ``t0 + tick * tick_s``."""
        return self.config.t0 + tick * self.config.tick_s

    def robot_now_s(self) -> float:
        """The robot clock now [s] (runs ``time_scale`` x faster than the wall from ``t0``)."""
        return self.config.t0 + (self.clock() - self.config.t0) * self.config.time_scale

    def wall_time_of(self, robot_t: float) -> float:
        """Wall time [s] at which the robot clock read ``robot_t``."""
        return self.config.t0 + (robot_t - self.config.t0) / self.config.time_scale

    def current_tick(self) -> int:
        """The tick in progress now (the first tick if ``t0`` is in the future)."""
        return max(0, math.floor((self.clock() - self.config.t0) / self.period_s))

    def request_stop(self) -> None:
        """Ask the loop to end after the current tick (signal handlers call this)."""
        self._stop_requested = True

    def _wait_until(self, wall_s: float) -> None:
        # In slices, so a stop request before a far t0 is honoured promptly.
        while not self._stop_requested:
            remaining = wall_s - self.clock()
            if remaining <= 0:
                return
            self.sleep(min(remaining, 0.2))

    # -------------------------------------------------------------- run

    def run(self, max_ticks: int | None = None, until_tick: int | None = None) -> RuntimeStats:
        """Run ticks until a stop request (or ``max_ticks`` ticks, or ``until_tick``); stop the
        wheels on the way out. Returns the measurements."""
        tick = math.ceil(max(self.clock() - self.config.t0, 0.0) / self.period_s)
        log_event(self.logger, logging.INFO, "start", tick=tick, t0=self.config.t0,
                  tick_s=self.config.tick_s, time_scale=self.config.time_scale, swarm=self.config.swarm)
        ran = 0
        try:
            while not self._stop_requested:
                if max_ticks is not None and ran >= max_ticks:
                    break
                if until_tick is not None and tick > until_tick:
                    break
                self._wait_until(self.wake_s(tick))
                if self._stop_requested:
                    break
                late_by = self.clock() - self.wake_s(tick)
                if late_by >= self.period_s:
                    # Too late for this tick's gather: skip to the tick in progress.
                    missed = int(late_by // self.period_s)
                    self.stats.skipped_ticks += missed
                    log_event(self.logger, logging.WARNING, "ticks_skipped", tick=tick, skipped=missed,
                              late_ms=round(late_by * 1000, 3))
                    tick += missed
                    late_by = self.clock() - self.wake_s(tick)
                self.stats.start_lateness_s.append(max(late_by, 0.0))
                self.step(tick)
                ran += 1
                tick += 1
                self._maybe_log_stats()
        finally:
            self._safe_stop()
            log_event(self.logger, logging.INFO, "stopped", **self.stats.summary(), **self._transport_counters())
        return self.stats

    def _safe_stop(self) -> None:
        self._step_end_robot_s = None
        try:
            self.hal.stop()
        except Exception:  # stopping must never be what fails the shutdown
            self.logger.exception("hal stop failed", extra={"event": "hal_stop_failed"})

    # -------------------------------------------------------------- one tick

    def step(self, tick: int) -> TickReport:
        """Run tick ``tick`` now: read, publish, gather until the deadline, decide, command."""
        tick_start = self.tick_start_s(tick)
        woke = self.wake_s(tick)
        pose = self._read_hal(tick)
        fault = self._hal_health(tick, pose)
        if pose is None:  # the HAL failed to read: hold at the last known pose
            pose = self._last_pose
        self._last_pose = pose
        if pose is None:  # nothing known yet: stop, and try again next tick
            self._safe_stop()
            self.stats.hal_fault_ticks += 1
            self.stats.ticks += 1
            return TickReport(tick, "hold", (0.0, 0.0), self.links, frozenset(), frozenset(), frozenset(),
                              frozenset())
        position = np.array(pose.control_point(self.lookahead_m), dtype=float)
        estop = self._estop(tick)
        if estop or fault is not None:
            self._safe_stop()  # before anything else: wheels stop within this tick
        else:
            position = self._step_end_position(position)
        # State t: the robot clock at publishing (receivers measure latency from it);
        # truth t: the tick's nominal robot time (the monitor groups truth by tick).
        published_mode = "estop" if estop else ("hold" if fault is not None else self.mode)
        self._publish(tick, self.robot_now_s(), position, pose.heading_rad, published_mode)

        # Gather: linked neighbours (and, before the first move, every peer we can hear).
        awaited = {j for j in self.links if j not in self.dead}
        if not self.moved:
            awaited |= set(self.transport.alive_peers()) | set(self.config.expected_peers)
        deadline = tick_start + self.config.gather_fraction * self.period_s
        states = self.transport.wait_for_states(tick, awaited, max(deadline - self.clock(), 0.0))
        states = {j: v for j, v in states.items() if j != self.robot_id}
        missing = frozenset(j for j in awaited if j not in states or states[j][0].tick < tick)
        if missing:
            self.stats.gather_misses += 1
            log_event(self.logger, logging.DEBUG, "gather_miss", tick=tick, missing=sorted(missing))
        for j, (message, received_s) in states.items():
            if received_s > self._last_heard_s.get(j, -math.inf):
                self._last_heard_s[j] = received_s
                if message.tick == tick:  # a fresh state: publish-to-receive latency (same clock)
                    self.stats.latency_s.append(received_s - self.wall_time_of(message.t))
        self._track_peers(tick)

        newly_dead = self._declare_dead(states)
        ages = {j: max(tick - message.tick, 0) for j, (message, _) in states.items()}
        usable = {j: states[j][0] for j in states
                  if j not in self.dead and ages[j] <= self.config.stale_after_ticks}

        # Start-up (before this robot's first move): links form as at t = 0 (every pair
        # closer than r), from each peer's latest state of any age: nobody moves before its
        # links are confirmed, so an old start-up state is still exact.
        starting_up = not self.moved
        link_sources = ({j: m for j, (m, _) in states.items() if j not in self.dead}
                        if starting_up else usable)
        links, broken = next_link_set(
            position, self.links, {j: np.asarray(m.pos) for j, m in link_sources.items()},
            self.settings.comm_range, self.settings.hysteresis, first_tick=starting_up,
        )
        links = frozenset(j for j in links if j not in self.dead)
        for j in sorted(broken):
            self.stats.links_broken += 1
            log_event(self.logger, logging.WARNING, "link_broken", tick=tick, neighbour=j,
                      distance_m=round(float(np.linalg.norm(position - np.asarray(link_sources[j].pos))), 4))
        for j in sorted(links - self.links):
            log_event(self.logger, logging.INFO, "link_added", tick=tick, neighbour=j)
        self.links = links
        stale = frozenset(j for j in links if j not in usable)

        # Start-up ends when every peer we can hear, and every expected one (a peer whose
        # session comes up late must not be left behind), has been heard at least once and
        # every link is confirmed (the neighbour lists us back): a pair at r - omega < d < r
        # must link now or never. Under heavy loss a complete gather of one tick may never come,
        # so heard-once is the test, not heard-this-tick; startup_ticks bounds the wait.
        self._startup_ticks += 0 if self.moved else 1
        to_hear = self.transport.alive_peers() | set(self.config.expected_peers)
        startup_complete = (all(j in states for j in to_hear if j not in self.dead)
                            and all(self.robot_id in states[j][0].links for j in links))
        starting = (starting_up and not startup_complete
                    and self._startup_ticks <= self.config.startup_ticks)
        if starting_up and not startup_complete and not starting and not self._startup_timeout_logged:
            self._startup_timeout_logged = True
            log_event(self.logger, logging.WARNING, "startup_timeout", tick=tick,
                      unheard=sorted(j for j in to_hear if j not in states and j not in self.dead),
                      unconfirmed=sorted(j for j in links if self.robot_id not in states[j][0].links))
        velocity = np.zeros(2)
        if estop:
            mode = "estop"
            self.stats.estop_ticks += 1
        elif fault is not None:
            mode = "hold"
            self.stats.hold_ticks += 1
            self.stats.hal_fault_ticks += 1
        elif stale or starting:
            mode = "hold"
            self.stats.hold_ticks += 1
        else:
            mode = "run"
            try:
                velocity = self._decide(tick, position, usable, ages)
            except Exception:
                # A bug or a pathological scene must not stop the loop: hold this tick.
                self.stats.decide_errors += 1
                self.logger.exception("decide failed", extra={"event": "decide_failed", "fields": {"tick": tick}})
                mode = "hold"
                velocity = np.zeros(2)
        if mode != self.mode:
            log_event(self.logger, logging.INFO if mode == "run" else logging.WARNING, "mode",
                      tick=tick, mode=mode, previous=self.mode, stale=sorted(stale),
                      **({"reason": fault} if fault is not None else {}))
        self.mode = mode
        if estop or not self._estop(tick):  # re-check: an e-stop during gather wins
            if estop or fault is not None:
                self._safe_stop()
                self._at_step_start(tick)
            else:
                self._command(tick, velocity)
        else:
            self._safe_stop()
            self.mode = mode = "estop"
            velocity = np.zeros(2)
            self._at_step_start(tick)
        self.velocity = velocity
        if float(np.linalg.norm(velocity)) > 0.0:
            self.moved = True
        self._follow(tick, position, states, to_hear)
        self.stats.ticks += 1
        self.stats.loop_time_s.append(max(self.clock() - woke, 0.0))
        return TickReport(tick, mode, (float(velocity[0]), float(velocity[1])), links, missing, stale,
                          frozenset(newly_dead), frozenset(broken))

    # -------------------------------------------------------------- pieces

    def _estop(self, tick: int) -> bool:
        latched = bool(self.transport.estop_latched())
        if latched != self._estop_logged:
            log_event(self.logger, logging.ERROR if latched else logging.WARNING,
                      "estop_latched" if latched else "estop_reset", tick=tick)
            self._estop_logged = latched
        return latched

    def _publish(self, tick: int, robot_t: float, position: np.ndarray, heading: float, mode: str) -> None:
        message = StateMessage(
            id=self.robot_id, seq=self.seq, tick=tick, t=robot_t,
            pos=(float(position[0]), float(position[1])), heading=float(heading),
            vel=(float(self.velocity[0]), float(self.velocity[1])),
            links=tuple(sorted(self.links)), mode=mode,
        )
        self.seq += 1
        beacon = (tick + self._beacon_phase) % self.config.beacon_every_ticks == 0
        try:
            self.transport.publish_state(message, beacon=beacon)
        except Exception:
            self.logger.exception("publish failed", extra={"event": "publish_failed", "fields": {"tick": tick}})

    def _read_hal(self, tick: int) -> Any:
        """The HAL's pose estimate, or None if reading failed (logged, never raised)."""
        try:
            return self.hal.read()
        except Exception:
            self.logger.exception("hal read failed", extra={"event": "hal_read_failed", "fields": {"tick": tick}})
            return None

    def _hal_health(self, tick: int, pose: Any) -> str | None:
        """Why the HAL cannot drive now (None if it can); logs each change once."""
        if pose is None:
            reason: str | None = "hal read failed"
        else:
            try:
                health = self.hal.health()
                reason = None if health.ok else (health.reason or "hal unhealthy")
            except Exception as error:
                reason = f"hal health failed: {type(error).__name__}: {error}"
        if reason != self.hal_fault:
            if reason is not None:
                log_event(self.logger, logging.ERROR, "hal_fault", tick=tick, reason=reason)
            else:
                log_event(self.logger, logging.WARNING, "hal_recovered", tick=tick, previous=self.hal_fault)
            self.hal_fault = reason
        return reason

    def _step_end_position(self, position: np.ndarray) -> np.ndarray:
        """Where the controlled point will be when the step in progress ends [m].

        A tick's step runs from the gather deadline for exactly one tick, so at tick k the
        robot is still finishing step k-1. Tick k's state, and the decision, use the point
        where that step ends, and step k starts only there (``_command`` waits for it): every
        step is then a straight segment inside the convex set the guard planned it in, as in
        the simulator, however late any tick runs."""
        if self._step_end_robot_s is None:
            return position
        remaining_s = self._step_end_robot_s - self.robot_now_s()
        return position + self.velocity * remaining_s if remaining_s > 0 else position

    def _command(self, tick: int, velocity: np.ndarray) -> None:
        """Run this tick's step: drive ``velocity`` [m/s] from the gather deadline of tick k
        to the gather deadline of tick k+1 (robot time t0 + (k + g) h to t0 + (k + 1 + g) h),
        where the HAL stops the wheels. The schedule is nominal: a late command runs for
        what is left of its step, so lateness never accumulates and never stretches a step
        beyond the segment the guard planned."""
        step_start_robot_s = self._at_step_start(tick)
        step_end_robot_s = step_start_robot_s + self.config.tick_s
        duration_s = step_end_robot_s - self.robot_now_s()
        if duration_s <= 0:  # this tick's step is already over: stay
            self._safe_stop()
            return
        try:
            self.hal.command_velocity(float(velocity[0]), float(velocity[1]), duration_s=duration_s)
            self._step_end_robot_s = step_end_robot_s
        except Exception:
            self.logger.exception("hal command failed", extra={"event": "hal_command_failed", "fields": {"tick": tick}})
            self._safe_stop()

    def _at_step_start(self, tick: int) -> float:
        """Wait for the start of step ``tick`` (the gather deadline, less the handover) and
        publish the truth of tick ``tick`` there: every robot's true pose at one instant,
        whatever its publish phase. Returns the step start [s, robot time]."""
        step_start_robot_s = self.robot_time_s(tick) + self.config.gather_fraction * self.config.tick_s
        self._wait_until(self.wall_time_of(step_start_robot_s - STEP_HANDOVER_S))
        self._publish_truth(tick, self.robot_time_s(tick))
        return step_start_robot_s

    def _follow(self, tick: int, position: np.ndarray, states: dict[str, tuple[StateMessage, float]],
                peers: set[str]) -> None:
        """Hear, from the next tick on, the robots that may come within reach (all of them
        before the first move, or with ``follow = "all"``); the rest by their beacons.
        ``peers``: the robots alive or expected this tick."""
        if self.config.follow == "all" or not self.moved:
            wanted: frozenset[str] | None = None
        else:
            tick_s = self.config.tick_s
            known = {j: (np.asarray(m.pos, dtype=float), (tick - m.tick) * tick_s) for j, (m, _) in states.items()}
            wanted = robots_to_follow(
                position, known, unknown=[j for j in peers if j not in known], links=self.links,
                followed=self._followed or frozenset(),
                reach_range_m=max(self.settings.comm_range, 2.0 * self.settings.robot_radius + 2.0 * self.settings.max_speed * tick_s),
                max_speed_mps=self.settings.max_speed,
                update_period_s=(self.config.beacon_every_ticks + 2) * tick_s,
            )
        if wanted == self._followed:
            return
        try:
            self.transport.follow(None if wanted is None else sorted(wanted))
            self._followed = wanted
            log_event(self.logger, logging.DEBUG, "follow", tick=tick,
                      robots="all" if wanted is None else sorted(wanted))
        except Exception:
            self.logger.exception("follow failed", extra={"event": "follow_failed", "fields": {"tick": tick}})

    def _publish_truth(self, tick: int, robot_t: float) -> None:
        truth = getattr(self.hal, "truth", None)
        if truth is None:
            return
        try:
            pose = truth()
            x, y = pose.control_point(self.lookahead_m)  # the law's q_i, as the states carry
            self.transport.publish_truth(TruthMessage(id=self.robot_id, t=robot_t, tick=tick, pos=(x, y),
                                                      heading=pose.heading_rad))
        except Exception:
            self.logger.exception("truth publish failed", extra={"event": "truth_failed"})

    def _track_peers(self, tick: int) -> None:
        alive = set(self.transport.alive_peers())
        for j in sorted(alive - self._known_alive):
            log_event(self.logger, logging.INFO, "peer_seen", tick=tick, peer=j)
        for j in sorted(self._known_alive - alive):
            log_event(self.logger, logging.WARNING, "peer_gone", tick=tick, peer=j)
        self._known_alive = alive

    def _network_reachable(self) -> bool:
        """The transport has a router or peer session; logs ``isolated`` / ``reconnected``
        when that changes. While isolated nobody is declared dead: a client whose router
        restarts sees every token vanish at once, and its links must outlive that (the
        neighbours are stale, so the robot holds)."""
        connected = bool(self.transport.connected())
        event = self._reachability.update(connected)
        if event is not None:
            log_event(self.logger, logging.ERROR if event == "isolated" else logging.WARNING, event)
        return connected

    def _declare_dead(self, states: dict[str, tuple[StateMessage, float]]) -> set[str]:
        """Linked neighbours whose token is gone and that were silent dead_after_s -> dead.
        A dead robot that comes back (token present again) is forgotten as dead."""
        now = self.clock()
        liveness = self.transport.peer_liveness()
        alive = self.transport.alive_peers()
        for j in list(self.dead):
            if j in alive:
                self.dead.discard(j)
                log_event(self.logger, logging.WARNING, "neighbour_back", neighbour=j)
        newly_dead: set[str] = set()
        candidates = [j for j in self.links if j not in alive and j not in self.dead]
        if not self._network_reachable() and candidates:
            return newly_dead  # cut off ourselves (router gone): their silence says nothing
        for j in candidates:
            peer = liveness.get(j)
            vanished = getattr(peer, "vanished_s", None)
            silent_since = max(self._last_heard_s.get(j, -math.inf), vanished if vanished is not None else -math.inf)
            if not math.isfinite(silent_since):
                silent_since = now  # never heard of at all: start counting now
                self._last_heard_s[j] = now
            if now - silent_since >= self.config.dead_after_s:
                newly_dead.add(j)
        for j in sorted(newly_dead):
            self.dead.add(j)
            self.stats.dead_declared += 1
            log_event(self.logger, logging.ERROR, "neighbour_dead", neighbour=j,
                      silent_s=round(now - self._last_heard_s.get(j, now), 3))
        if newly_dead:
            self.links = frozenset(j for j in self.links if j not in newly_dead)
        return newly_dead

    def _decide(self, tick: int, position: np.ndarray, usable: dict[str, StateMessage],
                ages: dict[str, int]) -> np.ndarray:
        linked = sorted(self.links)
        link_position = np.array([usable[j].pos for j in linked], dtype=float).reshape(-1, 2)
        centers, radii = self._obstacles(position)
        # Other bodies (linked or not) matter only for robots with a body radius (the guard).
        body_ids = sorted(usable) if self.settings.robot_radius > 0 else []
        views = LocalViews(
            position=position.reshape(1, 2),
            link_owner=np.zeros(len(linked), dtype=np.intp),
            link_position=link_position,
            link_age_ticks=np.array([ages[j] for j in linked], dtype=np.int64),
            link_confirmed=np.array([self.robot_id in usable[j].links for j in linked], dtype=bool),
            obstacle_owner=np.zeros(radii.shape[0], dtype=np.intp),
            obstacle_center=centers,
            obstacle_radius=radii,
            body_owner=np.zeros(len(body_ids), dtype=np.intp),
            body_position=np.array([usable[j].pos for j in body_ids], dtype=float).reshape(-1, 2),
            body_age_ticks=np.array([ages[j] for j in body_ids], dtype=np.int64),
        )
        velocity = np.asarray(decide(views, self.settings), dtype=float).reshape(-1, 2)[0]
        if not np.all(np.isfinite(velocity)):
            raise FloatingPointError(f"brain returned a non-finite velocity {velocity.tolist()}")
        return velocity

    def _obstacles(self, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        centers, radii = self._obstacle_centers, self._obstacle_radii
        sensed = self.hal.obstacles()  # [((x, y), r)] in the odometry frame
        if sensed:
            centers = np.concatenate([centers, np.array([c for c, _ in sensed], dtype=float).reshape(-1, 2)])
            radii = np.concatenate([radii, np.array([r for _, r in sensed], dtype=float)])
        if radii.size and math.isfinite(self.config.obstacle_sensing_range):
            surface = np.linalg.norm(centers - position, axis=1) - radii
            keep = surface < self.config.obstacle_sensing_range
            centers, radii = centers[keep], radii[keep]
        return centers, radii

    def _transport_counters(self) -> dict[str, Any]:
        statistics = getattr(self.transport, "statistics", None)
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
            "injected_drops": {k: v for k, v in s.injected_drops.items() if v},
            "callback_errors": s.callback_errors,
        }

    def _maybe_log_stats(self) -> None:
        now = self.clock()
        if now - self._last_stats_log_s >= self.config.stats_every_s:
            self._last_stats_log_s = now
            log_event(self.logger, logging.INFO, "stats", mode=self.mode, links=sorted(self.links),
                      dead=sorted(self.dead), **self.stats.summary(), **self._transport_counters())
