"""The guard with an acceleration limit (agent/guard.py, agent/control.py): the braking model,
the closed-form segment search, and property tests that a robot can always stop inside its
safe set, including when states go missing.

Three property levels, as in tests/test_guard.py:
- the motion model: beta bounds the discrete stopping travel and braking nests reach disks;
- one tick, adversarial: every robot's state (position and command of its step in progress)
  satisfies the invariants (Psi = d + beta_i + beta_j < r for links, clearance of the reach
  disk for obstacles, Gamma = d - beta_i - beta_j > 2R for bodies); its knowledge of every
  other robot is an arbitrary state consistent with a random age (position within V a h,
  speed within a a h); desired commands are arbitrary. After one guarded tick every command
  is within a h of the last and below V, every invariant still holds, and braking from there
  to a stop (no states at all) keeps every link, clearance and gap;
- many ticks of the simulator with packet loss, then with every state lost, then braking to
  rest.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from agent import guard
from agent.brain import ControllerSettings
from agent.control import brake, braking_travel, stopping_speed
from agent.laws import law_names
from agent.views import LocalViews
from sim.world import World, WorldConfig


def _speed(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.atleast_2d(v), axis=1)


def _discrete_stop(speed: float, accel: float, tick: float) -> float:
    """h sum_{m>=1} max(0, s - m a h): the travel after this tick's step, braking hard."""
    m = np.arange(1, int(speed / (accel * tick)) + 2)
    return float(tick * np.sum(np.maximum(speed - m * accel * tick, 0.0)))


# ---------------------------------------------------------------- the motion model

@settings(max_examples=2000, deadline=None)
@given(speed=st.floats(0.0, 5.0), accel=st.floats(0.05, 20.0), tick=st.floats(0.01, 1.0))
def test_beta_bounds_the_discrete_stopping_travel_tightly(speed, accel, tick):
    beta = float(braking_travel(np.array([speed]), accel, tick)[0])
    travel = _discrete_stop(speed, accel, tick)
    assert travel <= beta + 1e-12
    assert beta - travel <= accel * tick * tick / 8 + 1e-12


@settings(max_examples=2000, deadline=None)
@given(vx=st.floats(-5, 5), vy=st.floats(-5, 5), accel=st.floats(0.05, 20.0), tick=st.floats(0.01, 1.0))
def test_braking_nests_the_reach_disk(vx, vy, accel, tick):
    """beta(|brake(v)|) <= beta(|v|) - h |brake(v)|: the brake's reach disk lies inside the one
    it had, and the brake changes the command by at most a h."""
    v = np.array([[vx, vy]])
    b = brake(v, accel, tick)
    assert _speed(b - v)[0] <= accel * tick * (1 + 1e-12) + 1e-15
    before = braking_travel(_speed(v), accel, tick)[0]
    after = braking_travel(_speed(b), accel, tick)[0]
    assert after <= before - tick * _speed(b)[0] + 1e-12
    if _speed(v)[0] > 0 and _speed(b)[0] > 0:
        np.testing.assert_allclose(b[0] / _speed(b)[0], v[0] / _speed(v)[0], atol=1e-12)  # direction kept


@settings(max_examples=1000, deadline=None)
@given(distance=st.floats(0.0, 10.0), accel=st.floats(0.05, 20.0), tick=st.floats(0.01, 1.0))
def test_stopping_speed_is_the_largest_speed_that_stops_in_time(distance, accel, tick):
    s = float(stopping_speed(np.array([distance]), accel, tick)[0])
    assert s * tick + braking_travel(np.array([s]), accel, tick)[0] <= distance * (1 + 1e-9) + 1e-12
    faster = s * (1 + 1e-6) + 1e-9
    assert faster * tick + braking_travel(np.array([faster]), accel, tick)[0] > distance


def test_without_an_acceleration_limit_the_model_is_the_old_guard():
    v = np.array([[0.7, -0.2]])
    assert np.all(brake(v, math.inf, 0.1) == 0.0)
    assert braking_travel(np.array([3.0]), math.inf, 0.1)[0] == 0.0
    assert stopping_speed(np.array([0.5]), math.inf, 0.1)[0] == pytest.approx(5.0)


# ---------------------------------------------------------------- closed forms


