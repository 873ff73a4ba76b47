"""One tick of decision, pure: what each robot knows -> the velocity it commands.

The simulator calls ``decide`` with all N robots at once; an agent calls it with a batch of
one (``agent.views.views_from_states``). Same code, so a property shown in simulation is a
property of the robot. The law is a plugin found by name (``agent.laws``); the safety guard
(``agent.guard``) then limits its command.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent import guard, laws
from agent.control import brake, braking_travel, cap_speed
from agent.views import LocalViews, norm_rows


@dataclass(frozen=True)
class ControllerSettings:
    """Everything one tick of decision depends on.

    Attributes:
        law: name of a registered control law (``agent.laws.law_names()``).
        k: exponent of eq. (10) (dimensionless, > 0).
        gain: K_i of eq. (12).
        max_speed: speed cap |u| <= max_speed [m/s].
        guard: apply the discrete-time safety guard (``agent.guard``; docs/design.md, Guard).
        comm_range: r [m].
        hysteresis: omega [m].
        robot_radius: body radius R [m] (0 = point robots).
        tick_s: control period h [s].
        margin: safety margin of the guard [m] (covers tracking error).
        max_accel: largest change of the velocity command per second [m/s^2] the guard plans
            with (``agent.guard``: every step within it, every robot able to brake to a stop
            inside its safe set); infinite: commands may change at once (the guard of before).
            The laws themselves, guard off, are not limited.
    """

    law: str = "paper"
    k: float = 3.0
    gain: float = 1.0
    max_speed: float = 1.0
    guard: bool = False
    comm_range: float = 4.0
    hysteresis: float = 0.05
    robot_radius: float = 0.0
    tick_s: float = 0.1
    margin: float = 0.01
    max_accel: float = math.inf


def settings_from_tables(controller, swarm, tick_s: float) -> ControllerSettings:  # noqa: ANN001
    """Settings from a ``[controller]`` and a ``[swarm]`` table (a scenario's or a robot
    config's: both have the same keys) and the tick [s]."""
    return ControllerSettings(
        law=controller.law,
        k=controller.k,
        gain=controller.gain,
        max_speed=controller.max_speed,
        guard=controller.guard,
        comm_range=swarm.comm_range,
        hysteresis=swarm.hysteresis,
        robot_radius=swarm.robot_radius,
        tick_s=tick_s,
        margin=controller.margin,
        max_accel=controller.max_accel,
    )


def contact_distance(settings: ControllerSettings) -> float:
    """Distance [m] at which two bodies count as touching for the laws: the guard keeps
    centres at least 2 (R + margin) apart; 5 % more so a packed neighbour pulls no more.
    0 for point robots."""
    if settings.robot_radius <= 0:
        return 0.0
    return 2.1 * (settings.robot_radius + settings.margin)


def rejoin_velocity(position: np.ndarray, velocity: np.ndarray, toward: np.ndarray, max_speed: float) -> np.ndarray:
    """The law's ``velocity`` (N, 2) [m/s] of robots at ``position`` (N, 2) [m] with a pull
    of ``max_speed`` toward ``toward`` (N, 2) [m] added and the sum capped at ``max_speed``;
    rows of ``toward`` that are NaN (no robot to rejoin), or at the robot's own position,
    keep the law's velocity. The pull brings back a neighbour lost to a partition (declared
    dead, heard again out of link range): nothing in the law pulls toward a robot it has no
    link to, and two groups that met apart stay apart (``agent.runtime``)."""
    offset = toward - position
    distance = norm_rows(offset)
    pulled = np.isfinite(distance) & (distance > 0)
    if not pulled.any():
        return velocity
    result = velocity.copy()
    result[pulled] = cap_speed(velocity[pulled] + max_speed * offset[pulled] / distance[pulled, None], max_speed)
    return result


REJOIN_GIVE_UP_S = 10.0
"""A pull toward a lost neighbour that has not brought it ``REJOIN_PROGRESS_M`` closer in this
long [s] is given up (``RejoinProgress``)."""
REJOIN_PROGRESS_M = 0.25


@dataclass
class RejoinProgress:
    """Whether pulling toward a lost neighbour still brings it closer: the closest distance
    [m] to each one pulled toward so far and the tick it was reached. A neighbour that
    cannot be reached (behind a wall the detour cannot round, or further than this robot's
    own links let it go) would otherwise pull forever, and the robot's group would never
    meet its own centroid. ``give_up_ticks`` ticks without ``progress_m`` of approach: give
    up (the runtime forgets that it was lost; a link to it formed again and lost again
    starts anew)."""

    give_up_ticks: int
    progress_m: float = REJOIN_PROGRESS_M
    closest_m: dict[str, float] = field(default_factory=dict)
    closest_tick: dict[str, int] = field(default_factory=dict)

    def keep_pulling(self, neighbour: str, tick: int, distance_m: float) -> bool:
        """Record the distance to ``neighbour`` at ``tick``; False once it came no
        ``progress_m`` closer than its closest in ``give_up_ticks`` ticks."""
        closest = self.closest_m.get(neighbour)
        if closest is None or distance_m <= closest - self.progress_m:
            self.closest_m[neighbour], self.closest_tick[neighbour] = distance_m, tick
            return True
        return tick - self.closest_tick[neighbour] < self.give_up_ticks

    def forget(self, neighbour: str) -> None:
        """Start anew with ``neighbour`` (linked again, given up, or no longer the one pulled
        toward: only time spent pulling toward it counts)."""
        self.closest_m.pop(neighbour, None)
        self.closest_tick.pop(neighbour, None)


def decide(views: LocalViews, settings: ControllerSettings, rejoin_toward: np.ndarray | None = None) -> np.ndarray:
    """Velocity command u_i for every robot of ``views``, (N, 2) [m/s], capped at max_speed
    and, with ``settings.guard``, limited by the safety guard. ``rejoin_toward`` (N, 2) [m]
    (NaN rows: none): with the guard on, the law's command also pulls each robot toward
    that point (``rejoin_velocity``) before the guard limits it, so every link and clearance
    holds while it does; without the guard it is ignored (nothing would keep the links)."""
    inputs = laws.LawInputs(
        comm_range=settings.comm_range,
        k=settings.k,
        gain=settings.gain,
        max_speed=settings.max_speed,
        contact_distance=contact_distance(settings),
        obstacle_clearance=settings.robot_radius + settings.margin,
        tick_s=settings.tick_s,
        max_accel=settings.max_accel if settings.guard else math.inf,
    )
    velocity = laws.law_velocity(settings.law, views, inputs)
    if settings.guard:
        if rejoin_toward is not None:
            velocity = rejoin_velocity(views.position, velocity, rejoin_toward, settings.max_speed)
        velocity = guard.limit_velocity(views, velocity, settings)
    return velocity


def holding_velocity(velocity: np.ndarray, settings: ControllerSettings) -> np.ndarray:
    """The command (2,) [m/s] of a robot that holds, from the command ``velocity`` (2,) of its
    step in progress: with the guard, the hardest braking its acceleration limit allows
    (``agent.control.brake``: the guard's invariants hold while braking); else zero."""
    if not settings.guard:
        return np.zeros(2)
    return brake(np.asarray(velocity, dtype=float).reshape(1, 2), settings.max_accel, settings.tick_s)[0]


def braking_reach(velocity: np.ndarray, settings: ControllerSettings) -> float:
    """How far [m] a robot whose step in progress runs at ``velocity`` (2,) [m/s] may still
    travel while braking (``agent.control.braking_travel``; 0 without the guard): what a new
    link must leave room for (``agent.links``)."""
    if not settings.guard:
        return 0.0
    speed = np.array([float(np.hypot(*np.asarray(velocity, dtype=float).reshape(2)))])
    return float(braking_travel(speed, settings.max_accel, settings.tick_s)[0])
