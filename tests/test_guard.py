"""The discrete-time safety guard (agent/guard.py): closed forms of each constraint, step
scaling, liveness candidates, and property tests on random scenes and loss patterns.

Two property levels:
- one tick, adversarial: every robot's knowledge of every other robot is an arbitrary point
  within V a h of the truth (a random age a), desired velocities are arbitrary (even huge),
  and every robot applies the guard; after the tick no link is at >= r, no two bodies
  overlap, no robot is inside an inflated obstacle it sees, and no speed exceeds the cap;
- many ticks of the simulator (sim.world) with packet loss, for every law.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from agent import guard
from agent.brain import ControllerSettings
from agent.laws import law_names
from agent.views import LocalViews
from sim.world import World, WorldConfig


def _settings(**overrides) -> ControllerSettings:
    base = dict(law="fast", guard=True, comm_range=4.0, hysteresis=0.05, max_speed=1.0, tick_s=0.1, margin=0.01)
    base.update(overrides)
    return ControllerSettings(**base)


def _link_views(p, q, age=0, confirmed=True) -> LocalViews:
    return LocalViews(
        position=np.array([p], float),
        link_owner=np.array([0]),
        link_position=np.array([q], float),
        link_age_ticks=np.array([age]),
        link_confirmed=np.array([confirmed]),
    )


# ---------------------------------------------------------------- closed forms

def test_link_disk_fresh_is_shared_midpoint_disk():
    sets = guard.link_disks(_link_views((0, 0), (3, 0)), 4.0, 0.01, 1.0, 0.1)
    np.testing.assert_allclose(sets.center, [[1.5, 0.0]])
    np.testing.assert_allclose(sets.radius, [2.0 - 0.01])
    np.testing.assert_array_equal(sets.reach, [1.0])
    assert not sets.hold[0] and not sets.ray[0]


def test_link_disk_shrinks_with_age_instead_of_holding():
    # a = 3 ticks, V h = 0.1 m: radius r/2 - margin - V a h / 2.
    sets = guard.link_disks(_link_views((0, 0), (3, 0), age=3), 4.0, 0.01, 1.0, 0.1)
    np.testing.assert_allclose(sets.center, [[1.5, 0.0]])
    np.testing.assert_allclose(sets.radius, [2.0 - 0.01 - 0.15])
    assert not sets.hold[0]


def test_link_outside_its_shrunk_disk_may_step_toward_the_neighbour():
    # Own position 1.9 m from the midpoint, shrunk radius 2 - 0.01 - 0.25 = 1.74: outside.
    # Ray set: disk on [q_i, q_i + L w], L = 3.8 - sqrt(2) 0.5, and the 45-degree cone.
    sets = guard.link_disks(_link_views((0, 0), (3.8, 0), age=5), 4.0, 0.01, 1.0, 0.1)
    length = 3.8 - np.sqrt(2) * 0.5
    np.testing.assert_allclose(sets.center, [[length / 2, 0.0]])
    np.testing.assert_allclose(sets.radius, [length / 2])
    assert not sets.hold[0] and sets.ray[0] and sets.reach[0] == 0.0
    np.testing.assert_array_equal(sets.cone_owner, [0, 0])
    np.testing.assert_allclose(sets.cone_normal, [[-np.sqrt(0.5), np.sqrt(0.5)], [-np.sqrt(0.5), -np.sqrt(0.5)]],
                               atol=1e-12)
    np.testing.assert_allclose(sets.cone_offset, [0.0, 0.0], atol=1e-12)


def test_link_disk_holds_when_the_state_is_too_old_for_any_set():
    # V a h = 10 m > d / sqrt(2): no ray set, the shrunk disk is empty -> hold.
    sets = guard.link_disks(_link_views((0, 0), (0.1, 0), age=100), 4.0, 0.01, 1.0, 0.1)
    assert sets.radius[0] <= 0 and sets.hold[0] and sets.cone_owner.size == 0


@settings(max_examples=3000, deadline=None)
@given(
    estimate=st.tuples(st.floats(0.5, 4.0), st.floats(-0.5, 0.5)),
    age=st.integers(1, 20),
    error=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
    sample=st.tuples(st.floats(0, 1), st.floats(-np.pi, np.pi)),
)
def test_every_point_of_the_ray_set_is_inside_the_true_shared_disk(estimate, age, error, sample):
    comm_range, margin, speed, tick = 4.0, 0.01, 1.0, 0.1
    views = _link_views((0, 0), estimate, age=age)
    sets = guard.link_disks(views, comm_range, margin, speed, tick)
    center, radius, normal, offset = sets.center, sets.radius, sets.cone_normal, sets.cone_offset
    if sets.hold[0] or normal.shape[0] == 0:
        return  # holding, or the plain shrunk disk (covered above)
    # The true q_j: anywhere within V a h of the estimate.
    error = np.asarray(error) / max(1.0, float(np.linalg.norm(error)))
    true_other = np.asarray(estimate) + error * speed * age * tick
    d = float(np.linalg.norm(true_other))
    midpoint, rho = true_other / 2, max(comm_range / 2 - margin, d / 2)
    # A point of the disk (polar sample), kept if inside the cone as well.
    x = center[0] + radius[0] * np.sqrt(sample[0]) * np.array([np.cos(sample[1]), np.sin(sample[1])])
    if np.any(normal @ x > offset):
        return
    assert np.linalg.norm(x - midpoint) <= rho + 1e-9


def test_link_disk_in_band_uses_half_distance():
    # d = 3.99 > r - 2 margin = 3.98: the shared disk grows to d/2 so both stay inside it.
    sets = guard.link_disks(_link_views((0, 0), (3.99, 0)), 4.0, 0.01, 1.0, 0.1)
    np.testing.assert_allclose(sets.radius, [3.99 / 2])
    assert not sets.hold[0]


def test_unconfirmed_link_uses_one_sided_disk_when_inside_it():
    sets = guard.link_disks(_link_views((0, 0), (2, 0), age=1, confirmed=False), 4.0, 0.01, 1.0, 0.1)
    np.testing.assert_allclose(sets.center, [[2.0, 0.0]])
    np.testing.assert_allclose(sets.radius, [4.0 - 0.01 - 0.2])
    assert not sets.hold[0]
    # Outside the one-sided disk: best effort with the shared disk.
    sets = guard.link_disks(_link_views((0, 0), (3.95, 0), confirmed=False), 4.0, 0.01, 1.0, 0.1)
    np.testing.assert_allclose(sets.center, [[1.975, 0.0]])


def test_obstacle_plane_is_tangent_to_inflated_obstacle():
    views = LocalViews(
        position=np.array([[0.0, 0.0]]),
        obstacle_owner=np.array([0]),
        obstacle_center=np.array([[3.0, 0.0]]),
        obstacle_radius=np.array([1.0]),
    )
    owner, normal, offset = guard.obstacle_planes(views, robot_radius=0.25, margin=0.01)
    np.testing.assert_allclose(normal, [[1.0, 0.0]])
    # x <= 3 - 1 - 0.25 - 0.01
    np.testing.assert_allclose(offset, [1.74])


def test_body_plane_fresh_is_buffered_voronoi():
    views = LocalViews(
        position=np.array([[0.0, 0.0]]),
        body_owner=np.array([0]),
        body_position=np.array([[0.0, 2.0]]),
        body_age_ticks=np.array([0]),
    )
    owner, normal, offset, hold = guard.body_planes(views, 0.25, 0.01, 1.0, 0.1)
    np.testing.assert_allclose(normal, [[0.0, 1.0]])
    np.testing.assert_allclose(offset, [1.0 - 0.26])
    assert not hold[0]


def test_body_plane_stale_is_shrunk_and_holds_when_too_close():
    views = LocalViews(
        position=np.array([[0.0, 0.0], [0.0, 0.0]]),
        body_owner=np.array([0, 1]),
        body_position=np.array([[0.0, 2.0], [0.6, 0.0]]),
        body_age_ticks=np.array([2, 2]),
    )
    _, _, offset, hold = guard.body_planes(views, 0.25, 0.01, 1.0, 0.1)
    u = 0.2

    def chord(sine):  # 2 sin(theta / 2) for sin(theta) = sine: the tilt of the true normal
        return 2 * math.sin(math.asin(sine) / 2)

    np.testing.assert_allclose(offset[0], (2.0 - u) / 2 - 0.26 - 0.1 * chord(u / 2.0))
    # (0.6 - 0.2)/2 - 0.26 < 0: the robot may stay where it is no closer than it is, less the
    # tilt (so it must move away or brake), but it is not told to hold.
    np.testing.assert_allclose(offset[1], 0.0 - 0.1 * chord(u / 0.6))
    assert not hold[0] and not hold[1]
    far = LocalViews(position=np.zeros((1, 2)), body_owner=np.array([0]), body_position=np.array([[0.15, 0.0]]),
                     body_age_ticks=np.array([2]))
    assert guard.body_planes(far, 0.25, 0.01, 1.0, 0.1)[3][0]  # drift 0.2 >= d: no direction known


def test_segment_fraction_closed_forms():
    sets = guard.Constraints(
        disk_owner=np.array([0]),
        disk_center=np.array([[0.0, 0.0]]),
        disk_radius=np.array([1.0]),
        plane_owner=np.array([1]),
        plane_normal=np.array([[1.0, 0.0]]),
        plane_offset=np.array([0.5]),
        hold=np.zeros(2, bool),
    )
    # Commands from rest (h = 1 s, no acceleration limit): the old step fractions.
    feasible, s = guard.segment_fraction(np.zeros((2, 2)), np.zeros((2, 2)), np.array([[2.0, 0.0], [2.0, 1.0]]),
                                         sets, 1.0, math.inf)
    assert np.all(feasible)
    np.testing.assert_allclose(s, [0.5, 0.25], atol=1e-8)
    assert np.all(s * np.array([2.0, 2.0]) <= np.array([1.0, 0.5]))
    # Starting outside the disk, the segment enters it: the far end of the interval.
    feasible, s = guard.segment_fraction(np.array([[-2.0, 0.0], [0.0, 0.0]]), np.zeros((2, 2)),
                                         np.array([[4.0, 0.0], [-1.0, 0.0]]), sets, 1.0, math.inf)
    assert feasible[0] and np.isclose(s[0], 0.75, atol=1e-8) and feasible[1] and s[1] == 1.0
    # Missing the disk altogether: infeasible.
    feasible, _ = guard.segment_fraction(np.array([[-2.0, 2.0], [0.0, 0.0]]), np.zeros((2, 2)),
                                         np.array([[4.0, 0.0], [0.0, 0.0]]), sets, 1.0, math.inf)
    assert not feasible[0] and feasible[1]


def test_free_robot_moves_as_commanded_and_stay_is_allowed():
    views = _link_views((0, 0), (1, 0))
    velocity = np.array([[0.3, 0.0]])
    np.testing.assert_allclose(guard.limit_velocity(views, velocity, _settings()), velocity)
    np.testing.assert_allclose(guard.limit_velocity(views, np.zeros((1, 2)), _settings()), 0.0)


def test_outside_its_shrunk_disk_a_robot_only_moves_toward_the_neighbour_within_45_degrees():
    views = _link_views((0, 0), (3.8, 0), age=5)  # outside the shrunk disk (see above)
    # away from the neighbour: nothing in the ray set makes progress -> stays
    assert np.all(guard.limit_velocity(views, np.array([[-1.0, 0.0]]), _settings()) == 0.0)
    # sideways: slides to the cone's edge, 45 degrees toward the neighbour
    sideways = guard.limit_velocity(views, np.array([[0.0, 1.0]]), _settings())[0]
    assert sideways[1] > 0 and sideways[0] >= sideways[1] * (1 - 1e-6)
    # toward it: the full step
    np.testing.assert_allclose(guard.limit_velocity(views, np.array([[1.0, 0.0]]), _settings())[0], [1.0, 0.0])


def test_hold_when_the_state_is_too_old_for_any_set():
    views = _link_views((0, 0), (0.1, 0), age=100)
    assert np.all(guard.limit_velocity(views, np.array([[1.0, 0.0]]), _settings()) == 0.0)


def test_slides_along_obstacle_in_line_with_desired_motion():
    # Obstacle straight ahead, slightly off the line: plain scaling stops at the tangent
    # line; the guard slides along it and keeps moving forward.
    views = LocalViews(
        position=np.array([[0.0, 0.0]]),
        obstacle_owner=np.array([0]),
        obstacle_center=np.array([[0.7, 0.05]]),
        obstacle_radius=np.array([0.5]),
    )
    settings_ = _settings(tick_s=0.5)
    velocity = np.array([[1.0, 0.0]])
    sets = guard.constraints(views, settings_)
    _, plain = guard.segment_fraction(views.position, np.zeros((1, 2)), velocity, sets, 0.5, math.inf)
    guarded = guard.limit_velocity(views, velocity, settings_)
    assert guarded[0, 0] * 0.5 > plain[0] * 0.5 + 0.01
    assert np.linalg.norm(guarded) <= 1.0 + 1e-12
    assert guard.inside(views.position, guarded, sets, 0.5)[0]


def test_right_hand_rule_unblocks_head_on_bodies():
    # Two bodies, each wanting to go straight through the other: both turn right and make
    # the other's bisector tangent instead of stopping dead.
    views = LocalViews(
        position=np.array([[0.0, 0.0], [0.6, 0.0]]),
        body_owner=np.array([0, 1]),
        body_position=np.array([[0.6, 0.0], [0.0, 0.0]]),
        body_age_ticks=np.array([0, 0]),
    )
    settings_ = _settings(robot_radius=0.25)
    velocity = guard.limit_velocity(views, np.array([[1.0, 0.0], [-1.0, 0.0]]), settings_)
    assert np.all(np.linalg.norm(velocity, axis=1) > 0.1)
    assert velocity[0, 1] < 0 and velocity[1, 1] > 0  # clockwise turns: they pass each other
    after = views.position + velocity * 0.1
    assert np.linalg.norm(after[0] - after[1]) >= 0.52 - 1e-9


# ---------------------------------------------------------------- one tick, adversarial

@st.composite
def adversarial_tick(draw):
    n = draw(st.integers(2, 7))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    r = draw(st.floats(1.0, 5.0))
    v = draw(st.floats(0.1, 2.0))
    h = draw(st.floats(0.05, 0.5))
    margin = draw(st.sampled_from([0.0, 0.001, 0.01, 0.05]))
    radius = draw(st.sampled_from([0.0, 0.0, 0.1, 0.25]))
    max_age = draw(st.integers(0, 6))
    # True tick-k positions: a chain, links of length up to r (some in the band near r).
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
            positions.append(positions[-1] + np.array([r * 3, 0.0]))  # isolated, unlinked
    q = np.array(positions)
    dist = np.linalg.norm(q[:, None] - q[None, :], axis=2)
    links = [(i, j) for i in range(n) for j in range(n) if i != j and dist[i, j] < r]
    bodies = links if radius > 0 else []

    def stale(pairs):
        age = rng.integers(0, max_age + 1, size=len(pairs))
        known = np.array([q[j] for _, j in pairs]).reshape(-1, 2)
        # Anywhere within V a h of the truth: where j may have been a ticks ago.
        direction = rng.normal(size=known.shape)
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        known = known + direction * (v * age * h * rng.uniform(0, 1, size=len(pairs)))[:, None]
        return known, age

    link_known, link_age = stale(links)
    body_known, body_age = stale(bodies)
    obstacles = []
    for _ in range(draw(st.integers(0, 3))):
        center = rng.uniform(-r, r, size=2)
        rho = rng.uniform(0.1, 1.0)
        if np.all(np.linalg.norm(q - center, axis=1) > rho + radius + margin):
            obstacles.append((center, rho))
    m = len(obstacles)
    views = LocalViews(
        position=q,
        link_owner=np.array([i for i, _ in links], dtype=np.intp),
        link_position=link_known,
        link_age_ticks=link_age,
        link_confirmed=rng.random(len(links)) < 0.8,
        obstacle_owner=np.repeat(np.arange(n), m).astype(np.intp),
        obstacle_center=np.tile(np.array([c for c, _ in obstacles]).reshape(-1, 2), (n, 1)),
        obstacle_radius=np.tile(np.array([o for _, o in obstacles]), n),
        body_owner=np.array([i for i, _ in bodies], dtype=np.intp),
        body_position=body_known,
        body_age_ticks=body_age,
    )
    velocity = rng.normal(size=(n, 2)) * draw(st.sampled_from([0.1, 1.0, 10.0, 1000.0]))
    settings_ = ControllerSettings(
        law="fast", guard=True, comm_range=r, max_speed=v, tick_s=h, margin=margin, robot_radius=radius
    )
    return views, velocity, settings_, links, obstacles, dist


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(adversarial_tick())
def test_one_guarded_tick_keeps_every_invariant(case):
    views, velocity, settings_, links, obstacles, dist = case
    guarded = guard.limit_velocity(views, velocity, settings_)
    speed = np.linalg.norm(guarded, axis=1)
    assert np.all(speed <= settings_.max_speed * (1 + 1e-12))
    after = views.position + guarded * settings_.tick_s
    for i, j in links:
        assert np.linalg.norm(after[i] - after[j]) < settings_.comm_range
    if settings_.robot_radius > 0:
        for i, j in links:
            gap = np.linalg.norm(after[i] - after[j])
            assert gap > 2 * settings_.robot_radius
            assert gap >= min(2 * (settings_.robot_radius + settings_.margin), dist[i, j]) - 1e-9
    for center, rho in obstacles:
        clearance = np.linalg.norm(after - center, axis=1) - rho - settings_.robot_radius
        assert np.all(clearance >= settings_.margin - 1e-9)


# ---------------------------------------------------------------- many ticks, simulator

@st.composite
def simulated_scene(draw):
    n = draw(st.integers(2, 8))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    r = draw(st.floats(2.0, 5.0))
    radius = draw(st.sampled_from([0.0, 0.25]))
    margin = draw(st.sampled_from([0.0, 0.01, 0.05]))
    positions = [np.zeros(2)]
    while len(positions) < n:
        base = positions[rng.integers(len(positions))]
        length = rng.uniform(0.6, 0.999) * r
        angle = rng.uniform(0, 2 * math.pi)
        candidate = base + length * np.array([math.cos(angle), math.sin(angle)])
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
    settings_ = ControllerSettings(
        law=draw(st.sampled_from(law_names())),
        k=3.0,
        gain=draw(st.sampled_from([0.5, 2.0, 20.0])),
        guard=True,
        comm_range=r,
        hysteresis=0.05,
        robot_radius=radius,
        max_speed=draw(st.floats(0.2, 2.0)),
        tick_s=draw(st.sampled_from([0.05, 0.1, 0.2, 0.3, 0.5])),
        margin=margin,
    )
    config = WorldConfig(
        settings=settings_,
        obstacle_centers=np.array(centers).reshape(-1, 2),
        obstacle_radii=np.array(radii),
        sensing_range=math.inf,
        packet_loss=draw(st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.8])),
    )
    return World(config, q, np.zeros(n), seed=seed)


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(simulated_scene())
def test_guarded_simulation_never_breaks_a_link_hits_an_obstacle_or_collides(world):
    s = world.config.settings
    for _ in range(25):
        info = world.step()
        position = world.state.position
        assert info.broken.shape[0] == 0
        if info.links_before.size:
            d = np.linalg.norm(position[info.links_before[:, 0]] - position[info.links_before[:, 1]], axis=1)
            assert np.all(d < s.comm_range)
        assert np.all(np.linalg.norm(info.velocity, axis=1) <= s.max_speed * (1 + 1e-12))
        if world.config.obstacle_radii.size:
            d = np.linalg.norm(position[:, None] - world.config.obstacle_centers[None], axis=2)
            assert np.all(d - world.config.obstacle_radii[None] - s.robot_radius > 0)
        if s.robot_radius > 0:
            d = np.linalg.norm(position[:, None] - position[None], axis=2)
            np.fill_diagonal(d, np.inf)
            assert d.min() > 2 * s.robot_radius


@pytest.mark.parametrize("law", [law for law in law_names() if law != "fast"])
def test_unguarded_sampled_laws_are_what_the_guard_is_for(law):
    """Sanity check that the property test is not vacuous: the same kind of scene without the
    guard does break links or hit obstacles for some law settings (here: a coarse step).
    (``fast`` steps at most half way to the minimiser of its own model and keeps these
    links by itself; unguarded it still breaks links in `tether bench controllers`.)"""
    rng = np.random.default_rng(7)
    broken_or_hit = 0
    for trial in range(20):
        n = 6
        q = [np.zeros(2)]
        while len(q) < n:
            base = q[rng.integers(len(q))]
            a = rng.uniform(0, 2 * math.pi)
            q.append(base + 3.9 * np.array([math.cos(a), math.sin(a)]))
        s = ControllerSettings(law=law, gain=20.0, guard=False, comm_range=4.0, max_speed=2.0, tick_s=0.5)
        world = World(
            WorldConfig(s, np.zeros((0, 2)), np.zeros(0), math.inf, packet_loss=0.3), np.array(q), np.zeros(n), seed=trial
        )
        for _ in range(20):
            if world.step().broken.shape[0]:
                broken_or_hit += 1
                break
    assert broken_or_hit > 0


# ---------------------------------------------------------------- one robot vs. the truth

@settings(max_examples=2000, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    age=st.integers(0, 12),
    tick=st.floats(0.05, 0.5),
    max_speed=st.floats(0.1, 2.0),
    accel=st.floats(0.2, 8.0),
    speed_fraction=st.sampled_from([0.0, 0.3, 1.0, None]),
    stop_probability=st.sampled_from([0.0, 0.1]),
)
def test_stale_estimate_contains_every_acceleration_limited_future(seed, age, tick, max_speed, accel, speed_fraction,
                                                                    stop_probability):
    """From a state (q^, v^), a robot runs ``age`` steps whose commands each differ from the
    last by at most a h (pushed to that bound most of the time) and are at most V, or stop at
    once (an e-stop): wherever it ends lies in ``stale_estimate``'s disk, which is never larger
    than the drift disk V a h or the capsule of all steps (the bounds it replaced)."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=2)
    v_known = direction / np.linalg.norm(direction) * max_speed * (rng.uniform() if speed_fraction is None else speed_fraction)
    q_known = rng.normal(size=2)
    centre, radius = guard.stale_estimate(q_known[None], v_known[None], np.array([float(age)]), max_speed, accel, tick)
    speed = float(np.linalg.norm(v_known))
    capsule = 0.5 * age * tick * speed + 0.5 * accel * tick * tick * age * (age + 1)
    assert radius[0] <= min(max_speed * age * tick, capsule) + 1e-12
    for _ in range(20):
        u, q = v_known.copy(), q_known.copy()
        for _ in range(age):
            if rng.uniform() < stop_probability:
                u = np.zeros(2)
            else:
                change = rng.normal(size=2)
                nxt = u + change / max(np.linalg.norm(change), 1e-12) * accel * tick * (1.0 if rng.uniform() < 0.7 else rng.uniform())
                if np.linalg.norm(nxt) > max_speed:  # the point of [u, nxt] on the speed circle
                    d = nxt - u
                    a2, b2, c2 = d @ d, 2 * (u @ d), u @ u - max_speed * max_speed
                    nxt = u + d * (-b2 + math.sqrt(max(b2 * b2 - 4 * a2 * c2, 0.0))) / (2 * a2)
                u = nxt
            q = q + tick * u
        assert np.linalg.norm(q - centre[0]) <= radius[0] * (1 + 1e-9) + 1e-12


