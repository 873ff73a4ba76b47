"""Vectorised N-robot simulator that calls ``agent.brain`` (no network).

The core is one pure function, ``transition(state, config, rng) -> (state, info)``, that steps
arrays of all robots: deliver neighbour states (with packet loss), build every robot's local
view, decide with the brain, integrate, update the information graph. ``World`` is the thin
stateful shell around it (reset, step, run).

Robot models:
- ``single-integrator``: q' = u (eq. (1)), integrated exactly over one step.
- ``p3dx``: a differential-drive P3DX, moved with the same kinematics module as the HAL
  (``agent.hal.kinematics``) and the same command pipeline as ``agent.hal.base.HAL``: the
  brain's velocity u for the controlled point q (``lookahead_m`` ahead of the axle; the law's
  q_i) -> near-identity map to (v, omega) at the current heading -> ``limit_unicycle``
  (speed, turn-rate and wheel limits, one common factor) -> ``limit_acceleration`` (one tick's
  change) -> wheel speeds; then the body of ``agent.hal.sim_p3dx``: each wheel ramps to its
  command at the motor acceleration limit, the pose follows exact arcs per substep. No slip
  noise (the simulator's positions are ground truth; odometry is the agents' business).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from agent.brain import ControllerSettings, decide
from agent.control import braking_travel
from agent.hal import kinematics
from agent.links import PairTable, initial_pairs, update_links
from agent.views import GROUPED_SUM_EDGES, LocalViews, gather_rows, norm_rows, put_rows, replaced, take_rows, where_rows


@dataclass(frozen=True)
class DifferentialDrive:
    """Body and command limits of model ``p3dx`` (values of ``agent/hal/p3dx.toml``).

    Attributes: lookahead_m [m], wheel_radius_m [m], track_m [m], max_speed_mps [m/s],
    max_turn_rate_radps [rad/s], max_wheel_speed_radps [rad/s], max_linear_accel_mps2
    [m/s^2], max_angular_accel_radps2 [rad/s^2] (the commanded profile, as the HAL limits
    it), max_wheel_accel_radps2 [rad/s^2] (the motors), substep_s [s] (body integration).
    """

    lookahead_m: float
    wheel_radius_m: float
    track_m: float
    max_speed_mps: float
    max_turn_rate_radps: float
    max_wheel_speed_radps: float
    max_linear_accel_mps2: float
    max_angular_accel_radps2: float
    max_wheel_accel_radps2: float
    substep_s: float = 0.005

    @classmethod
    def from_params(cls, params=None, substep_s: float = 0.005) -> "DifferentialDrive":  # noqa: ANN001
        """From ``agent.hal.params.P3DXParams`` (default: the packaged P3DX file)."""
        from agent.hal.params import load_params

        p = params if params is not None else load_params()
        return cls(lookahead_m=p.lookahead_m, wheel_radius_m=p.wheel_radius_m, track_m=p.track_m,
                   max_speed_mps=p.max_speed_mps, max_turn_rate_radps=p.max_turn_rate_radps,
                   max_wheel_speed_radps=p.max_wheel_speed_radps,
                   max_linear_accel_mps2=p.max_linear_accel_mps2,
                   max_angular_accel_radps2=p.max_angular_accel_radps2,
                   max_wheel_accel_radps2=p.max_wheel_accel_radps2, substep_s=substep_s)


@dataclass(frozen=True)
class WorldConfig:
    """Everything a run depends on besides the state.

    Attributes:
        settings: the brain's settings (law, gains, ranges, tick).
        obstacle_centers: (M, 2) [m]; obstacle_radii: (M,) [m].
        sensing_range: obstacles closer than this (centre distance minus radius) are perceived [m].
        packet_loss: probability that one robot's tick state is lost for one receiver.
        model: robot model name ("single-integrator" or "p3dx").
        drive: body and limits of model "p3dx" (default: the packaged P3DX parameters).
    """

    settings: ControllerSettings
    obstacle_centers: np.ndarray
    obstacle_radii: np.ndarray
    sensing_range: float
    packet_loss: float = 0.0
    model: str = "single-integrator"
    drive: DifferentialDrive | None = None


@dataclass(frozen=True)
class WorldState:
    """The whole swarm at one tick.

    Attributes:
        tick: step counter k; time_s = k * dt.
        position: (N, 2) true positions [m].
        heading: (N,) headings [rad] (direction of motion for point robots).
        links: (E, 2) established links i < j, sorted.
        edge_owner, edge_other: (2E,) directed links owner -> neighbour, key-sorted.
        edge_known_position: (2E, 2) the neighbour's position as last received by the owner [m].
        edge_age_ticks: (2E,) age of that knowledge in ticks.
        edge_confirmed: (2E,) the link handshake: the owner has received a state of the
            neighbour that lists the owner as a link (links of t = 0 start confirmed; a link
            created later is confirmed by the first state received after its creation).
        body_owner, body_other: (2B,) directed pairs of robots closer than r (every robot
            hears every robot in range), key-sorted; empty for point robots.
        body_known_position: (2B, 2) the other robot's position as last received [m].
        body_age_ticks: (2B,) age of that knowledge in ticks.
        wheel_speeds: (N, 2) true (left, right) wheel speeds [rad/s] (model p3dx; else empty).
        command: (N, 2) the (v [m/s], omega [rad/s]) last commanded (model p3dx; else empty).
        velocity: (N, 2) the velocity commands of the step just run [m/s] (the step in
            progress of a robot's tick-k state: what its state says in ``vel``).
        edge_known_velocity: (2E, 2) the neighbour's ``velocity`` as last received [m/s].
        body_known_velocity: (2B, 2) likewise for body pairs [m/s].
        pair_table: the candidate pairs of the link update (``agent.links.PairTable``), kept
            from tick to tick so the pairs in range are not searched anew every tick; None:
            built at the next step. Not part of what the swarm is (not compared).
        edge_starts: (``edge_owner``, starts (N + 1,) int64): where each robot's edges start
            in that ``edge_owner`` array, kept through the edge merge so the views need not
            search for them (``LocalViews.with_link_starts``); used only while its array is
            the state's ``edge_owner``. None: searched for. Not compared either.
    """

    tick: int
    time_s: float
    position: np.ndarray
    heading: np.ndarray
    links: np.ndarray
    edge_owner: np.ndarray
    edge_other: np.ndarray
    edge_known_position: np.ndarray
    edge_age_ticks: np.ndarray
    edge_confirmed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    body_owner: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    body_other: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    body_known_position: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    body_age_ticks: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    wheel_speeds: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    command: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    edge_known_velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    body_known_velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    pair_table: PairTable | None = field(default=None, compare=False, repr=False)
    edge_starts: tuple[np.ndarray, np.ndarray] | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class StepInfo:
    """What happened during one step: commanded velocity (N, 2) [m/s] of the controlled
    points, the links that were established while the robots moved (E, 2), the links that
    broke (b, 2), and (model p3dx) the wheel speeds commanded (N, 2) [rad/s]."""

    velocity: np.ndarray
    links_before: np.ndarray
    broken: np.ndarray
    wheel_speeds: np.ndarray | None = None


def _directed_edges(links: np.ndarray, robot_count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    owner = np.concatenate([links[:, 0], links[:, 1]])
    other = np.concatenate([links[:, 1], links[:, 0]])
    keys = owner.astype(np.int64) * robot_count + other
    order = np.argsort(keys, kind="stable")
    return owner[order], other[order], keys[order]


def _lookup(old_keys: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For sorted ``old_keys``: (slot, found) of each of ``keys``."""
    if old_keys.size == 0:
        return np.zeros(keys.shape, dtype=np.intp), np.zeros(keys.shape, dtype=bool)
    slot = np.minimum(np.searchsorted(old_keys, keys), old_keys.shape[0] - 1)
    return slot, old_keys[slot] == keys


def _in_range_pairs(positions: np.ndarray, comm_range: float) -> np.ndarray:
    """(P, 2) pairs i < j closer than r (strict), by KD-tree."""
    if positions.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.intp)
    pairs = cKDTree(positions).query_pairs(np.nextafter(comm_range, 0.0), output_type="ndarray")
    return np.sort(pairs, axis=1).astype(np.intp) if pairs.size else np.zeros((0, 2), dtype=np.intp)