def test_shared_reach_disk_splits_the_slack_of_the_range():
    # d = 3, beta_i = beta(1) = 0.2025 at a = 2, h = 0.1; j at rest: rho_i = (r - 2m + beta_i)/2.
    views = LocalViews(position=np.zeros((1, 2)), link_owner=np.array([0]), link_position=np.array([[3.0, 0.0]]),
                       link_age_ticks=np.array([0]), velocity=np.array([[1.0, 0.0]]),
                       link_velocity=np.array([[0.0, 0.0]]))
    sets = guard.link_disks(views, 4.0, 0.01, 1.0, 0.1, max_accel=2.0)
    beta = 0.9 ** 2 / 4
    np.testing.assert_allclose(sets.radius, [(4.0 - 0.02 + beta) / 2])
    np.testing.assert_allclose(sets.reach, [1.0])
    # Unknown neighbour velocity: assumed at the speed cap (beta_j = beta(V)).
    unknown = LocalViews(position=np.zeros((1, 2)), link_owner=np.array([0]), link_position=np.array([[3.0, 0.0]]),
                         velocity=np.array([[1.0, 0.0]]))
    np.testing.assert_allclose(guard.link_disks(unknown, 4.0, 0.01, 1.0, 0.1, max_accel=2.0).radius,
                               [max(1.5 + beta, (4.0 - 0.02) / 2)])


def test_a_robot_at_full_speed_toward_a_wall_brakes_in_time():
    """A point robot at 1 m/s heading straight for an obstacle: it comes close but never
    closer than the margin, changing its command by at most a h per tick, and ends sliding
    past it, no longer approaching its centre."""
    s = ControllerSettings(law="fast", guard=True, max_speed=1.0, tick_s=0.1, margin=0.01, max_accel=2.0)
    q, v = np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]])
    centre, radius = np.array([[1.0, 0.0]]), np.array([0.3])
    # Reach disk invariant at the start: 1 - 0.3 - beta(1) = 0.4975 >= margin.
    for _ in range(30):
        views = LocalViews(position=q, obstacle_owner=np.array([0]), obstacle_center=centre,
                           obstacle_radius=radius, velocity=v)
        u = guard.limit_velocity(views, np.array([[1.0, 0.0]]), s)
        assert _speed(u - v)[0] <= 0.2 + 1e-9
        q, v = q + 0.1 * u, u
        assert np.linalg.norm(q - centre) - radius[0] >= 0.01 - 1e-9
    surface = np.linalg.norm(q - centre) - radius[0]
    assert surface < 0.1
    assert float(v[0] @ (centre[0] - q[0])) <= 1e-9


def test_segment_search_starts_from_the_brake():
    """A robot moving at 1 m/s toward a plane 0.05 m ahead cannot stop before it without the
    brake's own reach; the search from the brake finds the brake itself feasible."""
    sets = guard.Constraints(
        disk_owner=np.zeros(0, dtype=np.intp), disk_center=np.zeros((0, 2)), disk_radius=np.zeros(0),
        plane_owner=np.array([0]), plane_normal=np.array([[1.0, 0.0]]), plane_offset=np.array([0.3]),
        plane_reach=np.array([1.0]), hold=np.zeros(1, bool))
    v = np.array([[1.0, 0.0]])
    b = brake(v, 2.0, 0.1)
    feasible, s = guard.segment_fraction(np.zeros((1, 2)), b, v, sets, 0.1, 2.0)
    # Keeping 1 m/s: x = 0.1, beta(1) = 0.2025 -> 0.3025 > 0.3; the brake: 0.08 + 0.1225.
    assert feasible[0] and 0.0 <= s[0] < 1.0
    u = b + s[0] * (v - b)
    assert guard.inside(np.zeros((1, 2)), u, sets, 0.1, 2.0)[0]


# ---------------------------------------------------------------- one tick, adversarial

def _invariants(q, v, links, bodies, obstacles, s):
    beta = braking_travel(_speed(v), s.max_accel, s.tick_s)
    psi = {(i, j): np.linalg.norm(q[i] - q[j]) + beta[i] + beta[j] for i, j in links}
    gamma = {(i, j): np.linalg.norm(q[i] - q[j]) - beta[i] - beta[j] for i, j in bodies}
    clear = [np.linalg.norm(q - c, axis=1) - rho - s.robot_radius - beta for c, rho in obstacles]
    return beta, psi, gamma, clear


def _holds(q, v, links, bodies, obstacles, s) -> bool:
    _, psi, gamma, clear = _invariants(q, v, links, bodies, obstacles, s)
    return (all(p < s.comm_range for p in psi.values())
            and all(g >= 2 * (s.robot_radius + s.margin) for g in gamma.values())
            and all(np.all(c >= s.margin) for c in clear))


