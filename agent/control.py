"""The paper's potential (Li, Sun, Yang), eqs. (5)-(15): the math the control laws share.

The laws themselves are plugins, one module each (``agent/laws/``, ``agent.laws.Law``); this
module has what several of them use: the potential, its gradient and descent direction, the
speed cap, the body views and the bounded-acceleration motion model the guard and the laws
plan with (``braking_travel``, ``brake``, ``accelerate_toward``). Everything here is pure
numpy over a batch of robots (``agent.views.LocalViews``): no I/O, no clock. Robot i's
potential is

    phi_i = gamma_i / (gamma_i^k + G_i)^(1/k)                                   (10)

with gamma_i = sum_j |q_i - q_j|^2 / 2 (11), beta_ij = (r^2 - d_ij^2)/2 (5),
alpha_io = (d_io^2 - rho_o^2)/2 (6), G_i = prod_j beta_ij prod_o alpha_io (7)-(8).

Products of many betas overflow or underflow, so G and D = gamma^k + G are carried as
logarithms. The gradient of (10) then takes the closed form (equal to (13)-(15))

    dphi_i/dq_i = nu_i G_i [ sum_j (1 + gamma/(k beta_ij)) (q_i - q_j)
                             - sum_o gamma/(k alpha_io) (q_i - q_o) ]

where nu_i G_i = exp(log G - (1 + 1/k) log D), pi_ij / G = betabar_ij (beta_ij + gamma/k)
prod_o alpha / G = 1 + gamma/(k beta_ij) and delta_io / G = gamma/(k alpha_io). That is
O(m) for m neighbours + obstacles, with no leave-one-out products.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from agent.views import (LocalViews, gather_rows, norm_rows, scale_rows, segment_sum, segment_sum_scaled,
                         squared_norm_rows, take_rows)

# Constraint values are clamped to this before taking logs: a robot on or beyond a
# constraint boundary (possible only without the guard, in sampled time) sees a huge but
# finite push back into its free space instead of NaN.
SMALLEST_CONSTRAINT = 1e-12


@dataclass(frozen=True)
class PotentialTerms:
    """Per-robot pieces of (10), in a numerically safe form.

    Attributes:
        gamma: (N,) eq. (11) [m^2].
        log_g: (N,) log G_i, eq. (8) (0 when robot i has no constraint).
        log_d: (N,) log (gamma^k + G).
        beta: (E,) eq. (5) per link, clamped below at SMALLEST_CONSTRAINT [m^2].
        alpha: (M,) eq. (6) per obstacle sighting, clamped likewise [m^2].
        link_offset: (E, 2) q_i - q_j [m].
        obstacle_offset: (M, 2) q_i - q_o [m].
    """

    gamma: np.ndarray
    log_g: np.ndarray
    log_d: np.ndarray
    beta: np.ndarray
    alpha: np.ndarray
    link_offset: np.ndarray
    obstacle_offset: np.ndarray


def potential_terms(views: LocalViews, comm_range: float, k: float) -> PotentialTerms:
    """gamma, beta, alpha, log G and log D of eqs. (5)-(11) for every robot of ``views``."""
    n = views.robot_count
    link_offset = gather_rows(views.position, views.link_owner)
    if link_offset.dtype == np.float64:  # q_i - q_j in place (the same values; one (E, 2) array fewer)
        link_offset -= views.link_position
    else:
        link_offset = link_offset - views.link_position
    link_distance_sq = squared_norm_rows(link_offset)
    groups = views.link_groups()
    gamma = 0.5 * segment_sum(views.link_owner, link_distance_sq, n, groups)
    # beta = max(0.5 (r^2 - d^2), SMALLEST_CONSTRAINT), computed in one array
    beta = np.subtract(comm_range**2, link_distance_sq)
    beta *= 0.5
    np.maximum(beta, SMALLEST_CONSTRAINT, out=beta)
    log_g = segment_sum(views.link_owner, np.log(beta), n, groups)
    if views.obstacle_owner.size:
        obstacle_offset = take_rows(views.position, views.obstacle_owner) - views.obstacle_center
        obstacle_distance_sq = squared_norm_rows(obstacle_offset)
        alpha = np.maximum(0.5 * (obstacle_distance_sq - views.obstacle_radius**2), SMALLEST_CONSTRAINT)
        log_g = log_g + segment_sum(views.obstacle_owner, np.log(alpha), n)
    else:  # no obstacle term (adding its zero sum would change nothing: a sum from +0 is never -0)
        obstacle_offset, alpha = np.zeros((0, 2)), np.zeros(0)
    with np.errstate(divide="ignore"):
        log_gamma = np.log(gamma)  # -inf at agreement: handled by logaddexp
    log_d = np.logaddexp(k * log_gamma, log_g)
    return PotentialTerms(gamma, log_g, log_d, beta, alpha, link_offset, obstacle_offset)


def potential(views: LocalViews, comm_range: float, k: float) -> np.ndarray:
    """phi_i of eq. (10) for every robot, in [0, 1] (dimensionless)."""
    terms = potential_terms(views, comm_range, k)
    with np.errstate(divide="ignore"):
        log_phi = np.log(terms.gamma) - terms.log_d / k
    return np.minimum(np.exp(log_phi), 1.0)


@dataclass(frozen=True)
class LawCoefficients:
    """The coefficients of eq. (15), each divided by G_i so they stay finite.

    u_i = -(nu_i G_i) [ sum_j (pi_ij/G_i)(q_i - q_j) - sum_o (delta_io/G_i)(q_i - q_o) ]

    Attributes:
        nu_times_g: (N,) nu_i G_i / K_i = G (gamma^k + G)^(-1/k - 1), eq. (14) times G [1/m^2].
        pi_over_g: (E,) pi_ij / G_i = 1 + gamma/(k beta_ij), eq. (15).
        delta_over_g: (M,) delta_io / G_i = gamma / (k alpha_io), eq. (15).
    """

    nu_times_g: np.ndarray
    pi_over_g: np.ndarray
    delta_over_g: np.ndarray


def law_coefficients(terms: PotentialTerms, views: LocalViews, k: float) -> LawCoefficients:
    """nu, pi and delta of eqs. (13)-(15) in the scaled form above."""
    nu_times_g = np.exp(terms.log_g - (1.0 + 1.0 / k) * terms.log_d)
    gamma_over_k = terms.gamma / k
    pi_over_g = 1.0 + take_rows(gamma_over_k, views.link_owner) / terms.beta
    delta_over_g = take_rows(gamma_over_k, views.obstacle_owner) / terms.alpha
    return LawCoefficients(nu_times_g, pi_over_g, delta_over_g)


def link_weights(views: LocalViews, comm_range: float, k: float) -> np.ndarray:
    """(E,) pi_ij / G_i = 1 + gamma_i / (k beta_ij) of eq. (15): the bracket of the gradient
    is sum_j w_ij (q_i - q_j), so -dphi_i/dq_i points at the w-weighted centroid of the
    neighbours (stretched links weigh more)."""
    terms = potential_terms(views, comm_range, k)
    return 1.0 + take_rows(terms.gamma / k, views.link_owner) / terms.beta


def log_scaled_gradient(views: LocalViews, comm_range: float, k: float) -> tuple[np.ndarray, np.ndarray]:
    """dphi_i/dq_i as (log of its positive scale (N,), bracket (N, 2)): the gradient is
    exp(log scale) times the bracket of eq. (15) divided by G_i; the scale is nu_i G_i / K_i.
    The scale underflows to 0 for hundreds of neighbours, its log does not; the bracket, which
    alone fixes the direction, does not either."""
    log_scale, bracket, _ = log_scaled_gradient_and_weights(views, comm_range, k)
    return log_scale, bracket


def log_scaled_gradient_and_weights(views: LocalViews, comm_range: float, k: float,
                                    of_log: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``log_scaled_gradient`` and ``link_weights`` from one evaluation of the terms. With
    ``of_log`` the scale is that of d(log phi_i)/dq_i = (dphi_i/dq_i) / phi_i instead,
    log G - log D - log gamma: the same bracket, on a scale that stays near 1 / gamma even where
    phi_i's own scale changes by orders of magnitude over centimetres (many neighbours)."""
    terms = potential_terms(views, comm_range, k)
    gamma_over_k = terms.gamma / k
    n = views.robot_count
    pi_over_g = gather_rows(gamma_over_k, views.link_owner)  # 1 + gamma / (k beta), in one array
    pi_over_g /= terms.beta
    pi_over_g += 1.0
    delta_over_g = take_rows(gamma_over_k, views.obstacle_owner) / terms.alpha
    pull = segment_sum_scaled(views.link_owner, pi_over_g, terms.link_offset, n, views.link_groups())
    if views.obstacle_owner.size:
        pull = pull - segment_sum(views.obstacle_owner, scale_rows(delta_over_g, terms.obstacle_offset), n)
    if of_log:
        with np.errstate(divide="ignore"):
            return terms.log_g - terms.log_d - np.log(terms.gamma), pull, pi_over_g
    return terms.log_g - (1.0 + 1.0 / k) * terms.log_d, pull, pi_over_g