def initial_state(
    positions: np.ndarray, headings: np.ndarray, comm_range: float, bodies: bool = False
) -> WorldState:
    """The state at t = 0: every pair closer than r linked (and confirmed), every robot
    knowing its neighbours' true positions. ``bodies``: also track every pair in range
    (body views of the guard)."""
    positions = np.asarray(positions, dtype=float).reshape(-1, 2)
    n = positions.shape[0]
    links = initial_pairs(positions, comm_range)
    owner, other, _ = _directed_edges(links, n)
    state = WorldState(
        tick=0,
        time_s=0.0,
        position=positions.copy(),
        heading=np.asarray(headings, dtype=float).copy(),
        links=links,
        edge_owner=owner,
        edge_other=other,
        edge_known_position=positions[other].copy(),
        edge_age_ticks=np.zeros(owner.shape[0], dtype=np.int64),
        edge_confirmed=np.ones(owner.shape[0], dtype=bool),
        velocity=np.zeros((n, 2)),
        edge_known_velocity=np.zeros((owner.shape[0], 2)),
    )
    if bodies:
        body_owner, body_other, _ = _directed_edges(_in_range_pairs(positions, comm_range), n)
        state = replace(
            state,
            body_owner=body_owner,
            body_other=body_other,
            body_known_position=positions[body_other].copy(),
            body_age_ticks=np.zeros(body_owner.shape[0], dtype=np.int64),
            body_known_velocity=np.zeros((body_owner.shape[0], 2)),
        )
    return state