@st.composite
def braking_tick(draw):
    n = draw(st.integers(2, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    r = draw(st.floats(1.0, 5.0))
    v_max = draw(st.floats(0.1, 2.0))
    h = draw(st.floats(0.05, 0.5))
    accel = draw(st.floats(0.2, 8.0))
    margin = draw(st.sampled_from([0.0, 0.001, 0.01, 0.05]))
    radius = draw(st.sampled_from([0.0, 0.0, 0.1, 0.25]))
    max_age = draw(st.integers(0, 6))
    positions = [np.zeros(2)]
    for _ in range(n - 1):
        for _attempt in range(50):
            base = positions[rng.integers(len(positions))]
            length = rng.uniform(2 * radius + 2 * margin + 1e-3, r * 0.9999)
            candidate = base + length * np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)])
            if all(np.linalg.norm(candidate - p) > 2 * radius + 2 * margin for p in positions):
                positions.append(candidate)
                break
        else:
            positions.append(positions[-1] + np.array([r * 3, 0.0]))
    q = np.array(positions)
    dist = np.linalg.norm(q[:, None] - q[None, :], axis=2)
    links = [(i, j) for i in range(n) for j in range(n) if i != j and dist[i, j] < r]
    bodies = links if radius > 0 else []
    obstacles = []
    for _ in range(draw(st.integers(0, 3))):
        center, rho = rng.uniform(-r, r, size=2), rng.uniform(0.1, 1.0)
        if np.all(np.linalg.norm(q - center, axis=1) > rho + radius + margin):
            obstacles.append((center, rho))
    s = ControllerSettings(law="fast", guard=True, comm_range=r, max_speed=v_max, tick_s=h, margin=margin,
                           robot_radius=radius, max_accel=accel)
    # Commands of the steps in progress: random, scaled down until every invariant holds.
    v = rng.normal(size=(n, 2))
    v *= (v_max * rng.uniform(0, 1, size=n) / np.maximum(_speed(v), 1e-12))[:, None]
    for _ in range(60):
        if _holds(q, v, links, bodies, obstacles, s):
            break
        v *= 0.8
    else:
        v[:] = 0.0

    def known(pairs):
        """The state j published a ticks ago, from a random past that ends in j's true state:
        going back from its command v_j, each earlier command differs by at most a h and is
        at most V (an accel-limited history, as the guard's commands, its brake and a start
        from rest are)."""
        age = rng.integers(0, max_age + 1, size=len(pairs))
        position, velocity = [], []
        for (_, j), a in zip(pairs, age):
            u, p = v[j].copy(), q[j].copy()
            for _ in range(a):  # undo one tick: p(k-1) = p(k) - h u(k-1); then the command before
                p = p - h * u
                change = rng.normal(size=2)
                u = u + change / max(np.linalg.norm(change), 1e-12) * accel * h * rng.uniform(0, 1)
                u = u * min(1.0, v_max / max(np.linalg.norm(u), 1e-12))
            position.append(p)
            velocity.append(u)
        return np.array(position).reshape(-1, 2), np.array(velocity).reshape(-1, 2), age

    link_known, link_vel, link_age = known(links)
    body_known, body_vel, body_age = known(bodies)
    m = len(obstacles)
    confirmed = rng.random(len(links)) < 0.8
    views = LocalViews(
        position=q, velocity=v,
        link_owner=np.array([i for i, _ in links], dtype=np.intp), link_position=link_known,
        link_velocity=link_vel, link_age_ticks=link_age, link_confirmed=confirmed,
        obstacle_owner=np.repeat(np.arange(n), m).astype(np.intp),
        obstacle_center=np.tile(np.array([c for c, _ in obstacles]).reshape(-1, 2), (n, 1)),
        obstacle_radius=np.tile(np.array([o for _, o in obstacles]), n),
        body_owner=np.array([i for i, _ in bodies], dtype=np.intp), body_position=body_known,
        body_velocity=body_vel, body_age_ticks=body_age,
    )
    desired = rng.normal(size=(n, 2)) * draw(st.sampled_from([0.1, 1.0, 10.0, 1000.0]))
    both_confirmed = {(i, j) for e, (i, j) in enumerate(links) if confirmed[e]}
    both_confirmed = {(i, j) for i, j in both_confirmed if (j, i) in both_confirmed}
    return views, desired, s, links, bodies, obstacles, both_confirmed


def _brake_to_rest(q, v, s, check):
    """Every robot brakes as hard as allowed until all are at rest; ``check(q)`` each tick."""
    for _ in range(int(math.ceil(s.max_speed / (s.max_accel * s.tick_s))) + 2):
        v = brake(v, s.max_accel, s.tick_s)
        q = q + s.tick_s * v
        check(q)
    assert np.all(v == 0.0)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(braking_tick())
