"""Discrete-time safety guard (docs/design.md, Guard), pure and batched over ``LocalViews``.

The paper's guarantees (no link breaks, no obstacle is hit) hold in continuous time only.
The guard restores them for any step length h, any message loss and a bounded acceleration:
each robot's next command u_i must lie within a h of the command v_i of its step in progress
(a = ``max_accel``; |u_i - v_i| <= a h) and within the speed cap V = ``max_speed``, and the
robot must stay able to brake to a stop inside its safe set whatever its neighbours do.

Motion model (``braking_travel``, ``brake``)
    A robot commanding u for one tick ends at x = q + u h. If from the next tick on it
    brakes as hard as allowed (u_{m+1} = u_m max(0, 1 - a h/|u_m|)), it moves on along u and
    stops after  h sum_{m>=1} max(0, |u| - m a h)  <=  beta(|u|) = max(0, |u| - a h/2)^2/(2a)
    (the gap is a h^2 (f - 1/2)^2/2 for |u| = (n + f) a h). So every position it can reach
    by braking lies in its *reach disk* D(x, beta(|u|)). Braking nests: the brake command
    u_b = brake(v) gives x_b = q + u_b h with |x_b - q| = h |u_b| and
    beta(|u_b|) <= beta(|v|) - h |u_b| (check the three cases |v| < a h, a h <= |v| < 3ah/2,
    larger), hence D(x_b, beta(|u_b|)) lies inside D(q, beta(|v|)): the brake never leaves the
    reach disk it had. With a = infinity, beta = 0, u_b = 0 (hold): the guard of before.

Every constraint below bounds the new reach disk D(x, beta') (beta' = beta(|u|)) and is built
so that the brake satisfies its *true* version (with the neighbours' true tick-k states)
whenever the invariants hold at tick k. So the brake is always a safe command, also when
states go missing; it is what the guard commands when nothing better is provably safe.

Links (i, j) (``link_disks``): invariant Psi_ij = d_ij + beta_i + beta_j < r
    Psi bounds every distance the two can reach by braking. Both robots use the same tick-k
    pair of states (q, v), centre c = (q_i + q_j)/2 and split the slack of r - 2 margin:

        |x_i - c| + beta_i' <= rho_i = max(d/2 + beta_i, (r - 2 margin + beta_i - beta_j)/2)

    rho_i + rho_j = max(Psi, r - 2 margin), so Psi' <= |x_i - c| + |x_j - c| + beta_i'
    + beta_j' <= max(Psi, r - 2 margin) < r. The brake: |x_b - c| + beta_b <= d/2 + h|u_b|
    + beta_i - h|u_b| <= rho_i. At rest (beta = 0) this is the shared midpoint disk
    D(c, max(r/2 - margin, d/2)) of the guard without acceleration limit.
    Stale states. Robot i knows j's state only a ticks old, q^_j and v^_j: the true q_j is
    within delta of an estimate (``stale_estimate``: V a h of q^_j; with the acceleration
    limit, step by step the smaller of |v^_j|/2 + m a h round v^_j/2 and V round 0, summed:
    within h (k |v^_j|/2 + a h k (k + 1)/2 + (a - k) V) of q^_j + k h v^_j / 2, k the steps
    m <= a with |v^_j|/2 + m a h < V, never more than V a h nor than the capsule a h |v^_j|/2
    + a h^2 a (a + 1)/2 of all steps; below, q^_j stands for that estimate) and |v_j| <=
    min(V, |v^_j| + a a h) =: s_j,
    so beta_j <= beta(s_j) = beta^_j. With c^ = (q_i + q^_j)/2 (|c - c^| <= delta/2) and
    d >= d^ - delta,

        |x_i - c^| + beta_i' <= max((d^ - delta)/2 + beta_i, (r - 2m + beta_i - beta^_j)/2) - delta/2

    implies the true constraint: shrink, don't stop. A neighbour state without a velocity
    counts as s_j = V.
    Ray set. If robot i's reach disk is not inside that (a neighbour whose states always
    arrive a tick late, at d near r), it may still step toward q^_j: with w = (q^_j - q_i)/d^
    and y = x - q_i, the cone angle(y, w) <= 45 deg (two half-planes through q_i) and the disk
    on the diameter [q_i, q_i + L w], L = d^ - sqrt(2) delta, give
    |x - c|^2 = d^2/4 - y.(q_j - q_i) + |y|^2 <= d^2/4 - (d^ w.y - delta |y|) + L w.y
    = d^2/4 - delta (sqrt(2) w.y - |y|) <= d^2/4 (the cone gives sqrt(2) w.y >= |y|), and with
    the speed kept to beta_i' <= beta_i (|u| <= max(|v_i|, a h/2), a disk of radius h times
    that round q_i), |x - c| + beta_i' <= d/2 + beta_i <= rho_i. L <= 0: brake.
    Handshake: a link not yet confirmed (j's state does not list i yet) may not be enforced
    by j. Robot i then uses the one-sided disk |x - q^_j| + beta_i' <= r - margin - delta - V h
    - beta(V) (j ends this tick within delta + V h of q^_j with a reach of at most beta(V)),
    which keeps Psi < r this tick whatever j does, when its reach disk is inside it; otherwise
    the shared set (best effort: the link is not guaranteed until confirmed, unless j, which
    knows it, uses its shared set too). A link is created only when d + beta_i + beta_j <
    r - omega (``agent.links``), so Psi < r holds from its first tick.

Obstacles (``obstacle_planes``): invariant |q_i - q_o| - beta_i >= rho_o + R + margin
    Tangent half-plane of the obstacle inflated by R + margin at the point nearest q_i,
    n = (q_i - q_o)/|q_i - q_o|:  n.(x - q_o) - beta' >= rho_o + R + margin. It keeps the
    whole reach disk out of the (convex) inflated disk; the brake gives
    n.(x_b - q_o) - beta_b >= |q_i - q_o| - h|u_b| - beta_i + h|u_b|: inside whenever the
    invariant holds. A robot already closer (only after unguarded motion) may not go deeper:
    the offset is clipped to |q_i - q_o| - beta_i. Obstacles sensed only when near
    (``sensing_range``) are covered if that range exceeds beta(V) + V h.

Bodies (``body_planes``, R > 0): invariant Gamma_ij = d_ij - beta_i - beta_j > 2R
    Buffered Voronoi half-plane with braking: with n = (q_j - q_i)/d,

        n.(x - q_i) + beta_i' <= d/2 - sigma_i,   sigma_i = min(d/2 - beta_i, R + margin + (beta_j - beta_i)/2)

    sigma_i + sigma_j = min(Gamma, 2R + 2 margin), so Gamma' >= n.(x_j - x_i) - beta_i' -
    beta_j' >= min(Gamma, 2R + 2 margin) > 2R; the brake: n.(x_b - q_i) + beta_b <= beta_i
    <= d/2 - sigma_i. At rest: min(R + margin, d/2) on its side of the bisector, as before.
    With a state a ticks old (delta = V a h), d/2 - sigma_i >= max(beta_i, (d^ - delta)/2
    - R - margin - (beta^_j - beta_i)/2) and the true normal is tilted from n^ by at most
    theta, sin theta = delta/d^; for |x - q_i| <= V h the half-plane
    n^.(x - q_i) + beta' <= that bound - V h 2 sin(theta/2) lies inside the true one.
    delta >= d^ (no direction known): brake.

Planning (``guarded_velocity``)
    The law's command, capped at V, is moved to the nearest point of the acceleration disk
    D(v_i, a h) (the target); a target more than 90 degrees from v_i is slowed to 0.2 m/s
    while v_i is faster (``limit_turn``: a robot turns round by slowing down, never reverses
    at speed; a reversal needs |v_i| <= a h, so zero is in the disk). The constraints are
    convex in u (|x - c| and beta(|u|) are convex), so the guard searches the segment from
    the brake u_b to the target (``agent.guard_sets.segment_fraction``): along u(s) = u_b +
    s (u_t - u_b), |u(s)| <= sigma(s) = (1 - s)|u_b| + s |u_t|, beta is zero while sigma <=
    a h / 2 and below its chord after; each constraint becomes |p0 + s p1| + B s <= A (disk)
    or linear in s (half-plane) on one or two pieces, closed form; the hull of the pieces'
    intervals is feasible (convexity), the intervals are intersected per robot and the largest
    s kept. A constraint that holds at both ends holds all along and is not solved. The segment
    stays in the acceleration and speed disks (both ends do). Robots the segment stops short
    also try liveness targets, all searched from u_b in one batch: the desired point projected
    onto C_i (with the acceleration disk among the sets) by a few rounds of projection onto the
    most violated constraint (slides along active disks and half-planes), and, for robots the
    plain search leaves under half the target's progress, the desired command turned by 22.5,
    45 and 67.5 degrees either way; the most progress along the desired command wins, and among
    equal progress the larger clockwise turn (a right-hand rule: two bodies meeting head-on
    both turn right and pass). A blocked robot that nothing moves forward steps sideways, right
    first. Every chosen command is checked against the exact constraints (exact beta); any that
    fails (round-off) or any robot that must hold gets the brake. The result is within a h of
    v_i and at most V.

Tracking margin
    A real base does not land exactly on the planned point; every constraint is tightened by
    ``margin``, which must be at least the per-robot tracking error of the kinematics in use.
    Single integrator: 0. A P3DX (near-identity unicycle map, acceleration limits, motor ramp):
    ``agent.hal.kinematics.tracking_margin_m``; a scenario with the guard on is checked against
    it (``agent.scenario.required_margin_m``); its scenes set ``max_accel`` to the HAL's linear
    acceleration limit so the commands are ones the base can follow.

Units: metres, seconds. No I/O, no clock.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from agent.control import accelerate_toward, brake, braking_travel, braking_travel_of
from agent.guard_sets import (  # noqa: F401 - the sets and searches are part of the guard's API
    EPS,
    Constraints,
    inside,
    project,
    rotate,
    segment_fraction,
    stack,
    stack_copies,
    subset,
    tile,
    unit,
    with_accel_disk,
)
from agent.views import LocalViews, dot_rows, gather_rows, norm_rows, put_rows, scale_rows, take_rows, where_rows

if TYPE_CHECKING:  # pragma: no cover - typing only
    from agent.brain import ControllerSettings

# A robot counts as blocked when the plain step makes less than this fraction of the
# target's progress (then the turned candidates are tried).
BLOCKED_FRACTION = 0.5
# Turns of the desired velocity tried for blocked robots [rad]: clockwise first, the last
# two sideways.
TURNS = (-np.pi / 8, np.pi / 8, -np.pi / 4, np.pi / 4, -3 * np.pi / 8, 3 * np.pi / 8, -np.pi / 2, np.pi / 2)
# Tie-break among the projection and the forward turns: clockwise first, the larger turn first.
PREFERENCE = np.array([3, 4, 2, 5, 1, 6, 0])
# cos and sin of each turn, as ``rotate`` computes them
_TURN_COS = np.array([np.cos(angle) for angle in TURNS])
_TURN_SIN = np.array([np.sin(angle) for angle in TURNS])
# ... and of the two sides of a ray set's cone (``link_disks``)
_CONE_COS = np.array([np.cos(angle) for angle in (0.75 * np.pi, -0.75 * np.pi)])
_CONE_SIN = np.array([np.sin(angle) for angle in (0.75 * np.pi, -0.75 * np.pi)])
# A command more than 90 degrees away from the one of the step in progress is at most this
# fast while that one is faster [m/s] (``limit_turn``): no reversal at speed.
TURN_SPEED = 0.2 * (1 - 1e-9)
_EMPTY_INDEX = np.zeros(0, dtype=np.intp)
_SQRT2 = math.sqrt(2.0)
# ``slack_links``: room a link must leave beyond every reachable reach disk to count as one
# that cannot bind [m] (far above round-off, far below any margin) ...
SLACK_M = 1e-6
# ... and the number of links from which ``limit_velocity`` leaves such links out (an agent,
# with a handful, plans with all of them: the same commands either way).
SLACK_SPLIT_LINKS = 256
# ... and how much less room a fresh link's squared test leaves than the bound itself [m]
# (far above the round-off of the test, far below SLACK_M).
SLACK_RESERVE_M = 1e-12


def _norm(vectors: np.ndarray) -> np.ndarray:
    return norm_rows(vectors)


def stale_estimate(known: np.ndarray, velocity: np.ndarray | None, age: np.ndarray, max_speed: float,
                   max_accel: float, tick_s: float, speed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where a robot whose state ``age`` ticks old said ``known`` (E, 2) [m] and ``velocity``
    (E, 2) [m/s] can be now: (centre (E, 2), radius (E,) [m]). It has run A = ``age`` steps
    since, each of one tick h with a command u_m (m = 1..A) of at most V. With an
    acceleration limit a, every command changed by at most a h from the last, or the robot
    stopped at once (an e-stop), so u_m lies in the hull of the segment [0, v^] widened by
    m a h, within |v^|/2 + m a h of v^/2; and within V of 0. The position is q^ + h sum_m u_m,
    and a sum of points of disks lies in the disk of the summed centres and radii, so each
    step may take the smaller of its two disks: with k the steps for which |v^|/2 + m a h < V
    (the first ones), the robot is within h (k |v^|/2 + a h k (k + 1)/2 + (A - k) V) of
    q^ + k h v^/2; never more than V A h (k = 0, the drift disk) nor than the disk of all A
    steps widened (the capsule of before, k = A). Without a velocity or an acceleration
    limit: V A h round q^. ``speed``: |velocity| (E,) [m/s] when the caller has it already."""
    drift = max_speed * age * tick_s
    if velocity is None or not math.isfinite(max_accel):
        return known, drift
    size = _norm(velocity) if speed is None else speed
    step = max_accel * tick_s
    # k: the steps m <= A with |v^|/2 + m a h < V
    early = np.minimum(np.maximum(np.ceil((max_speed - 0.5 * size) / step) - 1.0, 0.0), age)
    radius = tick_s * (0.5 * early * size + 0.5 * step * early * (early + 1.0) + (age - early) * max_speed)
    moved = (early > 0).nonzero()[0]
    centre = known.copy()
    if moved.size:  # only stale states move their centre
        put_rows(centre, moved, take_rows(known, moved) + scale_rows(0.5 * tick_s * take_rows(early, moved),
                                                                     take_rows(velocity, moved)))
    return centre, np.minimum(radius, drift)


