"""The agent's tick loop: read HAL -> publish -> gather -> brain -> HAL (docs/design.md, One tick).

A thin shell around the pure core: the clock, the sleep, the transport and the HAL are
injected, so a fake clock and an in-memory transport make loop tests fast and exact, and the
same loop drives a simulated or a real base. Each concern is a unit of its own, testable
without running ticks: the robot clock (``agent.clock``), the tick and step schedule
(``agent.schedule``), peers and death (``agent.peers``), start-up (``agent.startup``),
following (``agent.following``), HAL health (``agent.hal_health``), views from states
(``agent.views``) and the measurements (``agent.stats``). ``AgentRuntime.step`` runs one
tick top to bottom with them.

Timing (``agent.schedule``): a robot wakes for tick k at its publish phase, reads its HAL and
publishes the state; it gathers its neighbours' tick-k states until the gather deadline,
decides, and drives step k from that deadline for one tick.

Safety rules applied here (decisions stay in ``agent.brain``):
- e-stop latched -> wheels stopped at once, mode ``estop``, until the transport's latch is reset;
- a linked neighbour with no state for ``stale_after_ticks`` -> hold (zero command, mode ``hold``);
- a linked neighbour silent ``dead_after_s`` (no signed state of its own accepted; a
  liveliness token, which anyone can declare, does not count) -> declared dead, link
  removed, logged at ERROR;
- such a lost neighbour heard again but out of link range (a partition that healed after
  the two groups moved apart) -> with the guard on, the law's command also pulls toward
  the nearest one (``agent.brain.rejoin_velocity``; logged ``rejoin``) until a link to it
  forms again (``rejoined``): else two groups that met apart would stay apart; a pull that
  brought it no 0.25 m closer in 10 s is given up (``rejoin_given_up``,
  ``agent.brain.RejoinProgress``): that neighbour cannot be reached from here;
- before the first move the robot asks the swarm's latched nodes (``query_estop_latch``):
  a robot restarted during an e-stop starts stopped;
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

import logging
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Protocol

import numpy as np

from agent.brain import REJOIN_GIVE_UP_S, RejoinProgress, braking_reach, decide, holding_velocity
from agent.clock import RobotClock
from agent.config import AgentConfig
from agent.drive import Drive
from agent.estop_watch import EstopWatch
from agent.following import Following
from agent.links import next_link_set
from agent.logs import LOGGER_NAME, log_event
from agent.messages import StateMessage, TruthMessage
from agent.peers import DeathWatch, PeerWatch
from agent.schedule import BeaconSchedule, TickSchedule
from agent.startup import StartUp
from agent.stats import Every, RuntimeStats, transport_counters
from agent.views import obstacles_in_range, views_from_states

States = dict[str, tuple[StateMessage, float]]
"""Robot id -> (its latest state, receive time [wall s])."""


class TransportLike(Protocol):
    """What the loop needs of ``agent.transport.Transport`` (the real one, or a test double)."""

    def publish_state(self, message: StateMessage, beacon: bool = False) -> None: ...
    def publish_truth(self, message: TruthMessage) -> None: ...
    def wait_for_states(self, tick: int, robot_ids: Iterable[str], timeout_s: float) -> States: ...
    def latest_states(self) -> States: ...
    def alive_peers(self) -> set[str]: ...
    def peer_liveness(self) -> dict[str, Any]: ...
    def connected(self) -> bool: ...
    def estop_latched(self) -> bool: ...
    def follow(self, robot_ids: Iterable[str] | None) -> None: ...
    def send_states_to(self, robot_ids: Iterable[str] | None) -> None: ...


class HalLike(Protocol):
    """What the loop needs of ``agent.hal.base.HAL`` (``truth()`` on simulated backends)."""

    lookahead_m: float

    def read(self) -> Any: ...  # agent.hal.base.PoseEstimate
    def command_velocity(self, velocity_x_mps: float, velocity_y_mps: float,
                         duration_s: float | None = None) -> Any: ...
    def stop(self) -> None: ...
    def obstacles(self) -> list[tuple[tuple[float, float], float]]: ...
    def health(self) -> Any: ...  # agent.hal.base.Health


@dataclass(frozen=True)
class TickReport:
    """What one tick did: its mode, the velocity commanded [m/s] and the neighbours linked,
    missing from the gather, stale, declared dead and broken off in it."""

    tick: int
    mode: str
    velocity: tuple[float, float]
    links: frozenset[str]
    gather_missing: frozenset[str]
    stale: frozenset[str]
    dead: frozenset[str]
    broken: frozenset[str]


def tick_mode(estop: bool, hal_fault: str | None, stale: frozenset[str], starting: bool) -> str:
    """The mode of a tick before deciding: ``estop`` if the e-stop is latched, ``hold`` for a
    HAL fault, a stale link or start-up, else ``run``."""
    if estop:
        return "estop"
    return "hold" if hal_fault is not None or stale or starting else "run"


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
        self.robot_clock = RobotClock(config.t0, config.time_scale, clock)
        self.schedule = TickSchedule.of(config)
        self.beacons = BeaconSchedule.for_robot(config.id, config.beacon_every_ticks)
        self.stats = RuntimeStats()
        self.links: frozenset[str] = frozenset()
        self.mode = "run"
        self.velocity = np.zeros(2)
        """The velocity of the step in progress [m/s] (the last command)."""
        self.seq = 0
        self.epoch = max(int(round(clock() * 1e6)), 0)
        """This session's epoch (wall clock at start, microseconds): states of a restarted robot
        carry a larger one, so its seq may start from 0 again."""
        self.moved = False
        self.peers = PeerWatch(self.logger)
        self.lost: set[str] = set()
        """Neighbours declared dead while linked, not linked again yet."""
        self._rejoining: str | None = None
        self._rejoin_max_age_ticks = 2 * config.beacon_every_ticks + 2
        self._rejoin_progress = RejoinProgress(give_up_ticks=max(1, round(REJOIN_GIVE_UP_S / config.tick_s)))
        self.death = DeathWatch(config.dead_after_s, self.logger)
        self.startup = StartUp(config.id, config.startup_ticks, self.logger)
        self.following = Following(transport, self.settings, config.tick_s, config.beacon_every_ticks,
                                   config.follow == "all", self.logger)
        self.drive = Drive(hal, self.schedule, self.robot_clock, self._wait_until, transport,
                           config.id, self.logger)
        self._stats_due = Every(config.stats_every_s, clock())
        self._known_obstacles = config.obstacle_arrays()
        self._stop_requested = False
        self.estop = EstopWatch(transport, self.logger)

    @property
    def lookahead_m(self) -> float:
        """Distance of the controlled point q_i ahead of the axle [m]."""
        return self.drive.lookahead_m

    @property
    def hal_fault(self) -> str | None:
        """Why the HAL is unhealthy (None while it is healthy)."""
        return self.drive.health.fault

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
        tick = self.schedule.first_tick(self.clock())
        from agent.version import tether_version

        log_event(self.logger, logging.INFO, "start", tick=tick, t0=self.config.t0,
                  tick_s=self.config.tick_s, time_scale=self.config.time_scale, swarm=self.config.swarm,
                  version=tether_version())
        ran = 0
        try:
            while not self._stop_requested:
                if max_ticks is not None and ran >= max_ticks:
                    break
                if until_tick is not None and tick > until_tick:
                    break
                self._wait_until(self.schedule.wake_s(tick))
                if self._stop_requested:
                    break
                tick = self._skip_late_ticks(tick)
                self.step(tick)
                ran += 1
                tick += 1
                if self._stats_due.due(self.clock()):
                    log_event(self.logger, logging.INFO, "stats", mode=self.mode, links=sorted(self.links),
                              dead=sorted(self.death.dead), **self._measurements())
        finally:
            self.drive.stop()
            log_event(self.logger, logging.INFO, "stopped", **self._measurements())
        return self.stats

    def _measurements(self) -> dict[str, Any]:
        """The fields of the ``stats`` and ``stopped`` log lines."""
        return {**self.stats.summary(), **transport_counters(self.transport)}

    def _skip_late_ticks(self, tick: int) -> int:
        """The tick to run now: ``tick``, or the tick in progress if the loop woke a whole
        tick late or more (too late for this tick's gather); records the lateness."""
        late_by = self.clock() - self.schedule.wake_s(tick)
        missed = self.schedule.ticks_missed(late_by)
        if missed:
            self.stats.skipped_ticks += missed
            log_event(self.logger, logging.WARNING, "ticks_skipped", tick=tick, skipped=missed,
                      late_ms=round(late_by * 1000, 3))
            tick += missed
            late_by = self.clock() - self.schedule.wake_s(tick)
        self.stats.start_lateness_s.append(max(late_by, 0.0))
        return tick

    # -------------------------------------------------------------- one tick

    def step(self, tick: int) -> TickReport:
        """Run tick ``tick`` now: read, publish, gather until the deadline, decide, command."""
        woke = self.schedule.wake_s(tick)
        pose, fault = self.drive.sense(tick)
        if pose is None:  # nothing known yet: stop, and try again next tick
            return self._blind_tick(tick)
        position = np.array(pose.control_point(self.drive.lookahead_m), dtype=float)
        if not self.moved:
            self.estop.before_first_move(tick)
        estop = self.estop.latched(tick)
        if estop or fault is not None:
            self.drive.stop()  # before anything else: wheels stop within this tick
        else:
            position = self.drive.step_end_position(position, self.velocity)
        published_mode = "estop" if estop else ("hold" if fault is not None else self.mode)
        self._publish(tick, position, pose.heading_rad, published_mode)
        states, missing = self._gather(tick)
        self.peers.update(tick, self.transport.alive_peers())
        newly_dead = self._declare_dead()
        ages = {j: max(tick - message.tick, 0) for j, (message, _) in states.items()}
        usable = {j: states[j][0] for j in states
                  if j not in self.death.dead and ages[j] <= self.config.stale_after_ticks}
        broken = self._update_links(tick, position, states, usable)
        stale = frozenset(j for j in self.links if j not in usable)
        to_hear = self.transport.alive_peers() | set(self.config.expected_peers)
        starting = (self.startup.holding(tick, self.moved, states, self.links, to_hear, self.death.dead)
                    or (not self.moved and self.estop.swarm_may_be_stopped(tick, states)))
        rejoin = self._rejoin_target(tick, position, states)
        mode = tick_mode(estop, fault, stale, starting)
        # Holding (stale neighbours, start-up) brakes as hard as the guard plans with, which
        # keeps its invariants (agent.guard); an e-stop or a HAL fault stops the wheels.
        velocity = np.zeros(2) if estop or fault is not None else holding_velocity(self.velocity, self.settings)
        self.stats.count_mode(mode, fault is not None)
        if mode == "run":
            mode, velocity = self._decide_or_hold(tick, position, usable, ages, rejoin)
        self._set_mode(tick, mode, stale, fault)
        self.velocity = velocity = self._actuate(tick, velocity, estop, fault)
        self.moved = self.moved or float(np.linalg.norm(velocity)) > 0.0
        self.following.update(tick, self.moved, position, states, to_hear, self.links, self.robot_id)
        self.stats.ticks += 1
        self.stats.loop_time_s.append(max(self.clock() - woke, 0.0))
        return TickReport(tick, self.mode, (float(velocity[0]), float(velocity[1])), self.links, missing, stale,
                          frozenset(newly_dead), frozenset(broken))

    # -------------------------------------------------------------- the parts of a tick

    def _blind_tick(self, tick: int) -> TickReport:
        """A tick with no pose ever read: wheels stopped, nothing published, mode ``hold`` (a
        HAL fault tick)."""
        self.drive.stop()
        self._set_mode(tick, "hold", frozenset(), "no pose read from the HAL yet")
        self.stats.count_mode("hold", hal_fault=True)
        self.stats.ticks += 1
        return TickReport(tick, "hold", (0.0, 0.0), self.links, frozenset(), frozenset(), frozenset(), frozenset())

    def _publish(self, tick: int, position: np.ndarray, heading: float, mode: str) -> None:
        """Publish the tick-``tick`` state (a beacon too on beacon ticks). Its ``t`` is the
        robot clock now (receivers measure latency from it)."""
        message = StateMessage(
            id=self.robot_id, epoch=self.epoch, seq=self.seq, tick=tick, t=self.robot_clock(),
            pos=(float(position[0]), float(position[1])), heading=float(heading),
            vel=(float(self.velocity[0]), float(self.velocity[1])),
            links=tuple(sorted(self.links)), mode=mode,
        )
        self.seq += 1
        try:
            self.transport.publish_state(message, beacon=self.beacons.is_beacon(tick))
        except Exception:
            self.logger.exception("publish failed", extra={"event": "publish_failed", "fields": {"tick": tick}})

    def _gather(self, tick: int) -> tuple[States, frozenset[str]]:
        """Wait until the gather deadline for the linked neighbours' tick-``tick`` states
        (and, before the first move, every peer alive or expected). Returns the latest
        states of the others and the awaited robots whose tick-``tick`` state is missing."""
        awaited = {j for j in self.links if j not in self.death.dead}
        if not self.moved:
            awaited |= set(self.transport.alive_peers()) | set(self.config.expected_peers)
        timeout_s = max(self.schedule.gather_deadline_s(tick) - self.clock(), 0.0)
        states = self.transport.wait_for_states(tick, awaited, timeout_s)
        states = {j: v for j, v in states.items() if j != self.robot_id}
        missing = frozenset(j for j in awaited if j not in states or states[j][0].tick < tick)
        if missing:
            self.stats.gather_misses += 1
            log_event(self.logger, logging.DEBUG, "gather_miss", tick=tick, missing=sorted(missing))
        for j, (message, received_s) in states.items():
            if self.death.heard(j, received_s) and message.tick == tick:
                # a fresh state: publish-to-receive latency (same clock)
                self.stats.latency_s.append(received_s - self.robot_clock.wall_time_of(message.t))
        return states, missing

    def _declare_dead(self) -> set[str]:
        """The linked neighbours declared dead now (``agent.peers.DeathWatch``), unlinked."""
        now_s = self.clock()
        newly_dead = self.death.update(now_s, self.links, bool(self.transport.connected()),
                                       tokens=self.transport.alive_peers())
        self.stats.dead_declared += len(newly_dead)
        if newly_dead:
            self.links = frozenset(j for j in self.links if j not in newly_dead)
            self.lost |= newly_dead
        return newly_dead

    def _rejoin_target(self, tick: int, position: np.ndarray, states: States) -> np.ndarray | None:
        """Where to pull toward this tick (``agent.brain.rejoin_velocity``): the nearest lost
        neighbour (declared dead while linked) that is alive again (a state accepted since)
        and was heard within two beacon periods, or None. A lost neighbour linked again is
        forgotten (``rejoined``); ``rejoin`` is logged when the one pulled toward changes."""
        for j in sorted(self.lost & self.links):
            self.lost.discard(j)
            self._rejoin_progress.forget(j)
            log_event(self.logger, logging.INFO, "rejoined", tick=tick, neighbour=j)
        distances = {j: float(np.linalg.norm(np.asarray(states[j][0].pos) - position)) for j in self.lost
                     if j in states and j not in self.death.dead
                     and tick - states[j][0].tick <= self._rejoin_max_age_ticks}
        nearest = min(distances, key=lambda j: (distances[j], j)) if distances else None
        if self._rejoining is not None and nearest != self._rejoining:
            self._rejoin_progress.forget(self._rejoining)
        if nearest is not None and not self._rejoin_progress.keep_pulling(nearest, tick, distances[nearest]):
            self.lost.discard(nearest)  # no closer in REJOIN_GIVE_UP_S: unreachable from here
            self._rejoin_progress.forget(nearest)
            log_event(self.logger, logging.WARNING, "rejoin_given_up", tick=tick, neighbour=nearest,
                      distance_m=round(distances[nearest], 3))
            nearest = None
        if nearest != self._rejoining:
            if nearest is not None:
                log_event(self.logger, logging.INFO, "rejoin", tick=tick, neighbour=nearest,
                          distance_m=round(distances[nearest], 3))
            self._rejoining = nearest
        return None if nearest is None else np.asarray(states[nearest][0].pos, dtype=float)

    def _update_links(self, tick: int, position: np.ndarray, states: States,
                      usable: dict[str, StateMessage]) -> frozenset[str]:
        """Update the links from the neighbours' positions (``agent.links.next_link_set``);
        logs ``link_broken`` and ``link_added``. Returns the links broken. Before the first
        move links form as at t = 0 (d < r) from each peer's latest state of any age
        (``agent.startup``); after it from the usable states."""
        starting_up = not self.moved
        dead = self.death.dead
        sources = {j: m for j, (m, _) in states.items() if j not in dead} if starting_up else usable
        links, broken = next_link_set(
            position, self.links, {j: np.asarray(m.pos) for j, m in sources.items()},
            self.settings.comm_range, self.settings.hysteresis, first_tick=starting_up,
            reach=braking_reach(self.velocity, self.settings),  # a new link needs d + reaches < r - omega
            neighbour_reach={j: braking_reach(np.asarray(m.vel), self.settings) for j, m in sources.items()},
        )
        links = frozenset(j for j in links if j not in dead)
        for j in sorted(broken):
            self.stats.links_broken += 1
            log_event(self.logger, logging.WARNING, "link_broken", tick=tick, neighbour=j,
                      distance_m=round(float(np.linalg.norm(position - np.asarray(sources[j].pos))), 4))
        for j in sorted(links - self.links):
            log_event(self.logger, logging.INFO, "link_added", tick=tick, neighbour=j)
        self.links = links
        return broken

    def _decide_or_hold(self, tick: int, position: np.ndarray, usable: dict[str, StateMessage],
                        ages: dict[str, int], rejoin: np.ndarray | None = None) -> tuple[str, np.ndarray]:
        """``("run", velocity)`` from the brain (pulled toward ``rejoin`` [m] if given), or
        ``("hold", 0)`` if deciding failed: a bug or a pathological scene must not stop the
        loop (``decide_failed`` is logged)."""
        try:
            centers, radii = obstacles_in_range(position, *self._known_obstacles, self.hal.obstacles(),
                                                self.config.obstacle_sensing_range)
            # Other bodies (linked or not) matter only for robots with a body radius (the guard).
            views = views_from_states(position, self.robot_id, self.links, usable, ages, centers, radii,
                                      with_bodies=self.settings.robot_radius > 0, velocity=self.velocity)
            velocity = np.asarray(decide(views, self.settings, None if rejoin is None else rejoin.reshape(1, 2)),
                                  dtype=float).reshape(-1, 2)[0]
            if not np.all(np.isfinite(velocity)):
                raise FloatingPointError(f"brain returned a non-finite velocity {velocity.tolist()}")
            return "run", velocity
        except Exception:
            self.stats.decide_errors += 1
            self.logger.exception("decide failed", extra={"event": "decide_failed", "fields": {"tick": tick}})
            return "hold", np.zeros(2)

    def _set_mode(self, tick: int, mode: str, stale: frozenset[str], fault: str | None) -> None:
        """Enter ``mode``; logs ``mode`` when it changes (INFO into ``run``, else WARNING)."""
        if mode != self.mode:
            log_event(self.logger, logging.INFO if mode == "run" else logging.WARNING, "mode",
                      tick=tick, mode=mode, previous=self.mode, stale=sorted(stale),
                      **({"reason": fault} if fault is not None else {}))
        self.mode = mode

    def _actuate(self, tick: int, velocity: np.ndarray, estop: bool, fault: str | None) -> np.ndarray:
        """Drive step ``tick`` at ``velocity`` [m/s], or keep the wheels stopped for an e-stop
        or a HAL fault; an e-stop latched during the gather wins (mode ``estop``). Returns
        the velocity commanded."""
        if not estop and self.estop.latched(tick):  # re-check: an e-stop during gather wins
            self.drive.hold(tick)
            self.mode = "estop"
            return np.zeros(2)
        if estop or fault is not None:
            self.drive.hold(tick)
        else:
            self.drive.command(tick, velocity)
        return velocity