def test_one_braking_tick_keeps_every_invariant_and_the_robots_can_stop(case):
    views, desired, s, links, bodies, obstacles, both_confirmed = case
    q, v = views.position, views.velocity
    _, psi, gamma, clear = _invariants(q, v, links, bodies, obstacles, s)
    u = guard.limit_velocity(views, desired, s)
    assert np.all(_speed(u) <= s.max_speed * (1 + 1e-12))
    assert np.all(_speed(u - v) <= s.max_accel * s.tick_s * (1 + 1e-9) + 1e-12)
    x = q + s.tick_s * u
    _, psi_after, gamma_after, clear_after = _invariants(x, u, links, bodies, obstacles, s)
    for link in links:
        assert np.linalg.norm(x[link[0]] - x[link[1]]) < s.comm_range
        if link in both_confirmed:
            assert psi_after[link] <= max(psi[link], s.comm_range - 2 * s.margin) + 1e-9
            assert psi_after[link] < s.comm_range
    for pair in bodies:
        assert gamma_after[pair] >= min(gamma[pair], 2 * (s.robot_radius + s.margin)) - 1e-9
        assert gamma_after[pair] > 2 * s.robot_radius
    for before, after in zip(clear, clear_after):
        assert np.all(after >= np.minimum(before, s.margin) - 1e-9)

    def check(p):
        for i, j in both_confirmed:
            assert np.linalg.norm(p[i] - p[j]) < s.comm_range
        for i, j in bodies:
            assert np.linalg.norm(p[i] - p[j]) > 2 * s.robot_radius
        for c, rho in obstacles:
            assert np.all(np.linalg.norm(p - c, axis=1) - rho - s.robot_radius >= s.margin - 1e-9)

    _brake_to_rest(x, u, s, check)


# ---------------------------------------------------------------- many ticks, simulator

@st.composite
def braking_scene(draw):
    n = draw(st.integers(2, 8))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    r = draw(st.floats(2.0, 5.0))
    radius = draw(st.sampled_from([0.0, 0.25]))
    margin = draw(st.sampled_from([0.0, 0.01, 0.05]))
    positions = [np.zeros(2)]
    while len(positions) < n:
        base = positions[rng.integers(len(positions))]
        angle = rng.uniform(0, 2 * math.pi)
        candidate = base + rng.uniform(0.6, 0.999) * r * np.array([math.cos(angle), math.sin(angle)])
        if all(np.linalg.norm(candidate - p) > 2 * radius + 0.05 for p in positions):
            positions.append(candidate)
    q = np.array(positions)
    centers, radii = [], []
    for _ in range(draw(st.integers(0, 3))):
        center = q.mean(axis=0) + rng.normal(size=2) * r / 2
        rho = rng.uniform(0.2, 1.0)
        if np.all(np.linalg.norm(q - center, axis=1) > rho + radius + margin + 0.01):
            centers.append(center)
            radii.append(rho)
    s = ControllerSettings(
        law=draw(st.sampled_from(law_names())), k=3.0, gain=draw(st.sampled_from([0.5, 2.0, 20.0])), guard=True,
        comm_range=r, hysteresis=0.05, robot_radius=radius, max_speed=draw(st.floats(0.2, 2.0)),
        tick_s=draw(st.sampled_from([0.05, 0.1, 0.2, 0.3, 0.5])), margin=margin,
        max_accel=draw(st.sampled_from([0.3, 1.0, 2.0, 5.0])),
    )
    config = WorldConfig(settings=s, obstacle_centers=np.array(centers).reshape(-1, 2), obstacle_radii=np.array(radii),
                         sensing_range=math.inf, packet_loss=draw(st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.8])))
    return World(config, q, np.zeros(n), seed=seed)


def _check_world(world, info=None):
    s = world.config.settings
    position = world.state.position
    links = world.state.links if info is None else info.links_before
    if info is not None:
        assert info.broken.shape[0] == 0
    if links.size:
        assert np.all(np.linalg.norm(position[links[:, 0]] - position[links[:, 1]], axis=1) < s.comm_range)
    if world.config.obstacle_radii.size:
        d = np.linalg.norm(position[:, None] - world.config.obstacle_centers[None], axis=2)
        assert np.all(d - world.config.obstacle_radii[None] - s.robot_radius > 0)
    if s.robot_radius > 0:
        d = np.linalg.norm(position[:, None] - position[None], axis=2)
        np.fill_diagonal(d, np.inf)
        assert d.min() > 2 * s.robot_radius


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(braking_scene())
def test_guarded_simulation_with_braking_keeps_links_clearances_and_gaps_even_when_every_state_is_lost(world):
    """Loss as drawn for 25 ticks, then every state lost for 15 ticks (the robots act on ever
    older knowledge), then every robot brakes to rest: no link breaks, no obstacle is hit, no
    two bodies touch, and no command changes by more than a h."""
    s = world.config.settings
    from dataclasses import replace

    previous = np.zeros_like(world.state.position)
    for tick in range(40):
        if tick == 25:
            world.config = replace(world.config, packet_loss=1.0)
        info = world.step()
        _check_world(world, info)
        assert np.all(_speed(info.velocity - previous) <= s.max_accel * s.tick_s * (1 + 1e-9) + 1e-12)
        assert np.all(_speed(info.velocity) <= s.max_speed * (1 + 1e-12))
        previous = info.velocity

    links = world.state.links
    bodies_min = 2 * s.robot_radius
    obstacles = list(zip(world.config.obstacle_centers, world.config.obstacle_radii))

    def check(p):
        if links.size:
            assert np.all(np.linalg.norm(p[links[:, 0]] - p[links[:, 1]], axis=1) < s.comm_range)
        for c, rho in obstacles:
            assert np.all(np.linalg.norm(p - c, axis=1) - rho - s.robot_radius > 0)
        if s.robot_radius > 0:
            d = np.linalg.norm(p[:, None] - p[None], axis=2)
            np.fill_diagonal(d, np.inf)
            assert d.min() > bodies_min

    _brake_to_rest(world.state.position, world.state.velocity, s, check)