def test_stale_estimate_of_a_robot_at_rest_counts_the_speed_cap():
    """At rest, h = 0.3, a = 2, V = 1, two steps: the first at most a h = 0.6 m/s, the second
    at most V (not 2 a h): within 0.3 (0.6 + 1.0) = 0.48 m; the capsule said 0.54, the drift
    disk 0.6."""
    centre, radius = guard.stale_estimate(np.zeros((1, 2)), np.zeros((1, 2)), np.array([2.0]), 1.0, 2.0, 0.3)
    assert np.allclose(centre, 0.0) and math.isclose(radius[0], 0.48)
    # a fresh state is exact; without a velocity, the drift disk
    assert guard.stale_estimate(np.ones((1, 2)), np.ones((1, 2)), np.array([0.0]), 1.0, 2.0, 0.3)[1][0] == 0.0
    assert math.isclose(guard.stale_estimate(np.zeros((1, 2)), None, np.array([2.0]), 1.0, 2.0, 0.3)[1][0], 0.6)


@settings(max_examples=1500, deadline=None)
@given(
    distance=st.floats(0.3, 3.0),
    age=st.integers(0, 4),
    tick=st.floats(0.05, 0.5),
    drift_fraction=st.floats(0.0, 1.0),
    drift_angle=st.floats(0, 2 * math.pi),
    heading=st.floats(0, 2 * math.pi),
    speed=st.floats(0.0, 5.0),
)
def test_stale_body_plane_keeps_robot_in_its_true_voronoi_cell(distance, age, tick, drift_fraction, drift_angle, heading, speed):
    """Robot i knows body j only a ticks late; j may be anywhere within V a h of that state.
    Whatever i's desired step, its guarded end point lies in the true buffered Voronoi cell
    of the tick-k pair (shift min(R + margin, d/2)), which j's own guard (or holding) keeps it
    out of: the pair cannot come closer than min(2R + 2 margin, d)."""
    radius, margin, v = 0.25, 0.01, 1.0
    known = np.array([distance, 0.0])
    true_j = known + drift_fraction * v * age * tick * np.array([math.cos(drift_angle), math.sin(drift_angle)])
    d_true = float(np.linalg.norm(true_j))
    if d_true <= 2 * radius:
        return  # not a reachable state: bodies never overlap
    views = LocalViews(
        position=np.zeros((1, 2)),
        body_owner=np.array([0]),
        body_position=known[None, :],
        body_age_ticks=np.array([age]),
    )
    s = ControllerSettings(law="fast", guard=True, robot_radius=radius, margin=margin, max_speed=v, tick_s=tick)
    desired = speed * np.array([[math.cos(heading), math.sin(heading)]])
    end = guard.limit_velocity(views, desired, s)[0] * tick
    normal = true_j / d_true
    shift = min(radius + margin, d_true / 2)
    assert float(normal @ end) <= d_true / 2 - shift + 1e-9