def _scaled_gradient(views: LocalViews, comm_range: float, k: float) -> tuple[np.ndarray, np.ndarray]:
    """dphi_i/dq_i as (positive scale (N,), bracket (N, 2)) (``log_scaled_gradient``)."""
    log_scale, bracket = log_scaled_gradient(views, comm_range, k)
    return np.exp(log_scale), bracket


def potential_gradient(views: LocalViews, comm_range: float, k: float) -> np.ndarray:
    """dphi_i/dq_i, (N, 2) [1/m], eqs. (13)-(15) divided by -K_i."""
    scale, bracket = _scaled_gradient(views, comm_range, k)
    return scale[:, None] * bracket


def descent_direction(views: LocalViews, comm_range: float, k: float) -> np.ndarray:
    """Unit vectors along -dphi_i/dq_i, (N, 2); zero where the gradient vanishes. Finite and
    exact however many neighbours a robot has."""
    _, bracket = _scaled_gradient(views, comm_range, k)
    norm = np.linalg.norm(bracket, axis=1)
    return np.where(norm[:, None] > 0, -bracket / np.maximum(norm, 1e-300)[:, None], 0.0)


def cap_speed(velocity: np.ndarray, max_speed: float) -> np.ndarray:
    """Scale each row of ``velocity`` (N, 2) [m/s] down to at most ``max_speed``, keeping
    its direction (so a descent direction of phi stays one)."""
    speed = norm_rows(velocity)
    scale = np.where(speed > max_speed, max_speed / np.maximum(speed, 1e-300), 1.0)
    return scale_rows(scale, velocity)