def test_a_link_is_created_only_with_room_for_both_robots_to_brake():
    """agent.links: with braking travel, a new link needs d + beta_i + beta_j < r - omega (so
    the guard's Psi < r holds from its first tick); an existing one is kept while d < r."""
    from agent.links import next_link_set, update_pairs

    positions = np.array([[0.0, 0.0], [3.9, 0.0]])
    none = np.zeros((0, 2), dtype=np.intp)
    links, _ = update_pairs(none, positions, 4.0, 0.05)
    assert links.tolist() == [[0, 1]]  # 3.9 < 3.95
    links, _ = update_pairs(none, positions, 4.0, 0.05, reach=np.array([0.03, 0.03]))
    assert links.size == 0  # 3.96 >= 3.95
    kept, broken = update_pairs(np.array([[0, 1]]), positions, 4.0, 0.05, reach=np.array([0.5, 0.5]))
    assert kept.tolist() == [[0, 1]] and broken.size == 0
    new, _ = next_link_set(np.zeros(2), frozenset(), {"b": np.array([3.9, 0.0])}, 4.0, 0.05,
                           reach=0.03, neighbour_reach={"b": 0.03})
    assert new == frozenset()
    kept_links, _ = next_link_set(np.zeros(2), frozenset({"b"}), {"b": np.array([3.9, 0.0])}, 4.0, 0.05,
                                  reach=0.5, neighbour_reach={"b": 0.5})
    assert kept_links == frozenset({"b"})



# ---------------------------------------------------------------- links that cannot bind


def _random_link_views(rng: np.random.Generator, robot_count: int, max_speed: float, accel: float,
                       tick: float) -> LocalViews:
    """A random swarm's views: links to the robots within 4 m, states up to 3 ticks old
    (position and command consistent with that age), some links not yet confirmed, commands
    of the steps in progress up to V, an obstacle or two."""
    position = rng.uniform(0, 3.0 * math.sqrt(robot_count), size=(robot_count, 2))
    velocity = rng.uniform(-1, 1, size=(robot_count, 2)) * max_speed / math.sqrt(2)
    first, second = np.triu_indices(robot_count, k=1)
    close = np.linalg.norm(position[first] - position[second], axis=1) < 3.9
    owner = np.concatenate([first[close], second[close]])
    other = np.concatenate([second[close], first[close]])
    order = np.argsort(owner * robot_count + other, kind="stable")
    owner, other = owner[order], other[order]
    age = rng.integers(0, 4, owner.shape[0]) * (rng.random(owner.shape[0]) < 0.3)
    known = position[other] - velocity[other] * (age * tick)[:, None] * rng.random(owner.shape[0])[:, None]
    known_velocity = velocity[other] + rng.uniform(-1, 1, (owner.shape[0], 2)) * (accel * tick * age)[:, None] / 2
    centers = rng.uniform(0, 3.0 * math.sqrt(robot_count), size=(2, 2))
    sighted = np.nonzero(np.linalg.norm(position[:, None] - centers[None], axis=2) > 1.0)
    return LocalViews(position=position, link_owner=owner.astype(np.intp), link_position=known,
                      link_age_ticks=age.astype(np.int64), link_confirmed=rng.random(owner.shape[0]) < 0.95,
                      obstacle_owner=sighted[0].astype(np.intp), obstacle_center=centers[sighted[1]],
                      obstacle_radius=np.full(sighted[0].shape[0], 0.3), velocity=velocity,
                      link_velocity=known_velocity)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), robot_count=st.integers(2, 80), accel=st.floats(0.3, 5.0))