@settings(max_examples=1500, deadline=None)
@given(
    distance=st.floats(0.0, 3.999),
    age=st.integers(0, 6),
    tick=st.floats(0.05, 0.5),
    drift_fraction=st.floats(0.0, 1.0),
    drift_angle=st.floats(0, 2 * math.pi),
    heading=st.floats(0, 2 * math.pi),
    speed=st.floats(0.0, 5.0),
)
def test_stale_link_disk_keeps_robot_in_true_shared_disk(distance, age, tick, drift_fraction, drift_angle, heading, speed):
    """Robot i knows linked j a ticks late; its guarded end point lies in the true shared
    disk of the tick-k pair, centre (q_i + q_j)/2, radius max(r/2 - margin, d/2)."""
    r, margin, v = 4.0, 0.01, 1.0
    known = np.array([distance, 0.0])
    true_j = known + drift_fraction * v * age * tick * np.array([math.cos(drift_angle), math.sin(drift_angle)])
    d_true = float(np.linalg.norm(true_j))
    if d_true >= r:
        return  # the link would already be broken: not a reachable state
    s = ControllerSettings(law="fast", guard=True, comm_range=r, margin=margin, max_speed=v, tick_s=tick)
    desired = speed * np.array([[math.cos(heading), math.sin(heading)]])
    end = guard.limit_velocity(_link_views((0, 0), known, age=age), desired, s)[0] * tick
    assert np.linalg.norm(end - true_j / 2) <= max(r / 2 - margin, d_true / 2) + 1e-9