def _speed_bound(known: np.ndarray | None, age: np.ndarray, settings_v: float, max_accel: float,
                 tick_s: float, speed: np.ndarray | None = None) -> np.ndarray:
    """Largest speed [m/s] a robot can have now whose state ``age`` ticks old said ``known``
    (None: unknown, V); ``speed``: |known| (E,) when the caller has it already."""
    if known is None or not math.isfinite(max_accel):
        return np.full(age.shape[0], settings_v)
    return np.minimum(settings_v, (_norm(known) if speed is None else speed) + max_accel * age * tick_s)


class LinkSets(NamedTuple):
    """One constraint disk per directed link (``link_disks``), and the ray sets' cones.

    owner, center (E, 2) [m], radius (E,) [m], reach (E,) (0 for a ray set's disk), hold (E,)
    (the owner must brake), ray (E,) (the owner uses the ray set: its speed is kept to
    ``ray_speed`` (E,) [m/s]), and the cone half-planes cone_owner, cone_normal, cone_offset
    (normal . x <= offset)."""

    owner: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    reach: np.ndarray
    hold: np.ndarray
    ray: np.ndarray
    ray_speed: np.ndarray
    cone_owner: np.ndarray
    cone_normal: np.ndarray
    cone_offset: np.ndarray


def _shared_disks(own: np.ndarray, known: np.ndarray, known_velocity: np.ndarray | None, age: np.ndarray,
                  own_speed: np.ndarray, comm_range: float, margin: float, max_speed: float, tick_s: float,
                  max_accel: float) -> tuple[np.ndarray, ...]:
    """The shared reach disks of links (module docstring, Links), shrunk by staleness, link by
    link: owners at ``own`` (E, 2) [m] with speeds ``own_speed`` (E,) [m/s], their neighbours'
    states ``known`` (E, 2) [m] and ``known_velocity`` (E, 2) [m/s] ``age`` (E,) ticks old.
    Returns (other: where j may be now, drift: within how far of it [m], offset: other - own,
    distance: |offset|, reach_own: beta_i, center, radius)."""
    # where j may be now: within drift of other (V a h, or tighter with the acceleration limit)
    other_speed = None if known_velocity is None else norm_rows(known_velocity)
    other, drift = stale_estimate(known, known_velocity, age, max_speed, max_accel, tick_s, speed=other_speed)
    offset = other - own
    distance = _norm(offset)
    reach_own = braking_travel(own_speed, max_accel, tick_s)
    reach_other = braking_travel(_speed_bound(known_velocity, age, max_speed, max_accel, tick_s,
                                              speed=other_speed), max_accel, tick_s)
    center = 0.5 * (own + other)
    radius = np.maximum(0.5 * (distance - drift) + reach_own,
                        0.5 * (comm_range - 2.0 * margin + reach_own - reach_other)) - 0.5 * drift
    return other, drift, offset, distance, reach_own, center, radius