def test_links_that_cannot_bind_hold_for_every_command_within_the_acceleration_disk(seed, robot_count, accel):
    """guard.slack_links: for a link it calls slack, the reach disk of every command within
    a h of the step in progress (and so of every command the planner searches or checks) lies
    inside the link's constraint (link_disks), by far more than the planner's tolerance."""
    rng = np.random.default_rng(seed)
    s = ControllerSettings(law="fast", guard=True, max_speed=1.0, tick_s=0.1, margin=0.01, max_accel=accel)
    views = _random_link_views(rng, robot_count, s.max_speed, accel, s.tick_s)
    slack = guard.slack_links(views, s)
    links = guard.link_disks(views, s.comm_range, s.margin, s.max_speed, s.tick_s, accel)
    rows = np.nonzero(slack)[0]
    if rows.size == 0:
        return
    assert np.all(links.reach[rows] == 1.0) and not np.any(links.hold[rows] | links.ray[rows])
    owner = views.link_owner[rows]
    angle = rng.uniform(0, 2 * np.pi, (16, rows.size))
    for scale in (1.0, rng.random((16, rows.size))):
        change = accel * s.tick_s * np.asarray(scale)[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=2)
        command = views.velocity[owner][None] + change  # (16, rows, 2): the rim (and inside) of the disk
        point = views.position[owner][None] + s.tick_s * command
        value = np.linalg.norm(point - links.center[rows][None], axis=2) \
            + braking_travel(np.linalg.norm(command, axis=2), accel, s.tick_s)
        assert np.all(value <= links.radius[rows][None] - 1e-7)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), robot_count=st.integers(2, 60), accel=st.floats(0.3, 5.0),
       body_radius=st.sampled_from([0.0, 0.25]))
def test_planning_without_the_links_that_cannot_bind_gives_the_same_commands(seed, robot_count, accel, body_radius):
    """guard.limit_velocity leaves out the links that cannot bind when there are many: bit for
    bit the commands of planning with every constraint."""
    rng = np.random.default_rng(seed)
    s = ControllerSettings(law="fast", guard=True, max_speed=1.0, tick_s=0.1, margin=0.01, max_accel=accel,
                           robot_radius=body_radius)
    views = _random_link_views(rng, robot_count, s.max_speed, accel, s.tick_s)
    if body_radius:
        views = LocalViews(**{**views.__dict__, "body_owner": views.link_owner, "body_position": views.link_position,
                              "body_age_ticks": views.link_age_ticks, "body_velocity": views.link_velocity})
    desired = rng.uniform(-1.5, 1.5, size=(robot_count, 2))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(guard, "SLACK_SPLIT_LINKS", 10**9)
        every = guard.limit_velocity(views, desired, s)
        patch.setattr(guard, "SLACK_SPLIT_LINKS", 0)
        split = guard.limit_velocity(views, desired, s)
    assert every.tobytes() == split.tobytes()


def _slack_links_plain(views: LocalViews, s: ControllerSettings) -> tuple[np.ndarray, np.ndarray, float]:
    """guard.slack_links as it was (every link's bound d/2 + spread (+ the stale terms) against
    the limit): (slack (E,), bound (E,), limit)."""
    v, h, m, a = s.max_speed, s.tick_s, s.margin, s.max_accel
    owner = views.link_owner
    own_speed = np.linalg.norm(views.own_velocity(), axis=1)
    fastest = own_speed + a * h
    spread = (h * fastest + braking_travel(fastest, a, h) - 0.5 * braking_travel(own_speed, a, h))[owner]
    bound = 0.5 * np.linalg.norm(views.link_position - views.position[owner], axis=1) + spread
    stale = np.flatnonzero(views.ages() > 0)
    travel = views.ages()[stale] * h
    bound[stale] += 0.25 * travel * np.linalg.norm(views.link_velocity[stale], axis=1) + 0.5 * v * travel
    limit = 0.5 * (s.comm_range - 2.0 * m - float(braking_travel(np.array([v]), a, h)[0])) - guard.SLACK_M
    return (bound <= limit) & views.confirmed(), bound, limit


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), robot_count=st.integers(2, 80), accel=st.floats(0.3, 5.0),
       stretch=st.sampled_from([1.0, 1.6, 2.2]))
def test_slack_links_squared_test_is_the_bound_up_to_its_reserve(seed, robot_count, accel, stretch):
    """guard.slack_links compares a fresh link's squared length with its owner's room: every
    link it calls slack the plain bound calls slack, and it calls binding only links whose
    bound is within SLACK_RESERVE_M (and round-off) of the limit; stale links get the plain
    bound itself (random scenes, links stretched toward r)."""
    rng = np.random.default_rng(seed)
    s = ControllerSettings(law="fast", guard=True, max_speed=1.0, tick_s=0.1, margin=0.01, max_accel=accel)
    # some links moved to about the length at which they stop being slack (within 1 mm, 1 um, 1e-13 m)
    views = _links_near_their_slack_edge(rng, robot_count, s, stretch, [1e-3, 1e-6, 1e-13])
    got = guard.slack_links(views, s)
    expected, bound, limit = _slack_links_plain(views, s)
    assert got.dtype == bool and got.shape == expected.shape
    assert not np.any(got & ~expected)
    differ = np.flatnonzero(got != expected)
    assert np.all(views.ages()[differ] == 0) and np.all(bound[differ] > limit - 2 * guard.SLACK_RESERVE_M - 1e-14)