def test_stale_body_plane_accounts_for_the_tilt_of_the_true_bisector():
    """A worked worst case: j's stale state is 1 m ahead, j has since moved 0.3 m toward and
    beside i; i wants to move 0.3 m along its (tilted) half-plane. Without the tilt term
    V h min(1, u/d) the end point would be 0.013 m inside the true cell's buffer."""
    tick, radius, margin = 0.3, 0.25, 0.01
    views = LocalViews(
        position=np.zeros((1, 2)),
        body_owner=np.array([0]),
        body_position=np.array([[1.0, 0.0]]),
        body_age_ticks=np.array([1]),
    )
    s = ControllerSettings(law="fast", guard=True, robot_radius=radius, margin=margin, max_speed=1.0, tick_s=tick)
    true_j = np.array([1.0, 0.0]) + 0.3 * np.array([math.cos(0.75 * math.pi), math.sin(0.75 * math.pi)])
    d_true = float(np.linalg.norm(true_j))
    worst = -np.inf
    for heading in np.linspace(0, 2 * math.pi, 721):
        desired = np.array([[math.cos(heading), math.sin(heading)]])
        end = guard.limit_velocity(views, desired, s)[0] * tick
        worst = max(worst, float(true_j @ end / d_true) - (d_true / 2 - (radius + margin)))
    assert worst <= 1e-9