def link_disks(views: LocalViews, comm_range: float, margin: float, max_speed: float, tick_s: float,
               max_accel: float = math.inf) -> LinkSets:
    """One constraint per directed link: the shared reach disk, shrunk by staleness; the ray
    set toward the neighbour when the owner's reach disk lies outside that; the one-sided
    disk for links not yet confirmed by the handshake (module docstring)."""
    owner = views.link_owner
    own = take_rows(views.position, owner)
    age = views.ages().astype(float)
    own_speed = take_rows(views.own_speed(), owner)
    other, drift, offset, distance, reach_own, center, radius = _shared_disks(
        own, views.link_position, views.link_velocity, age, own_speed, comm_range, margin, max_speed, tick_s,
        max_accel)
    toward = unit(offset, distance)[1]
    reach = np.empty(owner.shape[0])  # np.ones without its Python-level wrapper
    reach.fill(1.0)
    outside = (radius <= 0) | (0.5 * distance + reach_own > radius)
    # Outside the shrunk set: the ray set toward q^_j (module docstring) instead of braking.
    ray_length = distance - _SQRT2 * drift
    ray = outside & (ray_length > 0)
    rays = ray.nonzero()[0]
    if rays.size:
        half_length = 0.5 * take_rows(ray_length, rays)
        put_rows(center, rays, take_rows(own, rays) + scale_rows(half_length, take_rows(toward, rays)))
        radius[rays] = half_length
        reach[rays] = 0.0
    hold = outside & ~ray
    confirmed = views.confirmed()
    if not confirmed.all():
        # whatever j does this tick (it may not enforce the link yet): it ends within drift +
        # V h of other, with a reach of at most beta(V); so Psi' <= r - margin
        worst_reach = braking_travel_of(max_speed, max_accel, tick_s)
        lone_radius = comm_range - margin - drift - max_speed * tick_s - worst_reach
        lone = ~confirmed & (lone_radius > 0) & (distance + reach_own <= lone_radius)
        lones = lone.nonzero()[0]
        if lones.size:
            put_rows(center, lones, take_rows(other, lones))
            radius[lones] = take_rows(lone_radius, lones)
            reach[lones] = 1.0
            hold[lones] = False
            ray = ray & ~lone  # a one-sided disk replaces the ray set
            rays = ray.nonzero()[0]
    ray_speed = np.maximum(own_speed, 0.5 * max_accel * tick_s) if math.isfinite(max_accel) \
        else np.full(owner.shape[0], np.inf)
    ray_owner = take_rows(owner, rays)
    ray_toward = take_rows(toward, rays)
    ray_own = take_rows(own, rays)
    cone_owner = np.concatenate([ray_owner, ray_owner])
    # rotate(ray_toward, 0.75 pi) then rotate(ray_toward, -0.75 pi), both in one pass
    x, y = ray_toward[:, 0], ray_toward[:, 1]
    cone_normal = np.empty((2 * rays.size, 2))
    cones = cone_normal.reshape(2, rays.size, 2)
    cones[:, :, 0] = _CONE_COS[:, None] * x - _CONE_SIN[:, None] * y
    cones[:, :, 1] = _CONE_SIN[:, None] * x + _CONE_COS[:, None] * y
    cone_offset = dot_rows(cone_normal, np.concatenate([ray_own, ray_own]))
    return LinkSets(owner, center, radius, reach, hold, ray, ray_speed, cone_owner, cone_normal, cone_offset)