# ---------------------------------------------------------------- bounded acceleration
# The motion model of the guard (agent/guard.py, module docstring): a command may change by
# at most a h per tick; braking as hard as allowed from speed s stops within beta(s).


def braking_travel(speed: np.ndarray, max_accel: float, tick_s: float) -> np.ndarray:
    """beta(s) [m]: how far a robot commanding ``speed`` [m/s] this tick can still travel
    after the step while braking at ``max_accel`` [m/s^2] (an upper bound of the discrete
    stopping distance, agent/guard.py); 0 without an acceleration limit."""
    speed = np.asarray(speed, dtype=float)
    if not math.isfinite(max_accel):
        return np.zeros_like(speed)
    excess = np.maximum(speed - 0.5 * max_accel * tick_s, 0.0)
    return excess * excess / (2.0 * max_accel)


def braking_travel_of(speed: float, max_accel: float, tick_s: float) -> float:
    """``braking_travel`` of one speed [m/s] as a float [m]: ``float(braking_travel(np.array(
    [speed]), max_accel, tick_s)[0])``, kept for positive arguments (the guard and the fast law
    ask for beta(V) of the same V, a and h several times a tick; each asking built an array)."""
    if speed > 0 and max_accel > 0 and tick_s > 0:  # no zero, of either sign, and no NaN in a key
        return _kept_braking_travel(speed, max_accel, tick_s)
    return float(braking_travel(np.array([speed]), max_accel, tick_s)[0])


@functools.lru_cache(maxsize=64)
def _kept_braking_travel(speed: float, max_accel: float, tick_s: float) -> float:
    return float(braking_travel(np.array([speed]), max_accel, tick_s)[0])


def brake(velocity: np.ndarray, max_accel: float, tick_s: float, speed: np.ndarray | None = None) -> np.ndarray:
    """The hardest braking command from ``velocity`` (N, 2) [m/s]: its speed lowered by
    a h, direction kept, zero once below (zero without an acceleration limit). ``speed``:
    |velocity| (N,) [m/s] when the caller has it already."""
    if not math.isfinite(max_accel):
        return np.zeros_like(velocity)
    speed = norm_rows(velocity) if speed is None else speed
    factor = np.maximum(1.0 - max_accel * tick_s / np.where(speed > 0, speed, 1.0), 0.0)
    return scale_rows(np.where(speed > 0, factor, 0.0), velocity)


def stopping_speed(distance: np.ndarray, max_accel: float, tick_s: float) -> np.ndarray:
    """The largest speed s [m/s] from which a robot that moves s h this tick and then brakes
    as hard as allowed stops within ``distance`` [m]: s h + beta(s) <= distance, i.e.
    distance / h up to a h^2 / 2, sqrt(2 a distance) - a h / 2 beyond (no limit: distance / h)."""
    distance = np.maximum(np.asarray(distance, dtype=float), 0.0)
    if not math.isfinite(max_accel):
        return distance / tick_s
    near = distance <= 0.5 * max_accel * tick_s * tick_s
    with np.errstate(invalid="ignore", over="ignore"):
        far = np.sqrt(2.0 * max_accel * distance) - 0.5 * max_accel * tick_s
    return np.where(near, distance / tick_s, far)


def accelerate_toward(velocity: np.ndarray, target: np.ndarray, max_accel: float, tick_s: float) -> np.ndarray:
    """The command nearest ``target`` (N, 2) within a h of ``velocity`` (N, 2) [m/s]."""
    if not math.isfinite(max_accel):
        return target
    change = target - velocity
    size = norm_rows(change)
    limit = max_accel * tick_s
    scale = np.where(size > limit, limit / np.maximum(size, 1e-300), 1.0)
    return velocity + scale_rows(scale, change)