def _links_near_their_slack_edge(rng: np.random.Generator, robot_count: int, s: ControllerSettings, stretch: float,
                                 jitters_m: list[float]) -> LocalViews:
    """Random link views stretched by ``stretch``, about 30 % of their links moved to the length
    at which they stop being slack by the plain bound, give or take one of ``jitters_m`` [m]."""
    views = _random_link_views(rng, robot_count, s.max_speed, s.max_accel, s.tick_s)
    views = LocalViews(**{**views.__dict__, "position": views.position * stretch,
                          "link_position": views.link_position * stretch})
    _, bound, limit = _slack_links_plain(views, s)
    length = np.linalg.norm(views.link_position - views.position[views.link_owner], axis=1)
    edge = np.flatnonzero(rng.random(length.shape[0]) < 0.3)
    target = np.maximum(length[edge] + 2.0 * (limit - bound[edge]), 0.0) \
        + rng.choice(jitters_m, size=edge.size) * rng.uniform(-1.0, 1.0, size=edge.size)
    direction = rng.normal(size=(edge.size, 2))
    direction /= np.maximum(np.linalg.norm(direction, axis=1), 1e-300)[:, None]
    known = views.link_position.copy()
    known[edge] = views.position[views.link_owner[edge]] + np.maximum(target, 0.0)[:, None] * direction
    return LocalViews(**{**views.__dict__, "link_position": known})


def _slack_links_as_was(views: LocalViews, s: ControllerSettings) -> np.ndarray:
    """guard.slack_links before the guard pass (issue 14): the offsets as a fresh array, their
    squared norms by squared_norm_rows, the stale links' lengths by norm_rows of the offsets."""
    from agent.views import norm_rows, squared_norm_rows, take_rows

    owner = views.link_owner
    v, h, m, a = s.max_speed, s.tick_s, s.margin, s.max_accel
    own_speed = norm_rows(views.own_velocity())
    fastest = own_speed + a * h
    spread = h * fastest + braking_travel(fastest, a, h) - 0.5 * braking_travel(own_speed, a, h)
    worst_reach = float(braking_travel(np.array([v]), a, h)[0])
    limit = 0.5 * (s.comm_range - 2.0 * m - worst_reach) - guard.SLACK_M
    room = 2.0 * (limit - spread) - guard.SLACK_RESERVE_M
    room_sq = np.where(room > 0, room * room, -1.0)
    offset = views.link_position - take_rows(views.position, owner)
    slack = squared_norm_rows(offset) <= take_rows(room_sq, owner)
    age = views.ages()
    stale = (age > 0).nonzero()[0]
    if stale.size:
        travel = take_rows(age, stale) * h
        moved = 0.0 if views.link_velocity is None else 0.25 * travel * norm_rows(take_rows(views.link_velocity, stale))
        bound = 0.5 * norm_rows(take_rows(offset, stale)) + take_rows(spread, take_rows(owner, stale)) \
            + (moved + 0.5 * v * travel)
        slack[stale] = bound <= limit
    slack &= views.confirmed()
    return slack


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), robot_count=st.integers(2, 80), accel=st.floats(0.3, 5.0),
       stretch=st.sampled_from([1.0, 1.6, 2.2]))
def test_slack_links_in_place_is_the_version_before_bit_for_bit(seed, robot_count, accel, stretch):
    """guard.slack_links (offsets squared in place, the stale links' lengths the roots of the
    same sums of squares) calls the very links slack that the version before did, links at the
    edge of their room included."""
    rng = np.random.default_rng(seed)
    s = ControllerSettings(law="fast", guard=True, max_speed=1.0, tick_s=0.1, margin=0.01, max_accel=accel)
    views = _links_near_their_slack_edge(rng, robot_count, s, stretch, [1e-6, 1e-13, 0.0])
    got = guard.slack_links(views, s)
    expected = _slack_links_as_was(views, s)
    assert got.dtype == expected.dtype and got.tobytes() == expected.tobytes()


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), robot_count=st.integers(2, 60), accel=st.floats(0.3, 5.0),
       body_radius=st.sampled_from([0.0, 0.25]), stretch=st.sampled_from([1.0, 1.6]), grouped=st.booleans(),
       wrong_slack=st.booleans())