def obstacle_planes(views: LocalViews, robot_radius: float, margin: float, max_accel: float = math.inf,
                    tick_s: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangent half-planes of the obstacles inflated by ``robot_radius + margin``, bounding
    the reach disk. Returns ``(owner, normal (M, 2), offset (M,))``: normal . x + beta' <= offset."""
    owner = views.obstacle_owner
    away = take_rows(views.position, owner) - views.obstacle_center
    distance, outward = unit(away)
    reach_own = braking_travel(take_rows(views.own_speed(), owner), max_accel, tick_s)
    clearance = np.minimum(views.obstacle_radius + robot_radius + margin, distance - reach_own)
    # outward . (x - c) - beta' >= clearance  <=>  (-outward) . x + beta' <= -(outward . c + clearance)
    normal = -outward
    offset = -(dot_rows(outward, views.obstacle_center) + clearance)
    return owner, normal, offset


def body_planes(
    views: LocalViews, robot_radius: float, margin: float, max_speed: float, tick_s: float,
    max_accel: float = math.inf,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Buffered Voronoi half-planes against the other bodies of the views, bounding the
    reach disk (robust to stale states, module docstring).

    Returns ``(owner, normal (B, 2), offset (B,), hold (B,) bool)``: normal . x + beta' <= offset.
    """
    owner = views.body_owner
    if owner.size == 0 or robot_radius <= 0:
        empty = np.zeros(0)
        return _EMPTY_INDEX, np.zeros((0, 2)), empty, np.zeros(0, dtype=bool)
    own = take_rows(views.position, owner)
    age = np.zeros(owner.shape[0]) if views.body_age_ticks is None else views.body_age_ticks.astype(float)
    other_speed = None if views.body_velocity is None else norm_rows(views.body_velocity)
    other, drift = stale_estimate(views.body_position, views.body_velocity, age, max_speed, max_accel, tick_s,
                                  speed=other_speed)
    distance, toward = unit(other - own)
    reach_own = braking_travel(take_rows(views.own_speed(), owner), max_accel, tick_s)
    reach_other = braking_travel(_speed_bound(views.body_velocity, age, max_speed, max_accel, tick_s,
                                              speed=other_speed), max_accel, tick_s)
    sine = np.minimum(1.0, drift / np.where(distance > 0, distance, 1.0))
    chord = np.sqrt(np.maximum(2.0 - 2.0 * np.sqrt(1.0 - sine * sine), 0.0))  # 2 sin(theta/2)
    bound = np.maximum(reach_own, 0.5 * (distance - drift) - (robot_radius + margin)
                       - 0.5 * (reach_other - reach_own)) - max_speed * tick_s * chord
    hold = (distance == 0) | (drift >= distance)
    offset = dot_rows(toward, own) + bound
    return owner, toward, offset, hold


def constraints(views: LocalViews, settings: "ControllerSettings") -> Constraints:
    """All constraints of every robot of ``views`` for this tick."""
    n = views.robot_count
    v, h, m, a = settings.max_speed, settings.tick_s, settings.margin, settings.max_accel
    links = link_disks(views, settings.comm_range, m, v, h, a)
    obstacle_owner, obstacle_normal, obstacle_offset = obstacle_planes(views, settings.robot_radius, m, a, h)
    body_owner, body_normal, body_offset, body_hold = body_planes(views, settings.robot_radius, m, v, h, a)
    hold = np.zeros(n, dtype=bool)
    hold[links.owner[links.hold]] = True
    hold[body_owner[body_hold]] = True
    # Ray sets keep the owner's speed (and so its reach) from growing: a disk round q_i.
    cap = np.empty(n)
    cap.fill(np.inf)
    np.minimum.at(cap, links.owner[links.ray], links.ray_speed[links.ray])
    capped = np.nonzero(np.isfinite(cap))[0]
    disk_owner = np.concatenate([links.owner, capped])
    return Constraints(
        disk_owner=disk_owner,
        disk_center=np.concatenate([links.center, views.position[capped]]),
        disk_radius=np.concatenate([links.radius, cap[capped] * h]),
        disk_reach=np.concatenate([links.reach, np.zeros(capped.shape[0])]),
        plane_owner=np.concatenate([obstacle_owner, body_owner, links.cone_owner]),
        plane_normal=np.concatenate([obstacle_normal, body_normal, links.cone_normal]),
        plane_offset=np.concatenate([obstacle_offset, body_offset, links.cone_offset]),
        plane_reach=np.concatenate([np.ones(obstacle_owner.shape[0] + body_owner.shape[0]),
                                    np.zeros(links.cone_owner.shape[0])]),
        hold=hold,
        blocking_owner=np.concatenate([obstacle_owner, body_owner]),
    )


# ---------------------------------------------------------------- planning


@dataclass(frozen=True)
class Motion:
    """What bounds a robot's next command: tick h [s], speed cap V [m/s], acceleration
    limit a [m/s^2] (inf: none)."""

    tick_s: float
    max_speed: float
    max_accel: float = math.inf


def _cap_length(vectors: np.ndarray, length: np.ndarray) -> np.ndarray:
    size = _norm(vectors)
    return scale_rows(np.where(size > length, length / np.maximum(size, 1e-300), 1.0), vectors)


def limit_turn(velocity: np.ndarray, command: np.ndarray, speed: np.ndarray | None = None) -> np.ndarray:
    """``command`` (N, 2) [m/s], slowed to at most TURN_SPEED where it points more than 90
    degrees away from ``velocity`` (N, 2), the command of the step in progress, while that is
    faster: a robot turns round by slowing down first, never by reversing at speed. Inside
    the acceleration disk whenever ``command`` is (a reversal needs |v| <= a h, so zero is in
    the disk), and every command between the brake and the result keeps to the same rule.
    ``speed``: |velocity| (N,) [m/s] when the caller has it already."""
    reverse = (dot_rows(command, velocity) < 0) & ((_norm(velocity) if speed is None else speed) > TURN_SPEED)
    turning = reverse.nonzero()[0]
    if not turning.size:
        return command
    result = command.copy()
    result[turning] = _cap_length(take_rows(command, turning), np.full(turning.shape[0], TURN_SPEED))
    return result


def _search(position: np.ndarray, velocity: np.ndarray, start: np.ndarray, wanted: np.ndarray,
            sets: Constraints, motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """The command nearest ``wanted`` within the acceleration disk (turning round only
    slowly, ``limit_turn``), searched from ``start`` (the brake): (feasible (N,), command (N, 2))."""
    end = limit_turn(velocity, accelerate_toward(velocity, wanted, motion.max_accel, motion.tick_s))
    feasible, s = segment_fraction(position, start, end, sets, motion.tick_s, motion.max_accel)
    return feasible, start + scale_rows(s, end - start)


def _best_candidate(position: np.ndarray, velocity: np.ndarray, start: np.ndarray, desired: np.ndarray,
                    sets: Constraints, motion: Motion, best: np.ndarray, best_progress: np.ndarray,
                    target_progress: np.ndarray, plain_feasible: np.ndarray, plain_moved: np.ndarray,
                    desired_unit: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Liveness candidates (module docstring) for robots whose plain search stopped short,
    all searched in one batch; returns the best command of each. ``plain_feasible`` (N,),
    ``plain_moved`` (N, 2) [m/s]: the plain search's result (before the brake replaced an
    infeasible one), which is what a robot that is not blocked gets for every turn (its turns
    are its desired command), so only the blocked robots' turns are searched.
    ``desired_unit``: ``unit(desired)`` when the caller has it already."""
    n = position.shape[0]
    h = motion.tick_s
    length, direction = unit(desired) if desired_unit is None else desired_unit
    reach = braking_travel(length, motion.max_accel, h)
    blocked = best_progress < BLOCKED_FRACTION * target_progress
    # Projected with the acceleration disk |x - (q + v h)| <= a h^2 among the sets, so a robot
    # whose reachable points all lie near a boundary still finds the part of them inside.
    projected = (project(position + h * desired, with_accel_disk(sets, position, velocity, motion.tick_s, motion.max_accel), reach)
                 - position) / h
    # Turned clockwise first (a tie goes to the right: two bodies head-on pass each other),
    # all turns at once: ``rotate`` of each angle for the blocked robots, the desired command
    # for the others.
    turns = len(TURNS)
    copies = 1 + turns
    turning = blocked.nonzero()[0]
    x, y = take_rows(desired[:, 0], turning), take_rows(desired[:, 1], turning)
    turned = np.empty((turns, turning.size, 2))
    turned[:, :, 0] = _TURN_COS[:, None] * x - _TURN_SIN[:, None] * y
    turned[:, :, 1] = _TURN_SIN[:, None] * x + _TURN_COS[:, None] * y

    rows = np.concatenate([np.arange(n)] + [turning] * turns)

    def with_turns(values: np.ndarray) -> np.ndarray:  # the n robots, then the blocked ones once per turn
        return take_rows(values, rows)

    found, reached = _search(with_turns(position), with_turns(velocity), with_turns(start),
                             _cap_length(np.concatenate([projected, turned.reshape(-1, 2)]), with_turns(length)),
                             stack_copies(sets, turning, turns), motion)
    feasible = np.empty((copies, n), dtype=bool)
    moved = np.empty((copies, n, 2))
    feasible[0], moved[0] = found[:n], reached[:n]
    feasible[1:], moved[1:] = plain_feasible, plain_moved
    feasible[1:, turning] = found[n:].reshape(turns, turning.size)
    moved[1:, turning] = reached[n:].reshape(turns, turning.size, 2)
    return _pick_best(feasible, moved, direction, length, start, blocked, best, best_progress)


def _pick_best(feasible: np.ndarray, moved: np.ndarray, direction: np.ndarray, length: np.ndarray,
               start: np.ndarray, blocked: np.ndarray, best: np.ndarray, best_progress: np.ndarray) -> np.ndarray:
    """``_best_candidate``'s choice among the searched candidates of n robots: ``feasible``
    (C, n) and ``moved`` (C, n, 2) [m/s] of each copy (the projection, the forward turns in
    TURNS order, the two sideways ones last), the desired commands' ``length`` (n,) [m/s] and
    unit ``direction`` (n, 2), the brakes ``start`` (n, 2) [m/s], the ``blocked`` robots (n,),
    and the plain search's ``best`` (n, 2) [m/s] and its progress ``best_progress`` (n,) [m/s].
    The picked copy of each robot is read by one flat index (pick n + robot) instead of three
    (pick, arange) fancy indexings; the same values."""
    n = best.shape[0]
    copies = moved.shape[0]
    along = moved[:, :, 0] * direction[:, 0]
    along += moved[:, :, 1] * direction[:, 1]
    along += 0.0  # as np.einsum("kij,ij->ki", moved, direction)
    progress = np.where(feasible, along, -np.inf)
    forward = progress[:-2]
    top = np.maximum(forward.max(axis=0), best_progress)
    # Among (nearly) equal progress the most clockwise turn wins: a robot whose progress one
    # constraint limits slides round what blocks it, to the right.
    tied = forward >= top - 1e-9 * np.abs(top) - 1e-15
    pick = np.where(tied, PREFERENCE[:, None], -1).argmax(axis=0)
    flat = pick * n
    flat += np.arange(n)  # the picked copy of each robot in the (copies, n) layout
    picked = forward.reshape(-1).take(flat)
    better = (picked > best_progress) | (tied.reshape(-1).take(flat) & (pick > 0) & blocked & (picked > 0))
    best = where_rows(better, moved.reshape(-1, 2).take(flat, axis=0), best)
    best_progress = np.where(better, picked, best_progress)
    # A sideways step makes no progress by itself: take it (right first) only when nothing
    # else moves a blocked robot forward.
    stuck = blocked & (best_progress <= 1e-3 * length)
    for side in (copies - 2, copies - 1) if stuck.any() else ():
        moves = stuck & feasible[side] & (_norm(moved[side] - start) > 1e-2 * length)
        best = where_rows(moves, moved[side], best)
        stuck &= ~moves
    return best


def guarded_velocity(position: np.ndarray, velocity: np.ndarray, desired: np.ndarray, sets: Constraints,
                     motion: Motion, liveness_sets: Callable[[np.ndarray], Constraints] | None = None,
                     speed: np.ndarray | None = None) -> np.ndarray:
    """The command each robot takes, (N, 2) [m/s], for the law's ``desired`` (capped)
    command and the commands ``velocity`` of the steps in progress: the target (desired,
    within the acceleration disk) searched from the brake, or, for robots it stops short, the
    best of the liveness candidates; the brake for robots that must hold or whose choice
    fails the exact check (module docstring). ``liveness_sets(robots)``: the constraints of
    those robots for their candidates (default: theirs of ``sets``), when ``sets`` leaves out
    constraints that bind no command within the acceleration disk. ``speed``: |velocity| (N,)
    [m/s] when the caller has it already (``LocalViews.own_speed``)."""
    h, a = motion.tick_s, motion.max_accel
    speed = _norm(velocity) if speed is None else speed
    start = brake(velocity, a, h, speed)
    target = limit_turn(velocity, accelerate_toward(velocity, desired, a, h), speed)
    feasible, s = segment_fraction(position, start, target, sets, h, a)
    plain = start + scale_rows(s, target - start)
    length, direction = unit(desired)
    progress = dot_rows(plain, direction)
    best_progress = np.where(feasible, progress, dot_rows(start, direction))
    best = where_rows(feasible, plain, start)
    short = ((~feasible | (s < 1.0)) & ~sets.hold & ((desired[:, 0] != 0) | (desired[:, 1] != 0))).nonzero()[0]
    if short.size:
        target_progress = dot_rows(take_rows(target, short), take_rows(direction, short))
        best[short] = _best_candidate(take_rows(position, short), take_rows(velocity, short), take_rows(start, short),
                                      take_rows(desired, short),
                                      subset(sets, short) if liveness_sets is None else liveness_sets(short), motion,
                                      take_rows(best, short),
                                      take_rows(best_progress, short), target_progress, take_rows(feasible, short),
                                      take_rows(plain, short), (take_rows(length, short), take_rows(direction, short)))
    ok = inside(position, best, sets, h, a) & ~sets.hold
    ok &= ~((dot_rows(best, velocity) < 0) & (speed > TURN_SPEED) & (_norm(best) > TURN_SPEED))
    if math.isfinite(a):
        ok &= _norm(best - velocity) <= a * h * (1 + 1e-9) + 1e-12
    return where_rows(ok, best, start)


def slack_links(views: LocalViews, settings: "ControllerSettings") -> np.ndarray:
    """(E,) True for the links whose constraint no command the owner can take this tick can
    reach: every command u within a h of its step in progress v has its reach disk
    D(q + u h, beta(|u|)) inside the link's shared disk with SLACK_M to spare, by bounds
    that need neither the disk nor the stale estimate (module docstring: |x - c| <= d/2 +
    h (|v| + a h) with d <= |q^_j - q_i| + a h |v^_j| / 2, and rho_i >= (r - 2 margin +
    beta_i - beta(V) - V a h) / 2). Such a constraint is inactive on every segment the
    planner searches and holds for every command it checks. False when unsure: a link not
    confirmed yet, no acceleration limit."""
    owner = views.link_owner
    v, h, m, a = settings.max_speed, settings.tick_s, settings.margin, settings.max_accel
    if not (math.isfinite(a) and math.isfinite(v)) or owner.size == 0:
        return np.zeros(owner.shape[0], dtype=bool)
    own_speed = views.own_speed()
    fastest = own_speed + a * h
    # per robot: how far its next point can get from q_i plus its largest reach, less beta_i / 2
    spread = h * fastest + braking_travel(fastest, a, h) - 0.5 * braking_travel(own_speed, a, h)
    worst_reach = braking_travel_of(v, a, h)
    limit = 0.5 * (settings.comm_range - 2.0 * m - worst_reach) - SLACK_M
    # A fresh link: d / 2 + spread <= limit, compared as d^2 <= (2 (limit - spread))^2 per robot
    # (SLACK_RESERVE_M less, so that rounding can only call a link binding, never slack).
    room = 2.0 * (limit - spread) - SLACK_RESERVE_M
    room_sq = np.where(room > 0, room * room, -1.0)
    # squared_norm_rows(link_position - position[owner]) in one (E, 2) array, in place (no
    # fresh (E, 2) temporaries: at thousands of links each costs its page faults)
    squares = gather_rows(views.position, owner)
    np.subtract(views.link_position, squares, out=squares)
    np.multiply(squares, squares, out=squares)
    distance_sq = squares[:, 0] + squares[:, 1]
    slack = distance_sq <= gather_rows(room_sq, owner)
    age = views.ages()
    stale = (age > 0).nonzero()[0]
    if stale.size:  # a stale state moves the bound on: as it was, for those links alone
        travel = gather_rows(age, stale) * h
        moved = 0.0 if views.link_velocity is None else 0.25 * travel * norm_rows(gather_rows(views.link_velocity, stale))
        # norm_rows(offset[stale]): the root of the same sum of squares
        bound = 0.5 * np.sqrt(gather_rows(distance_sq, stale)) + gather_rows(spread, gather_rows(owner, stale)) \
            + (moved + 0.5 * v * travel)
        slack[stale] = bound <= limit
    slack &= views.confirmed()
    return slack


def _rows_of_robots(views: LocalViews, robots: np.ndarray, owner: np.ndarray,
                    renumber: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The rows (in order) of ``owner`` (the owners of one kind of views row) that belong to
    the robots ``robots`` (sorted), and each row's robot renumbered 0..k-1 in that order;
    the link rows by the law's link groups when it computed them. ``renumber``: robot ->
    its number or -1 (N,), when the caller has it already."""
    if owner is views.link_owner:
        groups = views.link_groups(compute=False)  # the law's, when it computed them
        if groups is not None:
            return groups.rows_of(robots)
    if renumber is None:
        renumber = _renumbering(views.robot_count, robots)
    number = take_rows(renumber, owner)
    rows = (number >= 0).nonzero()[0]
    return rows, take_rows(number, rows)


def _renumbering(robot_count: int, robots: np.ndarray) -> np.ndarray:
    renumber = np.full(robot_count, -1, dtype=np.intp)
    renumber[robots] = np.arange(robots.shape[0])
    return renumber


def _robot_views(views: LocalViews, robots: np.ndarray) -> LocalViews:
    """The views of the robots ``robots`` (sorted) alone, renumbered 0..k-1 in that order."""
    renumber = _renumbering(views.robot_count, robots)

    def rows_of(owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _rows_of_robots(views, robots, owner, renumber)

    def pick(values: np.ndarray | None, rows: np.ndarray) -> np.ndarray | None:
        return None if values is None else take_rows(values, rows)

    link, link_owner = rows_of(views.link_owner)
    obstacle, obstacle_owner = rows_of(views.obstacle_owner)
    body, body_owner = rows_of(views.body_owner)
    return LocalViews(
        position=take_rows(views.position, robots), link_owner=link_owner,
        link_position=take_rows(views.link_position, link), link_age_ticks=pick(views.link_age_ticks, link),
        link_confirmed=pick(views.link_confirmed, link), obstacle_owner=obstacle_owner,
        obstacle_center=take_rows(views.obstacle_center, obstacle), obstacle_radius=take_rows(views.obstacle_radius, obstacle),
        body_owner=body_owner, body_position=take_rows(views.body_position, body),
        body_age_ticks=pick(views.body_age_ticks, body), velocity=pick(views.velocity, robots),
        link_velocity=pick(views.link_velocity, link), body_velocity=pick(views.body_velocity, body),
    )


def _with_slack_links(views: LocalViews, sets: Constraints, slack: np.ndarray, robots: np.ndarray,
                      settings: "ControllerSettings") -> Constraints:
    """``constraints(_robot_views(views, robots), settings)`` (the liveness candidates' sets)
    from ``sets``, the constraints of ``views`` without its slack links (``slack`` (E,),
    ``slack_links``): the robots' constraints of ``sets`` (``subset``) with the shared disks of
    their slack links (``_shared_disks``, as ``link_disks`` computes them) put back in their
    places among the binding links' disks. Every constraint is computed link by link (or
    obstacle, body, robot) and each robot's keep the order they have in its own views, so the
    result is the same, array for array; it saves a second ``link_disks`` and ``_robot_views``
    (a slack link's disk needs none of the ray set, handshake and cone work). A slack link is
    confirmed and its owner's reach disk lies inside its shared disk (``slack_links``): should
    one not be, the robots' constraints are computed afresh."""
    link, link_number = _rows_of_robots(views, robots, views.link_owner)
    is_slack = take_rows(slack, link)
    slack_at = is_slack.nonzero()[0]
    chosen = subset(sets, robots)
    if not slack_at.size:
        return chosen
    rows = take_rows(link, slack_at)
    owner = take_rows(views.link_owner, rows)
    own = take_rows(views.position, owner)
    # link_disks of those links alone: the shared disk of each (neither a ray set nor one that
    # holds, confirmed)
    _, _, _, distance, reach_own, slack_center, slack_radius = _shared_disks(
        own, take_rows(views.link_position, rows),
        None if views.link_velocity is None else take_rows(views.link_velocity, rows),
        take_rows(views.ages(), rows).astype(float), take_rows(views.own_speed(), owner),
        settings.comm_range, settings.margin, settings.max_speed, settings.tick_s, settings.max_accel)
    outside = (slack_radius <= 0) | (0.5 * distance + reach_own > slack_radius)
    if outside.any() or not take_rows(views.confirmed(), rows).all():  # pragma: no cover - not seen
        return constraints(_robot_views(views, robots), settings)
    slack_reach = np.empty(rows.shape[0])
    slack_reach.fill(1.0)
    binding_at = (~is_slack).nonzero()[0]
    count = link.shape[0]
    kept = binding_at.shape[0]  # the chosen disks: the robots' binding links in order, then their speed caps
    center = np.empty((count + chosen.disk_owner.shape[0] - kept, 2))
    radius = np.empty(center.shape[0])
    reach = np.empty(center.shape[0])
    for merged, binding_values, slack_values in ((center, chosen.disk_center, slack_center),
                                                 (radius, chosen.disk_radius, slack_radius),
                                                 (reach, chosen.disk_reach, slack_reach)):
        put_rows(merged, binding_at, binding_values[:kept])
        put_rows(merged, slack_at, slack_values)
        merged[count:] = binding_values[kept:]
    return Constraints(
        disk_owner=np.concatenate([link_number, chosen.disk_owner[kept:]]), disk_center=center,
        disk_radius=radius, disk_reach=reach, plane_owner=chosen.plane_owner, plane_normal=chosen.plane_normal,
        plane_offset=chosen.plane_offset, plane_reach=chosen.plane_reach, hold=chosen.hold,
        blocking_owner=chosen.blocking_owner,
    )


def limit_velocity(views: LocalViews, velocity: np.ndarray, settings: "ControllerSettings") -> np.ndarray:
    """The guarded velocity command (N, 2) [m/s] for the law's ``velocity`` (N, 2) [m/s]:
    the robot moves from q_i to q_i + u_i h with its reach disk inside C_i, |u_i - v_i| <=
    a h (module docstring). |result| is at most max_speed.

    With many links, the search and the final check leave out the links that cannot bind
    (``slack_links``); the liveness candidates of the robots it stops short, which may try
    points beyond the acceleration disk, get all of their constraints. The commands are the
    same as with every constraint everywhere."""
    speed = _norm(velocity)
    capped = scale_rows(np.where(speed > settings.max_speed, settings.max_speed / np.maximum(speed, 1e-300), 1.0),
                        velocity)
    motion = Motion(settings.tick_s, settings.max_speed, settings.max_accel)
    if views.link_owner.shape[0] < SLACK_SPLIT_LINKS:
        sets = constraints(views, settings)
        return guarded_velocity(views.position, views.own_velocity(), capped, sets, motion, speed=views.own_speed())
    slack = slack_links(views, settings)
    binding = (~slack).nonzero()[0]
    sets = constraints(views.with_link_rows(binding, with_groups=False), settings)  # no sums over links

    def all_constraints(robots: np.ndarray) -> Constraints:
        return _with_slack_links(views, sets, slack, robots, settings)

    return guarded_velocity(views.position, views.own_velocity(), capped, sets, motion, all_constraints,
                            speed=views.own_speed())