def _merged_edges(state: WorldState, links: np.ndarray, removed: np.ndarray, added: np.ndarray) -> WorldState | None:
    """``_rekey_edges`` when ``links`` are the state's links less ``removed`` (b, 2) plus
    ``added`` (a, 2) (sorted): the kept directed edges keep their rows in order, the new
    ones are inserted at their keys, without sorting or looking up every edge again. None
    when the state's edge arrays do not match that (then ``_rekey_edges`` rebuilds them)."""
    fields = _merged_edge_fields(state, links, removed, added, state.position, state.velocity)
    return None if fields is None else replace(state, **fields)


def _merged_edge_fields(state: WorldState, links: np.ndarray, removed: np.ndarray, added: np.ndarray,
                        position: np.ndarray, velocity: np.ndarray) -> dict | None:
    """The edge fields of ``_merged_edges``, a new link starting from ``position`` (N, 2) [m]
    and ``velocity`` (N, 2) [m/s] (the state's after its step); None as there."""
    robot_count = state.position.shape[0]
    edge_count = state.edge_owner.shape[0]
    if edge_count != 2 * state.links.shape[0] \
            or 2 * links.shape[0] != edge_count - 2 * removed.shape[0] + 2 * added.shape[0]:
        return None
    old_keys = state.edge_owner.astype(np.int64, copy=False) * robot_count + state.edge_other
    if removed.shape[0]:
        removed_keys = np.concatenate([removed[:, 0].astype(np.int64) * robot_count + removed[:, 1],
                                       removed[:, 1].astype(np.int64) * robot_count + removed[:, 0]])
        slot = np.searchsorted(old_keys, removed_keys)
        if np.any(slot >= edge_count) or np.any(take_rows(old_keys, np.minimum(slot, edge_count - 1)) != removed_keys):
            return None
        kept = np.delete(np.arange(edge_count), slot)
        kept_keys = take_rows(old_keys, kept)
    else:  # no link broke (with the guard, every step)
        kept, kept_keys = np.arange(edge_count), old_keys
    added_keys = np.sort(np.concatenate([added[:, 0].astype(np.int64) * robot_count + added[:, 1],
                                         added[:, 1].astype(np.int64) * robot_count + added[:, 0]]))
    at = np.searchsorted(kept_keys, added_keys)
    if kept.size and np.any(take_rows(kept_keys, np.minimum(at, kept.size - 1)) == added_keys):
        return None  # an added link that is there already
    # rows of the new arrays: the kept rows of the old ones, the added ones at ``fresh``
    fresh = at + np.arange(added_keys.shape[0])
    # the old row of each new row, in order (0 at the fresh ones: overwritten below)
    old_row = np.ones(kept.shape[0] + fresh.shape[0], dtype=bool)
    old_row[fresh] = False
    source = np.zeros(old_row.shape[0], dtype=np.intp)
    source[old_row] = kept
    added_owner = (added_keys // robot_count).astype(np.intp)
    added_other = (added_keys % robot_count).astype(np.intp)

    def merged(old: np.ndarray, new: np.ndarray | float) -> np.ndarray:
        rows = gather_rows(old, source) if old.shape[0] else np.empty((source.shape[0],) + old.shape[1:], old.dtype)
        if isinstance(new, np.ndarray):
            put_rows(rows, fresh, new)
        else:
            rows[fresh] = new
        return rows

    edge_owner = merged(state.edge_owner, added_owner)
    starts = None
    if state.edge_starts is not None and state.edge_starts[0] is state.edge_owner and not removed.shape[0]:
        # each robot's edges start later by the edges added to the robots before it
        added_before = np.zeros(robot_count + 1, dtype=np.int64)
        np.cumsum(np.bincount(added_owner, minlength=robot_count), out=added_before[1:])
        starts = (edge_owner, state.edge_starts[1] + added_before)
    return dict(
        links=links,
        edge_starts=starts,
        edge_owner=edge_owner,
        edge_other=merged(state.edge_other, added_other),
        edge_known_position=merged(state.edge_known_position, take_rows(position, added_other)),
        edge_known_velocity=merged(state.edge_known_velocity, take_rows(velocity, added_other)),
        edge_age_ticks=merged(state.edge_age_ticks, 0),
        edge_confirmed=merged(state.edge_confirmed, False),
    )


def _rekey_edges(state: WorldState, links: np.ndarray, removed: np.ndarray | None = None,
                 added: np.ndarray | None = None) -> WorldState:
    """Directed-edge arrays for a new link set, carrying knowledge over for kept links; a new
    link starts with the neighbour's current state (it was created on hearing it), not yet
    confirmed by the handshake. With ``removed`` and ``added`` (what changed from the state's
    links), only those edges are touched."""
    if removed is not None and added is not None:
        merged = _merged_edges(state, links, removed, added)
        if merged is not None:
            return merged
    robot_count = state.position.shape[0]
    owner, other, keys = _directed_edges(links, robot_count)
    old_keys = state.edge_owner.astype(np.int64) * robot_count + state.edge_other
    slot, found = _lookup(old_keys, keys)
    known = state.position[other].copy()
    known_velocity = state.velocity[other].copy()
    age = np.zeros(keys.shape[0], dtype=np.int64)
    confirmed = np.zeros(keys.shape[0], dtype=bool)
    known[found] = state.edge_known_position[slot[found]]
    known_velocity[found] = state.edge_known_velocity[slot[found]]
    age[found] = state.edge_age_ticks[slot[found]]
    confirmed[found] = state.edge_confirmed[slot[found]]
    return replace(
        state,
        links=links,
        edge_owner=owner,
        edge_other=other,
        edge_known_position=known,
        edge_known_velocity=known_velocity,
        edge_age_ticks=age,
        edge_confirmed=confirmed,
    )


def _rekey_bodies(state: WorldState, comm_range: float) -> WorldState:
    """Body pairs for the robots' new positions: pairs still in range keep their knowledge;
    a pair coming into range starts with the other's current state (heard as it came)."""
    robot_count = state.position.shape[0]
    owner, other, keys = _directed_edges(_in_range_pairs(state.position, comm_range), robot_count)
    old_keys = state.body_owner.astype(np.int64) * robot_count + state.body_other
    slot, found = _lookup(old_keys, keys)
    known = np.where(found[:, None], state.body_known_position[slot] if old_keys.size else 0.0, state.position[other])
    known_velocity = np.where(found[:, None], state.body_known_velocity[slot] if old_keys.size else 0.0,
                              state.velocity[other])
    age = np.where(found, state.body_age_ticks[slot] if old_keys.size else 0, 0).astype(np.int64)
    return replace(state, body_owner=owner, body_other=other, body_known_position=known, body_age_ticks=age,
                   body_known_velocity=known_velocity)


def _received_rows(received: np.ndarray, state: WorldState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The link knowledge after delivery, for ``received`` (2E,) (True: this tick's state
    arrived): (known positions (2E, 2) [m], known velocities (2E, 2) [m/s], ages (2E,)
    [ticks]). The values of ``where_rows(received, fresh, old)`` and ``np.where(received, 0,
    age + 1)``, built as the fresh rows with the (few) lost ones copied back: a row-wise
    select over every edge costs about three times as much."""
    lost = (~received).nonzero()[0]
    known = gather_rows(state.position, state.edge_other)
    known_velocity = gather_rows(state.velocity, state.edge_other)
    age = np.zeros(received.shape[0], dtype=state.edge_age_ticks.dtype)
    if lost.size:
        put_rows(known, lost, gather_rows(state.edge_known_position, lost))
        put_rows(known_velocity, lost, gather_rows(state.edge_known_velocity, lost))
        age[lost] = gather_rows(state.edge_age_ticks, lost) + 1
    return known, known_velocity, age


def deliver_states(state: WorldState, packet_loss: float, rng: np.random.Generator) -> WorldState:
    """Each owner receives each neighbour's tick-k state with probability 1 - packet_loss;
    a lost state leaves the old knowledge one tick older. A received state confirms the link
    (the neighbour's state lists the owner: links are symmetric in the simulator).

    With body pairs tracked, one draw per directed pair in range serves both the body view
    and the link view (one message per robot and tick)."""
    tracked = state.body_owner.size > 0
    owner = state.body_owner if tracked else state.edge_owner
    if packet_loss <= 0.0:
        received = np.ones(owner.shape[0], dtype=bool)
    else:
        received = rng.random(owner.shape[0]) >= packet_loss
    if not tracked:
        known, known_velocity, age = _received_rows(received, state)
        return replaced(
            state, edge_known_position=known, edge_known_velocity=known_velocity, edge_age_ticks=age,
            edge_confirmed=state.edge_confirmed | received,
        )
    body_known = where_rows(received, take_rows(state.position, state.body_other), state.body_known_position)
    body_known_velocity = where_rows(received, take_rows(state.velocity, state.body_other), state.body_known_velocity)
    body_age = np.where(received, 0, state.body_age_ticks + 1)
    robot_count = state.position.shape[0]
    body_keys = state.body_owner.astype(np.int64) * robot_count + state.body_other
    edge_keys = state.edge_owner.astype(np.int64) * robot_count + state.edge_other
    slot, found = _lookup(body_keys, edge_keys)
    # Links are pairs closer than r, hence always body pairs; keep old knowledge otherwise.
    edge_known = np.where(found[:, None], body_known[slot] if body_keys.size else 0.0, state.edge_known_position)
    edge_known_velocity = np.where(found[:, None], body_known_velocity[slot] if body_keys.size else 0.0,
                                   state.edge_known_velocity)
    edge_age = np.where(found, body_age[slot] if body_keys.size else 0, state.edge_age_ticks + 1)
    edge_received = found & (received[slot] if body_keys.size else False)
    return replaced(
        state,
        body_known_position=body_known,
        body_known_velocity=body_known_velocity,
        body_age_ticks=body_age,
        edge_known_position=edge_known,
        edge_known_velocity=edge_known_velocity,
        edge_age_ticks=edge_age,
        edge_confirmed=state.edge_confirmed | edge_received,
    )


def perceived_obstacles(
    position: np.ndarray, centers: np.ndarray, radii: np.ndarray, sensing_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """(owner, obstacle index) pairs for every obstacle whose surface is within
    ``sensing_range`` of a robot [m]: the set O(i) of eq. (7)."""
    if radii.size == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    if not np.isfinite(sensing_range):
        n, m = position.shape[0], radii.shape[0]
        return np.repeat(np.arange(n, dtype=np.intp), m), np.tile(np.arange(m, dtype=np.intp), n)
    # (M, N): a few obstacles by many robots, so numpy's loops run along the robots (an (N, M)
    # broadcast runs M-long inner loops, about ten times as slow); the same values
    across = position[:, 0][None, :] - centers[:, 0, None]
    along = position[:, 1][None, :] - centers[:, 1, None]
    distance = np.sqrt(across * across + along * along) - radii[:, None]  # as np.linalg.norm
    # np.nonzero(distance.T < sensing_range), robot by robot, from the flat indices of (N, M)
    flat = (distance < sensing_range).T.ravel().nonzero()[0]
    owner = flat // radii.shape[0]
    return owner, flat - owner * radii.shape[0]


def with_velocities(state: WorldState) -> WorldState:
    """``state`` with zero velocities (at rest) where it carries none (a state built by hand)."""
    n, e, b = state.position.shape[0], state.edge_owner.shape[0], state.body_owner.shape[0]
    if state.velocity.shape[0] == n and state.edge_known_velocity.shape[0] == e \
            and state.body_known_velocity.shape[0] == b:
        return state
    return replace(
        state,
        velocity=state.velocity if state.velocity.shape[0] == n else np.zeros((n, 2)),
        edge_known_velocity=state.edge_known_velocity if state.edge_known_velocity.shape[0] == e else np.zeros((e, 2)),
        body_known_velocity=state.body_known_velocity if state.body_known_velocity.shape[0] == b else np.zeros((b, 2)),
    )


def local_views(state: WorldState, config: WorldConfig) -> LocalViews:
    """Every robot's view at this tick: own true position and command of the step just run,
    neighbours as last received (position and velocity, with age and handshake flag),
    obstacles within sensing range, and, for bodies, every robot in range as last received."""
    state = with_velocities(state)
    owner, obstacle = perceived_obstacles(
        state.position, config.obstacle_centers, config.obstacle_radii, config.sensing_range
    )
    views = LocalViews(
        position=state.position,
        link_owner=state.edge_owner,
        link_position=state.edge_known_position,
        link_age_ticks=state.edge_age_ticks,
        link_confirmed=state.edge_confirmed,
        obstacle_owner=owner,
        obstacle_center=take_rows(config.obstacle_centers, obstacle),
        obstacle_radius=take_rows(config.obstacle_radii, obstacle),
        body_owner=state.body_owner,
        body_position=state.body_known_position,
        body_age_ticks=state.body_age_ticks,
        velocity=state.velocity,
        link_velocity=state.edge_known_velocity,
        body_velocity=state.body_known_velocity,
    )
    if state.edge_starts is not None and state.edge_starts[0] is state.edge_owner:
        views.with_link_starts(state.edge_starts[1])
    return views


def edge_starts(state: WorldState) -> tuple[np.ndarray, np.ndarray] | None:
    """``WorldState.edge_starts`` for the state's edges, searched for (None for too few edges
    to be summed by groups, ``agent.views.GROUPED_SUM_EDGES``)."""
    owner = state.edge_owner
    if owner.shape[0] < GROUPED_SUM_EDGES:
        return None
    return owner, np.searchsorted(owner, np.arange(state.position.shape[0] + 1)).astype(np.int64, copy=False)


def drive_differential(
    position: np.ndarray, heading: np.ndarray, wheel_speeds: np.ndarray, command: np.ndarray,
    velocity: np.ndarray, drive: DifferentialDrive, dt_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One tick of N P3DX bodies asked to move their controlled points at ``velocity``.

    Args: position (N, 2) controlled points [m]; heading (N,) [rad]; wheel_speeds (N, 2)
    true wheel speeds [rad/s]; command (N, 2) last (v [m/s], omega [rad/s]) commanded;
    velocity (N, 2) desired point velocities [m/s]; dt_s the tick [s].
    Returns (position, heading, wheel_speeds, command, commanded wheel speeds (N, 2) [rad/s])
    after the tick. The command pipeline is ``agent.hal.base.HAL.command_velocity``'s.
    """
    k = kinematics
    v, omega = k.single_integrator_to_unicycle(velocity[:, 0], velocity[:, 1], heading, drive.lookahead_m)
    v, omega = k.limit_unicycle(v, omega, max_speed_mps=drive.max_speed_mps,
                                max_turn_rate_radps=drive.max_turn_rate_radps,
                                max_wheel_speed_radps=drive.max_wheel_speed_radps,
                                wheel_radius_m=drive.wheel_radius_m, track_m=drive.track_m)
    v, omega = k.limit_acceleration(command[:, 0], command[:, 1], v, omega,
                                    max_linear_accel_mps2=drive.max_linear_accel_mps2,
                                    max_angular_accel_radps2=drive.max_angular_accel_radps2, dt_s=dt_s)
    left, right = k.unicycle_to_wheel_speeds(v, omega, drive.wheel_radius_m, drive.track_m)
    left, right = k.limit_wheel_speeds(left, right, drive.max_wheel_speed_radps)
    targets = np.stack([left, right], axis=1)
    # The body: wheels ramp to their targets; exact wheel angles at substep boundaries.
    substeps = max(1, int(np.ceil(dt_s / drive.substep_s - 1e-9)))
    times = np.linspace(0.0, dt_s, substeps + 1)
    angles = k.ramped_rotation_rad(wheel_speeds[:, :, None], targets[:, :, None], drive.max_wheel_accel_radps2,
                                   times[None, None, :])  # (N, 2, K + 1) [rad]
    rim = np.diff(angles, axis=2) * drive.wheel_radius_m  # (N, 2, K) [m]
    distances, turns = k.wheel_travel_to_arc(rim[:, 0], rim[:, 1], drive.track_m)
    lookahead = drive.lookahead_m
    axle_x = position[:, 0] - lookahead * np.cos(heading)
    axle_y = position[:, 1] - lookahead * np.sin(heading)
    axle_x, axle_y, new_heading = k.integrate_arcs(axle_x, axle_y, heading, distances, turns)
    new_heading = np.asarray(k.wrap_angle(new_heading), dtype=float)
    new_position = np.stack([axle_x + lookahead * np.cos(new_heading), axle_y + lookahead * np.sin(new_heading)],
                            axis=1)
    new_wheel_speeds = np.asarray(k.slew_toward(wheel_speeds, targets, drive.max_wheel_accel_radps2, dt_s),
                                  dtype=float)
    return new_position, new_heading, new_wheel_speeds, np.stack([v, omega], axis=1), targets


def transition(state: WorldState, config: WorldConfig, rng: np.random.Generator) -> tuple[WorldState, StepInfo]:
    """One tick of the whole swarm (pure apart from drawing from ``rng``)."""
    dt = config.settings.tick_s
    state = deliver_states(with_velocities(state), config.packet_loss, rng)
    if state.edge_starts is None or state.edge_starts[0] is not state.edge_owner:
        state = replaced(state, edge_starts=edge_starts(state))  # then kept through the merges
    velocity = decide(local_views(state, config), config.settings)
    wheel_commands = None
    speed = norm_rows(velocity)
    if config.drive is None:
        position = state.position + velocity * dt
        heading = np.where(speed > 1e-9, np.arctan2(velocity[:, 1], velocity[:, 0]), state.heading)
        changes = dict(position=position, heading=heading)
    else:
        n = state.position.shape[0]
        wheels = state.wheel_speeds if state.wheel_speeds.shape[0] == n else np.zeros((n, 2))
        command = state.command if state.command.shape[0] == n else np.zeros((n, 2))
        position, heading, wheels, command, wheel_commands = drive_differential(
            state.position, state.heading, wheels, command, velocity, config.drive, dt)
        changes = dict(position=position, heading=heading, wheel_speeds=wheels, command=command)
    settings = config.settings
    reach = braking_travel(speed, settings.max_accel, settings.tick_s) if settings.guard else None
    update = update_links(state.links, position, settings.comm_range, settings.hysteresis, reach, state.pair_table)
    links, broken = update.links, update.broken
    changes.update(velocity=velocity, tick=state.tick + 1, time_s=(state.tick + 1) * dt, pair_table=update.table)
    edges = None if links is state.links else _merged_edge_fields(state, links, broken, update.added, position, velocity)
    if edges is not None:
        changes.update(edges)
    moved = replaced(state, **changes)  # one new state: a dataclass replace costs ~20 us
    if links is not state.links and edges is None:
        moved = _rekey_edges(moved, links)
    if config.settings.robot_radius > 0:
        moved = _rekey_bodies(moved, config.settings.comm_range)
    return moved, StepInfo(velocity=velocity, links_before=state.links, broken=broken, wheel_speeds=wheel_commands)


def spread(position: np.ndarray) -> float:
    """Largest distance of a robot to the swarm's centroid [m]."""
    return float(np.max(np.linalg.norm(position - position.mean(axis=0), axis=1)))


class World:
    """Stateful shell around ``transition``: seeded, resettable, steppable."""

    def __init__(self, config: WorldConfig, positions: np.ndarray, headings: np.ndarray, seed: int = 0) -> None:
        if config.model not in ("single-integrator", "p3dx"):
            raise ValueError(f"robot model {config.model!r} is not supported by the simulator")
        if config.model == "p3dx" and config.drive is None:
            config = replace(config, drive=DifferentialDrive.from_params())
        if config.model == "single-integrator" and config.drive is not None:
            raise ValueError("a drive is for model 'p3dx' only")
        self.config = config
        self._initial_positions = np.asarray(positions, dtype=float)
        self._initial_headings = np.asarray(headings, dtype=float)
        self.seed = seed
        self.reset(seed)

    def reset(self, seed: int | None = None) -> WorldState:
        self.rng = np.random.default_rng(self.seed if seed is None else seed)
        self.state = initial_state(
            self._initial_positions,
            self._initial_headings,
            self.config.settings.comm_range,
            bodies=self.config.settings.robot_radius > 0,
        )
        return self.state

    def step(self) -> StepInfo:
        self.state, info = transition(self.state, self.config, self.rng)
        return info

    def run(
        self,
        steps: int,
        on_step: Callable[[WorldState, StepInfo], bool] | None = None,
    ) -> WorldState:
        """Step up to ``steps`` times; ``on_step`` returning True stops early."""
        for _ in range(steps):
            info = self.step()
            if on_step is not None and on_step(self.state, info):
                break
        return self.state


def world_from_scenario(scenario) -> World:  # noqa: ANN001 - agent.scenario.Scenario
    """A World for a validated ``agent.scenario.Scenario``."""
    centers, radii = scenario.obstacle_arrays()
    config = WorldConfig(
        settings=scenario.controller_settings(),
        obstacle_centers=centers,
        obstacle_radii=radii,
        sensing_range=scenario.swarm.obstacle_sensing_range,
        packet_loss=scenario.sim.packet_loss,
        model=scenario.sim.model,
    )
    return World(config, scenario.positions(), scenario.headings(), seed=scenario.sim.seed)