def _random_constraints(rng: np.random.Generator, robots: int) -> guard.Constraints:
    disks, planes = int(rng.integers(0, 4 * robots + 1)), int(rng.integers(0, 3 * robots + 1))
    return guard.Constraints(
        disk_owner=rng.integers(0, robots, size=disks), disk_center=rng.normal(size=(disks, 2)),
        disk_radius=rng.normal(size=disks), disk_reach=(rng.random(disks) < 0.5).astype(float),
        plane_owner=rng.integers(0, robots, size=planes), plane_normal=rng.normal(size=(planes, 2)),
        plane_offset=rng.normal(size=planes), plane_reach=(rng.random(planes) < 0.5).astype(float),
        hold=rng.random(robots) < 0.2, blocking_owner=rng.integers(0, robots, size=int(rng.integers(0, robots + 1))))


@given(st.integers(0, 2**32 - 1), st.integers(1, 30), st.integers(0, 9))
def test_stack_copies_is_stack_of_tiled_subset(seed, robots, copies):
    """agent.guard_sets.stack_copies gives the very constraints of stack(sets, n, tile(subset(
    sets, robots), k, copies)), in the same order."""
    rng = np.random.default_rng(seed)
    sets = _random_constraints(rng, robots)
    chosen = np.flatnonzero(rng.random(robots) < 0.4)
    expected = guard.stack(sets, robots, guard.tile(guard.subset(sets, chosen), chosen.size, copies))
    got = guard.stack_copies(sets, chosen, copies)
    for name in ("disk_owner", "disk_center", "disk_radius", "disk_reach", "plane_owner", "plane_normal",
                 "plane_offset", "plane_reach", "hold", "blocking_owner"):
        a, b = getattr(got, name), getattr(expected, name)
        assert a.shape == b.shape and a.tobytes() == b.tobytes(), name


@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1.0])),
                max_size=30))
def test_step_fraction_clip_is_np_clip(values):
    """agent.guard_sets.segment_fraction clips its fractions with np.minimum(np.maximum(0, s), 1):
    bit for bit np.clip(s, 0, 1), signed zeros and NaN included."""
    s = np.array(values, dtype=float)
    assert np.minimum(np.maximum(0.0, s), 1.0).tobytes() == np.clip(s, 0.0, 1.0).tobytes()


@given(st.integers(0, 2**32 - 1), st.integers(0, 40))
def test_ray_cones_are_the_rotated_directions(seed, rays):
    """agent.guard.link_disks: the cone half-planes of the ray sets are rotate(toward, 3 pi / 4)
    and rotate(toward, -3 pi / 4), as ``guard_sets.rotate`` computes them."""
    rng = np.random.default_rng(seed)
    # links a tick late at nearly r: outside their shrunk disks, ray sets toward the neighbours
    direction = rng.normal(size=(rays, 2))
    direction /= np.maximum(np.linalg.norm(direction, axis=1), 1e-300)[:, None]
    age = rng.integers(1, 3, size=rays)
    views = LocalViews(position=np.zeros((1, 2)), link_owner=np.zeros(rays, dtype=np.intp),
                       link_position=3.99 * direction, link_age_ticks=age,
                       velocity=np.zeros((1, 2)), link_velocity=0.1 * rng.normal(size=(rays, 2)))
    sets = guard.link_disks(views, 4.0, 0.01, 1.0, 0.1, 2.0)
    other, _ = guard.stale_estimate(views.link_position, views.link_velocity, age.astype(float), 1.0, 2.0, 0.1)
    _, toward = guard.unit(other - np.zeros((rays, 2)))
    ray_toward = toward[sets.ray]
    expected = np.concatenate([guard.rotate(ray_toward, 0.75 * np.pi), guard.rotate(ray_toward, -0.75 * np.pi)])
    assert rays == 0 or sets.ray.any()
    assert sets.cone_normal.shape == expected.shape and sets.cone_normal.tobytes() == expected.tobytes()