def test_liveness_sets_from_the_binding_sets_are_the_robots_own_constraints(seed, robot_count, accel, body_radius,
                                                                            stretch, grouped, wrong_slack):
    """guard._with_slack_links (the robots' constraints of the sets without slack links, their
    slack links' shared disks put back in place) gives, array for array (dtype and order
    too), the constraints of the robots' own views (``constraints(_robot_views(...))``), with
    link groups computed or not, bodies or not; and so does its fallback when a link it is
    told is slack is not (a ray set, one that holds or one not confirmed)."""
    rng = np.random.default_rng(seed)
    s = ControllerSettings(law="fast", guard=True, max_speed=1.0, tick_s=0.1, margin=0.01, max_accel=accel,
                           robot_radius=body_radius)
    views = _random_link_views(rng, robot_count, s.max_speed, accel, s.tick_s)
    views = LocalViews(**{**views.__dict__, "position": views.position * stretch,
                          "link_position": views.link_position * stretch})
    if body_radius:
        views = LocalViews(**{**views.__dict__, "body_owner": views.link_owner, "body_position": views.link_position,
                              "body_age_ticks": views.link_age_ticks, "body_velocity": views.link_velocity})
    if grouped:
        views.link_groups()
    slack = guard.slack_links(views, s)
    if wrong_slack:  # some binding links called slack too
        slack = slack | (rng.random(slack.shape[0]) < 0.2)
    sets = guard.constraints(views.with_link_rows((~slack).nonzero()[0], with_groups=False), s)
    robots = np.flatnonzero(rng.random(robot_count) < rng.uniform(0.1, 1.0))
    got = guard._with_slack_links(views, sets, slack, robots, s)
    expected = guard.constraints(guard._robot_views(views, robots), s)
    for name in expected.__dataclass_fields__:
        value, want = getattr(got, name), getattr(expected, name)
        assert value.dtype == want.dtype and value.shape == want.shape and value.tobytes() == want.tobytes(), name


def _pick_best_as_was(feasible, moved, direction, length, start, blocked, best, best_progress):  # noqa: ANN001, ANN202
    """guard._best_candidate's choice as it was inline before the fourth speed pass (issue 14)."""
    n = best.shape[0]
    copies = moved.shape[0]
    along = moved[:, :, 0] * direction[:, 0]
    along += moved[:, :, 1] * direction[:, 1]
    along += 0.0
    progress = np.where(feasible, along, -np.inf)
    forward = progress[:-2]
    top = np.maximum(np.max(forward, axis=0), best_progress)
    tied = forward >= top - 1e-9 * np.abs(top) - 1e-15
    pick = np.argmax(np.where(tied, guard.PREFERENCE[:, None], -1), axis=0)
    picked = forward[pick, np.arange(n)]
    better = (picked > best_progress) | (tied[pick, np.arange(n)] & (pick > 0) & blocked & (picked > 0))
    best = np.where(better[:, None], moved[pick, np.arange(n)], best)
    best_progress = np.where(better, picked, best_progress)
    stuck = blocked & (best_progress <= 1e-3 * length)
    for side in (copies - 2, copies - 1) if stuck.any() else ():
        moves = stuck & feasible[side] & (guard._norm(moved[side] - start) > 1e-2 * length)
        best = np.where(moves[:, None], moved[side], best)
        stuck &= ~moves
    return best


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 25))
def test_choice_among_the_liveness_candidates_is_the_version_before_bit_for_bit(seed, robots):
    """guard._pick_best (the picked copy read by one flat index, where_rows for the rows) chooses
    the very commands of the inline choice before: ties within 1e-9 (the clockwise preference),
    infeasible copies, blocked robots that only a sideways step moves, -0 and zero progress."""
    rng = np.random.default_rng(seed)
    copies = 1 + len(guard.TURNS)
    direction = rng.normal(size=(robots, 2))
    direction /= np.maximum(np.linalg.norm(direction, axis=1), 1e-300)[:, None]
    length = rng.choice([0.0, 0.5, 1.0], size=robots)
    moved = rng.normal(size=(copies, robots, 2)) * rng.choice([0.0, 1e-4, 1.0], size=(copies, robots, 1))
    tied_rows = rng.random(robots) < 0.4  # several copies with the very same command: exact ties
    moved[:, tied_rows] = moved[0, tied_rows]
    near = rng.random((copies, robots)) < 0.2  # and ties within the tolerance
    moved[near] *= 1.0 + 1e-12
    moved[rng.random((copies, robots, 2)) < 0.05] = -0.0
    feasible = rng.random((copies, robots)) < 0.7
    start = rng.normal(size=(robots, 2)) * 0.1
    blocked = rng.random(robots) < 0.5
    best = rng.normal(size=(robots, 2))
    as_projected = rng.random(robots) < 0.3  # the plain step within the tolerance of the projection
    best[as_projected] = moved[0, as_projected] * (1.0 + rng.choice([-1e-13, 1e-13], size=(int(as_projected.sum()), 1)))
    best_progress = np.where(rng.random(robots) < 0.2, 0.0, np.einsum("ij,ij->i", best, direction))
    got = guard._pick_best(feasible, moved, direction, length, start, blocked, best, best_progress)
    expected = _pick_best_as_was(feasible, moved, direction, length, start, blocked, best, best_progress)
    assert got.shape == expected.shape and got.dtype == expected.dtype and got.tobytes() == expected.tobytes()
