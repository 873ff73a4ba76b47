"""The paper's potential (agent/control.py) and its law (agent/laws/paper.py): eq. (15)
against finite differences of (10), bounds, the literal product form, and numerical safety
for many neighbours; the ``fast`` law (agent/laws/fast.py) where the paper's speed underflows."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agent import control
from agent.laws import LawInputs, fast, paper
from agent.views import LocalViews, single_robot_views

COMM_RANGE = 4.0


def paper_velocity(views: LocalViews, k: float, gain: float) -> np.ndarray:
    """The paper law's velocity (uncapped) at range COMM_RANGE."""
    return paper.velocity(views, LawInputs(comm_range=COMM_RANGE, k=k, gain=gain, max_speed=np.inf))


@st.composite
def free_scenes(draw) -> tuple[LocalViews, float]:
    """One robot with 1-8 neighbours strictly inside range and 0-3 obstacles strictly outside,
    and an exponent k."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    neighbour_count = draw(st.integers(1, 8))
    obstacle_count = draw(st.integers(0, 3))
    angles = rng.uniform(0, 2 * np.pi, neighbour_count)
    distances = rng.uniform(0.2, 0.95 * COMM_RANGE, neighbour_count)
    neighbours = np.stack([np.cos(angles), np.sin(angles)], axis=1) * distances[:, None]
    obstacle_radii = rng.uniform(0.1, 1.0, obstacle_count)
    obstacle_angles = rng.uniform(0, 2 * np.pi, obstacle_count)
    obstacle_distance = obstacle_radii + rng.uniform(0.2, 3.0, obstacle_count)
    obstacle_centers = np.stack([np.cos(obstacle_angles), np.sin(obstacle_angles)], axis=1) * obstacle_distance[:, None]
    k = draw(st.floats(1.0, 6.0))
    return single_robot_views([0.0, 0.0], neighbours, obstacle_centers, obstacle_radii), k


def _moved(views: LocalViews, offset: np.ndarray) -> LocalViews:
    return LocalViews(
        position=views.position + offset,
        link_owner=views.link_owner,
        link_position=views.link_position,
        obstacle_owner=views.obstacle_owner,
        obstacle_center=views.obstacle_center,
        obstacle_radius=views.obstacle_radius,
    )


@settings(max_examples=300, deadline=None)
@given(free_scenes())
def test_gradient_matches_central_finite_differences(scene):
    views, k = scene
    gradient = control.potential_gradient(views, COMM_RANGE, k)[0]
    step = 1e-6
    numeric = np.zeros(2)
    for axis in range(2):
        offset = np.zeros(2)
        offset[axis] = step
        plus = control.potential(_moved(views, offset), COMM_RANGE, k)[0]
        minus = control.potential(_moved(views, -offset), COMM_RANGE, k)[0]
        numeric[axis] = (plus - minus) / (2 * step)
    # relative 1e-6 of the gradient's size, with a floor for the FD's own rounding (~1e-10)
    assert np.linalg.norm(gradient - numeric) <= 1e-6 * np.linalg.norm(gradient) + 1e-9


@settings(max_examples=300, deadline=None)
@given(free_scenes())
def test_phi_stays_in_unit_interval(scene):
    views, k = scene
    phi = control.potential(views, COMM_RANGE, k)
    assert np.all(phi >= 0.0) and np.all(phi <= 1.0)


def _literal_equation_15(own, neighbours, centers, radii, k, gain):
    """Eq. (13)-(15) written exactly as printed: products with leave-one-out factors."""
    beta = [(COMM_RANGE**2 - np.sum((own - q) ** 2)) / 2 for q in neighbours]
    alpha = [(np.sum((own - c) ** 2) - rho**2) / 2 for c, rho in zip(centers, radii)]
    gamma = sum(np.sum((own - q) ** 2) / 2 for q in neighbours)
    g = np.prod(beta) * np.prod(alpha)
    nu = gain * (gamma**k + g) ** (-1 / k - 1)
    total = np.zeros(2)
    for j, q in enumerate(neighbours):
        beta_bar = np.prod([b for index, b in enumerate(beta) if index != j])
        pi = beta_bar * (beta[j] + gamma / k) * np.prod(alpha)
        total += pi * (own - q)
    for o, c in enumerate(centers):
        alpha_bar = np.prod([a for index, a in enumerate(alpha) if index != o])
        delta = gamma / k * alpha_bar * np.prod(beta)
        total -= delta * (own - c)
    return -nu * total


@settings(max_examples=200, deadline=None)
@given(free_scenes(), st.floats(0.5, 3.0))
def test_stable_form_equals_printed_equation_15(scene, gain):
    views, k = scene
    expected = _literal_equation_15(
        views.position[0], views.link_position, views.obstacle_center, views.obstacle_radius, k, gain
    )
    actual = paper_velocity(views, k, gain)[0]
    assert np.allclose(actual, expected, rtol=1e-9, atol=1e-14)


def test_many_neighbours_stay_finite_where_products_overflow():
    rng = np.random.default_rng(1)
    neighbours = rng.uniform(-1.0, 1.0, size=(400, 2))
    views = single_robot_views([0.1, 0.0], neighbours)
    # The product of 400 betas of about 7.5 is beyond float64 (about 1e350).
    with np.errstate(over="ignore"):
        assert not np.isfinite(np.prod(0.5 * (COMM_RANGE**2 - np.sum(neighbours**2, axis=1))))
    velocity = paper_velocity(views, 3.0, 2.0)
    phi = control.potential(views, COMM_RANGE, 3.0)
    assert np.all(np.isfinite(velocity)) and np.all(np.isfinite(phi))
    assert np.linalg.norm(velocity) > 0


def test_batch_equals_robot_by_robot():
    rng = np.random.default_rng(2)
    positions = rng.uniform(-2, 2, size=(5, 2))
    owner = np.repeat(np.arange(5), 4)
    link_positions = positions[owner] + rng.uniform(-1, 1, size=(20, 2))
    batch = LocalViews(position=positions, link_owner=owner, link_position=link_positions)
    together = paper_velocity(batch, 3.0, 1.5)
    for robot in range(5):
        alone = single_robot_views(positions[robot], link_positions[owner == robot])
        assert np.allclose(paper_velocity(alone, 3.0, 1.5)[0], together[robot])


def test_cap_speed_keeps_direction_and_bounds_norm():
    velocity = np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    capped = control.cap_speed(velocity, 1.0)
    assert np.allclose(capped[0], [0.6, 0.8])
    assert np.allclose(capped[1], [0.3, 0.4])
    assert np.allclose(capped[2], [0.0, 0.0])


def test_robot_without_neighbours_or_obstacles_stays():
    views = single_robot_views([1.0, 1.0], np.zeros((0, 2)))
    assert np.allclose(paper_velocity(views, 3.0, 2.0), 0.0)
    assert control.potential(views, COMM_RANGE, 3.0)[0] == 0.0


def test_velocity_points_back_into_free_space_near_range_boundary():
    # A neighbour at 0.999 r: the law must pull robot i towards it (eq. (15), Theorem 1).
    views = single_robot_views([0.0, 0.0], [[0.999 * COMM_RANGE, 0.0]])
    assert paper_velocity(views, 3.0, 1.0)[0, 0] > 0


def test_fast_law_keeps_moving_where_the_paper_speed_underflows():
    rng = np.random.default_rng(3)
    neighbours = rng.uniform(-1.0, 1.0, size=(3000, 2)) + [1.0, 0.0]
    views = single_robot_views([0.0, 0.0], neighbours)
    assert np.all(paper_velocity(views, 3.0, 2.0) == 0.0)  # exp(-logG/k) underflows
    moving = fast.velocity(views, LawInputs(comm_range=COMM_RANGE, k=3.0, gain=2.0, max_speed=1.0))[0]
    assert np.linalg.norm(moving) == pytest.approx(1.0)
    assert moving[0] > 0.99  # towards the neighbours' centroid at (1, 0)


@settings(max_examples=200, deadline=None)
@given(free_scenes())
def test_descent_direction_is_the_normalised_negative_gradient(scene):
    views, k = scene
    gradient = control.potential_gradient(views, COMM_RANGE, k)[0]
    direction = control.descent_direction(views, COMM_RANGE, k)[0]
    assert np.allclose(direction, -gradient / np.linalg.norm(gradient), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 60), st.integers(0, 900), st.floats(1.0, 6.0), st.booleans())
def test_potential_terms_and_weights_are_the_plain_expressions_bit_for_bit(seed, robots, links, k, obstacles):
    """potential_terms and log_scaled_gradient_and_weights compute q_i - q_j, beta and
    pi / G in place: bit for bit the plain numpy expressions (links beyond range clamped,
    coincident points, owners sorted so that grouped sums run too)."""
    from agent.views import segment_sum, segment_sum_scaled

    rng = np.random.default_rng(seed)
    position = rng.uniform(-5, 5, size=(robots, 2))
    owner = np.sort(rng.integers(0, robots, size=links))
    link_position = position[owner] + rng.uniform(-1.2, 1.2, size=(links, 2)) * COMM_RANGE
    same = rng.random(links) < 0.1
    link_position[same] = position[owner[same]]  # a neighbour on the robot itself
    count = rng.integers(0, 3 * robots) if obstacles else 0
    views = LocalViews(position=position, link_owner=owner, link_position=link_position,
                       obstacle_owner=np.sort(rng.integers(0, robots, size=count)),
                       obstacle_center=rng.uniform(-5, 5, size=(count, 2)), obstacle_radius=rng.uniform(0.1, 1, count))
    terms = control.potential_terms(views, COMM_RANGE, k)
    offset = position[owner] - link_position
    distance_sq = np.einsum("ij,ij->i", offset, offset)
    beta = np.maximum(0.5 * (COMM_RANGE**2 - distance_sq), control.SMALLEST_CONSTRAINT)
    gamma = 0.5 * np.bincount(owner, weights=distance_sq, minlength=robots)
    assert terms.link_offset.tobytes() == offset.tobytes() and terms.link_offset.shape == offset.shape
    assert terms.beta.tobytes() == beta.tobytes() and terms.gamma.tobytes() == gamma.tobytes()
    log_scale, pull, weights = control.log_scaled_gradient_and_weights(views, COMM_RANGE, k, of_log=True)
    expected_weights = 1.0 + (terms.gamma / k)[owner] / beta
    assert weights.tobytes() == expected_weights.tobytes()
    expected_pull = segment_sum_scaled(owner, expected_weights, offset, robots)
    if count:
        delta = (terms.gamma / k)[views.obstacle_owner] / terms.alpha
        expected_pull = expected_pull - segment_sum(views.obstacle_owner, delta[:, None] * terms.obstacle_offset, robots)
    assert pull.tobytes() == expected_pull.tobytes()


@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1.0, 0.1])),
       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 2.0, math.inf])),
       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 0.1])))
def test_braking_travel_of_one_speed_is_the_array_expression(speed, max_accel, tick_s):
    """agent.control.braking_travel_of (kept per positive arguments): bit for bit what the
    guard and the fast law computed each tick, float(braking_travel(np.array([V]), a, h)[0]),
    asked twice (the second answer kept), signed zeros, infinities and NaN included."""
    from agent.control import braking_travel, braking_travel_of

    with np.errstate(all="ignore"):
        expected = float(braking_travel(np.array([speed]), max_accel, tick_s)[0])
        for _ in range(2):
            got = braking_travel_of(speed, max_accel, tick_s)
            assert np.array([got]).tobytes() == np.array([expected]).tobytes()