def _project_plain(points, sets, reach=None, rounds=6):  # noqa: ANN001, ANN202
    """agent.guard_sets.project as it was: every disk's unit offset each round, the chosen
    constraint's step by the row helpers."""
    from agent.views import dot_rows, put_rows, scale_rows, take_rows

    n, k = points.shape[0], sets.disk_owner.shape[0]
    owner = np.concatenate([sets.disk_owner, sets.plane_owner])
    if owner.size == 0:
        return points
    reach = np.zeros(n) if reach is None else reach
    disk_limit = (sets.disk_radius - sets.disk_reach_or_zero() * take_rows(reach, sets.disk_owner)) - 2 * guard.EPS
    plane_limit = (sets.plane_offset - sets.plane_reach_or_zero() * take_rows(reach, sets.plane_owner)) - 2 * guard.EPS
    y = points.copy()
    for _ in range(rounds):
        at = take_rows(y, owner)
        disk_distance, disk_unit = guard.unit(at[:k] - sets.disk_center)
        violation = np.concatenate([disk_distance - disk_limit, dot_rows(sets.plane_normal, at[k:]) - plane_limit])
        worst = np.zeros(n)
        np.maximum.at(worst, owner, violation)
        candidates = ((violation > 0) & (violation == take_rows(worst, owner))).nonzero()[0]
        if candidates.size == 0:
            break
        pick = np.full(n, -1, dtype=np.intp)
        pick[take_rows(owner, candidates)] = candidates
        chosen = pick[pick >= 0]
        moved = take_rows(owner, chosen)
        toward = np.concatenate([disk_unit, sets.plane_normal])
        put_rows(y, moved, take_rows(y, moved) + scale_rows(-take_rows(violation, chosen), take_rows(toward, chosen)))
    return y


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 30), st.integers(1, 8), st.booleans())
def test_projection_is_the_plain_projection_bit_for_bit(seed, robots, rounds, on_centres):
    """agent.guard_sets.project (the chosen constraint's unit vector alone, one offset array for
    disks and normals) moves every point exactly as the plain version, points on a disk's
    centre (its unit vector (1, 0)), ties between constraints and robots without any included."""
    rng = np.random.default_rng(seed)
    sets = _random_constraints(rng, robots)
    if sets.plane_owner.size:
        sets = guard.Constraints(**{**sets.__dict__, "plane_normal": guard.unit(sets.plane_normal)[1]})
    points = rng.normal(size=(robots, 2))
    if on_centres and sets.disk_owner.size:  # some robots exactly on one of their disks' centres
        points[sets.disk_owner] = sets.disk_center
    if sets.disk_owner.size > 1 and rng.random() < 0.5:  # a repeated disk: tied violations
        sets = guard.stack(sets, robots, guard.Constraints(
            disk_owner=sets.disk_owner[:1], disk_center=sets.disk_center[:1], disk_radius=sets.disk_radius[:1],
            disk_reach=sets.disk_reach[:1], plane_owner=sets.plane_owner[:0], plane_normal=sets.plane_normal[:0],
            plane_offset=sets.plane_offset[:0], plane_reach=sets.plane_reach[:0], hold=sets.hold[:0]))
        sets = guard.Constraints(**{**sets.__dict__, "disk_owner": sets.disk_owner % robots,
                                    "plane_owner": sets.plane_owner % robots, "hold": sets.hold[:robots],
                                    "blocking_owner": sets.blocking_owner % robots})
    reach = rng.uniform(0.0, 0.3, size=robots)
    got = guard.project(points, sets, reach, rounds)
    expected = _project_plain(points, sets, reach, rounds)
    assert got.shape == expected.shape and got.tobytes() == expected.tobytes()


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 12), st.integers(1, 8))
def test_projection_breaks_ties_and_zero_violations_as_the_plain_projection(seed, robots, rounds):
    """agent.guard_sets.project (its most violated constraint: the last one >= a maximum that
    starts at the least positive double): ties between different constraints go to the last
    listed, as in the plain version; violations of exactly 0 or -0 (a half-plane through the
    point, normal . point = -0), subnormal, infinite or NaN ones move the same points."""
    rng = np.random.default_rng(seed)
    # each robot at a distance 3 (exact) of two or more disk centres on the axes, some with equal
    # radii (equal violations, different directions), and half-planes through the origin
    points = np.zeros((robots, 2))
    disks = int(rng.integers(2, 4)) * robots
    disk_owner = np.arange(disks) % robots
    axes = np.array([(3.0, 0.0), (0.0, 3.0), (-3.0, 0.0), (0.0, -3.0)])
    disk_center = axes[rng.integers(0, 4, size=disks)]
    disk_radius = rng.choice([1.0, 1.0, 2.0, 3.0 - 2 * guard.EPS, 3.0 - 2 * guard.EPS + 5e-324, np.inf, np.nan],
                             size=disks)
    planes = int(rng.integers(0, 2 * robots + 1))
    plane_owner = rng.integers(0, robots, size=planes)
    plane_normal = axes[rng.integers(0, 4, size=planes)] / 3.0
    plane_offset = rng.choice([0.0, -0.0, -1.0, 2 * guard.EPS, -np.inf], size=planes)
    points[plane_owner[: planes // 2]] = (-0.0, -0.0)
    sets = guard.Constraints(
        disk_owner=disk_owner, disk_center=disk_center, disk_radius=disk_radius, disk_reach=np.zeros(disks),
        plane_owner=plane_owner, plane_normal=plane_normal, plane_offset=plane_offset,
        plane_reach=np.zeros(planes), hold=np.zeros(robots, dtype=bool))
    with np.errstate(invalid="ignore"):
        got = guard.project(points, sets, None, rounds)
        expected = _project_plain(points, sets, None, rounds)
    assert got.shape == expected.shape and got.tobytes() == expected.tobytes()


# agent.guard_sets.segment_fraction as it was before the guard pass (issue 14): the reference
# for the one-errstate version that skips the knee copies when no active constraint has one.
from agent import guard_sets  # noqa: E402
from agent.control import braking_travel  # noqa: E402
from agent.views import dot_rows, norm_rows, take_rows  # noqa: E402


def _disk_interval_as_was(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """As it was (agent/guard_sets.py before the guard pass)."""
    p1_sq = dot_rows(p1, p1)
    p0_sq = dot_rows(p0, p0)
    f0 = np.sqrt(p0_sq) - a
    f1 = norm_rows(p0 + p1) + b - a
    qa = p1_sq - b * b
    qb = dot_rows(p0, p1) + a * b
    qc = p0_sq - a * a
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        disc = qb * qb - qa * qc
        root = np.sqrt(np.maximum(disc, 0.0))
        t = -(qb + np.where(qb >= 0, root, -root))
        linear = np.abs(qa) <= 1e-12 * np.maximum(p1_sq + b * b, 1e-300)
        first = np.where(linear, -qc / (2.0 * qb), t / qa)
        second = np.where(linear, first, qc / t)
        real = (disc >= 0) | linear
        floor = -1e-12 * (np.abs(a) + np.abs(b) + 1.0)
        # the roots s with a - b s >= 0 (|p0 + s p1| = a - b s needs it), in [0, 1]
        valid_first = np.isfinite(first) & real & (a - b * first >= floor) & (first >= 0.0) & (first <= 1.0)
        valid_second = np.isfinite(second) & real & (a - b * second >= floor) & (second >= 0.0) & (second <= 1.0)
    low_root = np.minimum(np.where(valid_first, first, np.inf), np.where(valid_second, second, np.inf))
    high_root = np.maximum(np.where(valid_first, first, -np.inf), np.where(valid_second, second, -np.inf))
    lo = np.where(f0 <= 0, 0.0, np.minimum(low_root, np.where(f1 <= 0, 1.0, np.inf)))
    hi = np.where(f1 <= 0, 1.0, np.maximum(high_root, np.where(f0 <= 0, 0.0, -np.inf)))
    return lo, hi


def _plane_interval_as_was(f0: np.ndarray, f1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """As it was (agent/guard_sets.py before the guard pass)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        cross = f0 / (f0 - f1)
    lo = np.where(f0 <= 0, 0.0, np.where(f1 <= 0, cross, np.inf))
    hi = np.where(f1 <= 0, 1.0, np.where(f0 <= 0, cross, -np.inf))
    return lo, hi


def _segment_fraction_as_was(position: np.ndarray, start: np.ndarray, end: np.ndarray, sets: Constraints,
                     tick_s: float, max_accel: float) -> tuple[np.ndarray, np.ndarray]:
    """As it was (agent/guard_sets.py before the guard pass)."""
    n = position.shape[0]
    lo = np.zeros(n)
    hi = np.ones(n)
    speed_start, speed_end = norm_rows(start), norm_rows(end)
    beta_start = braking_travel(speed_start, max_accel, tick_s)
    beta_end = braking_travel(speed_end, max_accel, tick_s)
    x_start = position + tick_s * start
    x_end = position + tick_s * end
    free = 0.5 * max_accel * tick_s if math.isfinite(max_accel) else math.inf  # beta = 0 up to this speed
    with np.errstate(invalid="ignore", divide="ignore"):
        knee = np.where((speed_start < free) & (speed_end > free),
                        (free - speed_start) / np.where(speed_end > speed_start, speed_end - speed_start, 1.0), 0.0)
        split = knee > 0
        # After the knee: beta rises from 0 at the knee to beta_end at s = 1 (chord); without one,
        # the chord from beta_start to beta_end.
        slope = np.where(split, beta_end / np.where(split, 1.0 - knee, 1.0), beta_end - beta_start)
    offset = np.where(split, -slope * knee, beta_start)  # beta bound = offset + slope s
    # A constraint that holds at both ends holds along the whole segment (it is convex in u):
    # only the others are solved. A reach constraint whose segment has a knee is solved on
    # both pieces (beta = 0 before the knee), in the same batch.
    if sets.disk_owner.size:
        reach_all = sets.disk_reach_or_zero()
        radius_all = sets.disk_radius - guard.EPS
        o_all = sets.disk_owner
        end_value = norm_rows(take_rows(x_end, o_all) - sets.disk_center) + reach_all * take_rows(beta_end, o_all) \
            - radius_all
        start_value = norm_rows(take_rows(x_start, o_all) - sets.disk_center) \
            + reach_all * take_rows(beta_start, o_all) - radius_all
        active = ((end_value > 0) | (start_value > 0)).nonzero()[0]
        if active.size:
            o, reach, radius = take_rows(o_all, active), take_rows(reach_all, active), take_rows(radius_all, active)
            p0 = take_rows(x_start, o) - take_rows(sets.disk_center, active)
            p1 = take_rows(x_end, o) - take_rows(x_start, o)
            split_o, knee_o = take_rows(split, o), take_rows(knee, o)
            cut = (split_o & (reach > 0)).nonzero()[0]
            count = active.size
            low, high = _disk_interval_as_was(np.concatenate([p0, take_rows(p0, cut)]),
                                       np.concatenate([p1, take_rows(p1, cut)]),
                                       np.concatenate([radius - reach * take_rows(offset, o), take_rows(radius, cut)]),
                                       np.concatenate([reach * take_rows(slope, o), np.zeros(cut.size)]))
            low, high, first_low, first_high = low[:count], high[:count], low[count:], high[count:]
            low = np.where(split_o, np.maximum(low, knee_o), low)
            if cut.size:
                first_high = np.minimum(first_high, take_rows(knee_o, cut))
                low[cut], high[cut] = guard_sets._hull(first_low, first_high, take_rows(low, cut), take_rows(high, cut))
            np.maximum.at(lo, o, low)
            np.minimum.at(hi, o, high)
    if sets.plane_owner.size:
        reach_all = sets.plane_reach_or_zero()
        o_all = sets.plane_owner
        limit_all = sets.plane_offset - guard.EPS
        n0_all = dot_rows(sets.plane_normal, take_rows(x_start, o_all)) - limit_all
        n1_all = dot_rows(sets.plane_normal, take_rows(x_end, o_all)) - limit_all
        active = ((n0_all + reach_all * take_rows(beta_start, o_all) > 0)
                  | (n1_all + reach_all * take_rows(beta_end, o_all) > 0)).nonzero()[0]
        if active.size:
            o, reach = take_rows(o_all, active), take_rows(reach_all, active)
            n0, n1 = take_rows(n0_all, active), take_rows(n1_all, active)
            offset_o, split_o, knee_o = take_rows(offset, o), take_rows(split, o), take_rows(knee, o)
            cut = (split_o & (reach > 0)).nonzero()[0]
            count = active.size
            low, high = _plane_interval_as_was(np.concatenate([n0 + reach * offset_o, take_rows(n0, cut)]),
                                        np.concatenate([n1 + reach * (offset_o + take_rows(slope, o)),
                                                        take_rows(n1, cut)]))
            low, high, first_low, first_high = low[:count], high[:count], low[count:], high[count:]
            low = np.where(split_o, np.maximum(low, knee_o), low)
            if cut.size:
                first_high = np.minimum(first_high, take_rows(knee_o, cut))
                low[cut], high[cut] = guard_sets._hull(first_low, first_high, take_rows(low, cut), take_rows(high, cut))
            np.maximum.at(lo, o, low)
            np.minimum.at(hi, o, high)
    feasible = lo <= hi
    # np.clip(hi, 0.0, 1.0) as its two comparisons (the same values, -0 and NaN included)
    return feasible, np.where(feasible, np.minimum(np.maximum(0.0, hi), 1.0), 0.0)


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 30), st.sampled_from(["none", "some", "all"]),
       st.sampled_from([2.0, math.inf]))
def test_segment_fraction_is_the_plain_search_bit_for_bit(seed, robots, knees, accel):
    """agent.guard_sets.segment_fraction (one errstate, no knee copies when no active
    constraint's segment has a knee) gives the very (feasible, s) of the version before, for
    segments with no knee, some or all robots with one (|start| < a h / 2 < |end|), reach and
    plain constraints, ends on a boundary and robots without constraints."""
    rng = np.random.default_rng(seed)
    tick = 0.1
    sets = _random_constraints(rng, robots)
    if sets.plane_owner.size:
        sets = guard.Constraints(**{**sets.__dict__, "plane_normal": guard.unit(sets.plane_normal)[1]})
    position = rng.normal(size=(robots, 2))
    end = rng.normal(size=(robots, 2))
    start = rng.normal(size=(robots, 2))
    free = 0.5 * 2.0 * tick
    start_speed = np.linalg.norm(start, axis=1)
    if knees == "none":  # every start at least as fast as the knee's speed
        start *= (np.maximum(start_speed, free * 1.1) / np.maximum(start_speed, 1e-300))[:, None]
    else:  # these starts below it, these ends above it
        chosen = rng.random(robots) < (0.5 if knees == "some" else 2.0)
        start[chosen] *= (rng.uniform(0.0, free, chosen.sum()) / np.maximum(start_speed[chosen], 1e-300))[:, None]
        end_speed = np.linalg.norm(end[chosen], axis=1)
        end[chosen] *= (np.maximum(end_speed, free * 1.5) / np.maximum(end_speed, 1e-300))[:, None]
    if sets.disk_owner.size and rng.random() < 0.3:  # some ends exactly on a disk's centre
        end[sets.disk_owner[:1]] = (sets.disk_center[:1] - position[sets.disk_owner[:1]]) / tick
    got = guard_sets.segment_fraction(position, start, end, sets, tick, accel)
    expected = _segment_fraction_as_was(position, start, end, sets, tick, accel)
    for a, b in zip(got, expected):
        assert a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("kind", ["disk", "plane"])
def test_segment_fraction_solves_a_reach_constraint_broken_only_by_the_fast_ends_braking(kind):
    """Which constraints segment_fraction solves is decided at the segment's two ends, each with
    its own braking travel: from standing (beta 0) to 3 m/s (beta(3) = 0.1 m at a = 20, h = 0.1)
    the end point x = 0.3 m is inside the bound (0.35 m) but x + beta(3) is not. Judged with the
    ends' travels swapped, neither end would look broken and the whole segment would pass."""
    tick, accel, bound = 0.1, 20.0, 0.35
    empty_index, empty_points = np.zeros(0, dtype=int), np.zeros((0, 2))
    if kind == "disk":  # |x - 0| + beta <= bound
        sets = guard.Constraints(disk_owner=np.array([0]), disk_center=np.zeros((1, 2)), disk_radius=np.array([bound]),
                                 disk_reach=np.array([1.0]), plane_owner=empty_index, plane_normal=empty_points,
                                 plane_offset=np.zeros(0), plane_reach=np.zeros(0), hold=np.array([False]))
    else:  # (1, 0) . x + beta <= bound
        sets = guard.Constraints(disk_owner=empty_index, disk_center=empty_points, disk_radius=np.zeros(0),
                                 disk_reach=np.zeros(0), plane_owner=np.array([0]), plane_normal=np.array([[1.0, 0.0]]),
                                 plane_offset=np.array([bound]), plane_reach=np.array([1.0]), hold=np.array([False]))
    position, start, end = np.zeros((1, 2)), np.zeros((1, 2)), np.array([[3.0, 0.0]])
    assert 3.0 * tick < bound < 3.0 * tick + float(braking_travel(np.array([3.0]), accel, tick)[0])
    feasible, fraction = guard_sets.segment_fraction(position, start, end, sets, tick, accel)
    expected = _segment_fraction_as_was(position, start, end, sets, tick, accel)
    assert feasible[0] and 0.0 < fraction[0] < 1.0, fraction
    assert feasible.tobytes() == expected[0].tobytes() and fraction.tobytes() == expected[1].tobytes()
    # the command it allows keeps the braking bound
    command = start + fraction[0] * (end - start)
    speed = float(np.linalg.norm(command))
    reach_m = float(braking_travel(np.array([speed]), accel, tick)[0])
    assert float(np.linalg.norm(position + tick * command)) + reach_m <= bound + 1e-9


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 60))
def test_disk_interval_is_the_version_before_bit_for_bit(seed, rows):
    """agent.guard_sets._disk_interval (|p0|^2 and |p1|^2 without dot_rows' + 0.0, the roots'
    finiteness implied by 0 <= s <= 1) gives the very intervals of the version before, for
    random rows and rows with zero, signed-zero, tangent (qa = 0), infinite and NaN parts."""
    rng = np.random.default_rng(seed)
    p0 = rng.normal(size=(rows, 2)) * rng.choice([1e-6, 1.0, 1e3], size=(rows, 1))
    p1 = rng.normal(size=(rows, 2)) * rng.choice([0.0, 1e-6, 1.0], size=(rows, 1))
    a = rng.normal(size=rows) * rng.choice([0.0, 1.0, 10.0], size=rows)
    b = np.abs(rng.normal(size=rows)) * rng.choice([0.0, 1.0], size=rows)
    special = rng.random(rows) < 0.3
    b = np.where(special & (rng.random(rows) < 0.5), np.linalg.norm(p1, axis=1), b)  # qa = 0: the linear case
    a = np.where(special & (rng.random(rows) < 0.3), np.linalg.norm(p0, axis=1), a)  # start on the boundary
    odd = [0.0, -0.0, np.inf, -np.inf, np.nan, 1e300, 1e-300]
    for values in (p0, p1):
        flat = values.reshape(-1)
        hit = rng.random(flat.shape[0]) < 0.1
        flat[hit] = rng.choice(odd, size=int(hit.sum()))
    for values in (a, b):
        hit = rng.random(rows) < 0.1
        values[hit] = rng.choice(odd, size=int(hit.sum()))
    with np.errstate(all="ignore"):
        got = guard_sets._disk_interval(p0, p1, a, b)
        expected = _disk_interval_as_was(p0, p1, a, b)
    for value, want in zip(got, expected):
        assert value.shape == want.shape and value.dtype == want.dtype and value.tobytes() == want.tobytes()
