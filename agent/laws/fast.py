"""``fast``: the paper's descent direction among the links, round obstacles, at the speed of a
step that never overshoots the minimiser of the robot's own local model of phi_i.

Direction. Among its links robot i descends phi_i of eq. (10) with the obstacle terms left
out (the guard keeps every clearance, agent/guard.py): -dphi_i/dq_i points at the weighted
centroid c_i of its neighbours, weights pi_ij / G_i = 1 + gamma_i / (k beta_ij) (stretched
links pull harder; ``agent.control.link_weights``). Obstacles are walked round instead of
pushing back along the line to c_i, where the paper's potential has minima short of
agreement (an obstacle on a link, a ring of robots round one): a c_i inside an obstacle
(inflated by the body radius and margin) is moved out of it along the swarm's common exit
direction, and if obstacles nearer than c_i cover the direction to it the robot heads along
the edge of their shadow, on the side that turns it less, right on a tie
(``agent.laws.detour``).

Coincident neighbours count once: robots that have met stay together (they see the same
neighbours and take the same command), and counted one by one a cluster of m outweighs a
neighbour outside it m times, so a cluster pulled by one robot crept toward it at 1/m of the
pull a single robot would feel. Each robot keeps one of its neighbours in each cell of
COINCIDENT_M of the shared frame (``one_per_cell``; a cluster astride a cell border counts
once per cell it covers). The guard still sees every link.

Speed. Along the unit descent direction w robot i models t -> log phi_i(q_i + t w) (the
same minimisers as phi_i, on a scale that does not change by orders of magnitude over a step
when a robot has many neighbours) by the quadratic whose slope is the directional derivative
g0 (< 0) at q_i and g1 at the look-ahead point q_i + T w, T = V h + beta(V) (as far as the
robot can get before it stops, ``agent.control.braking_travel``). Its minimiser is
t* = T g0 / (g0 - g1) when the slope grows (g1 > g0), else none (t* infinite). Heading round an obstacle, t* is the distance to
c_i. The speed is

    min(V, K' t*, s(t*)),   K' = min(K, 1 / (2 h)),   s(t*): the largest speed from which the robot stops within t*

(``agent.control.stopping_speed``; with the guard's acceleration limit a, sqrt(2 a t*) -
a h / 2): far from any minimiser the robot runs at the cap V; approaching one it brakes in
time to stop at it, never beyond; near it the speed falls linearly with the distance to it,
a step of at most half of it (so two robots heading for each other meet, not swap). The
speed follows from the gradient's local behaviour, not from the distance to the neighbours'
centroid, so a robot between two groups (a bridge) slows down where phi_i bottoms out
instead of crossing that point at full speed and turning back.

Bodies (``contact_distance`` > 0) cannot meet at a point: they must pack round it, and a
robot stopped by the guard against another one passes no push on, so a pack pulled toward its
own centroid jams (two packs linked by one robot stay apart; a long row never rounds). So
each body descends f_i(p) = |p - c_i|^2 / 2 + SHELL_STIFFNESS sum_j (s - d_ij)^2 / 2: the pull
to its neighbours' weighted centroid c_i (walked round obstacles as above) and a soft shell of
thickness SHELL_M beyond contact round every other body it hears (s = contact distance +
SHELL_M). The shells push back before the guard stops anyone, so a robot pressed by another
moves aside and the pack flows into a compact cluster. Its speed is the same local-model
rule, on the quadratic model of f_i along its descent direction, in which the bodies within
PACK_GAP_M beyond contact (its pack mates: pulled the same way, they take nearly the same
command) move along with it: a pack pulled as a whole moves as one instead of each member
modelling the one ahead as a wall and creeping (the guard still keeps every gap).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from agent.control import braking_travel_of, link_weights, log_scaled_gradient_and_weights, stopping_speed
from agent.laws import Law, LawInputs
from agent.laws.detour import detour, leave_obstacles, weighted_centroid
from agent.views import LocalViews, divide_rows, dot_rows, norm_rows, replaced, scale_rows, segment_sum, where_rows

#: Obstacles are walked round this much wider than the guard's clearance [m].
DETOUR_BUFFER_M = 0.05
#: A step covers at most this fraction of the distance to the model's minimiser.
STEP_FRACTION = 0.5
#: Bodies: the soft shell round every other body starts this far beyond contact [m] (thin: a
#: pack of N bodies must fit within (4/3) R sqrt(N) of its centroid, a spacing of at most
#: about 2.5 R in a hexagonal packing) ...
SHELL_M = 0.05
#: ... and pushes this hard per metre of overlap, against the pull of 1 per metre to the centroid.
SHELL_STIFFNESS = 20.0
#: Bodies closer than this beyond contact [m] count as pack mates: in the speed model they
#: move along with the robot.
PACK_GAP_M = 0.2
#: Point robots: neighbours in one cell of this size [m] of the shared frame count once
#: (``one_per_cell``).
COINCIDENT_M = 0.01


def one_per_cell(owner: np.ndarray, points: np.ndarray, cell_m: float) -> np.ndarray | None:
    """Rows (sorted) of the links to keep so that each robot's neighbours in one square cell
    of side ``cell_m`` [m] of the frame count once: of the links of one robot in one cell, the
    first listed; None when every link is kept."""
    if owner.size < 2:
        return None
    x = np.floor(points[:, 0] / cell_m).astype(np.int64)
    y = np.floor(points[:, 1] / cell_m).astype(np.int64)
    x -= x.min()
    y -= y.min()
    span_x, span_y = int(x.max()) + 1, int(y.max()) + 1
    edges = owner.shape[0]
    row_bits = (edges - 1).bit_length()
    if span_x * span_y * (int(owner.max()) + 1) < 2 ** (63 - row_bits):
        # one exact int64 per link: its (owner, cell) key above its row, so one plain sort
        # (no argsort) orders the links by key and each key's first listed link first
        packed = owner.astype(np.int64) * span_x
        packed += x
        packed *= span_y
        packed += y
        packed <<= row_bits
        packed |= np.arange(edges)
        packed.sort()
        key = packed >> row_bits
        first = np.empty(edges, dtype=bool)
        first[0] = True
        np.not_equal(key[1:], key[:-1], out=first[1:])
        if first.all():
            return None
        keep = np.empty(edges, dtype=bool)
        keep[packed & ((1 << row_bits) - 1)] = first  # the rows are a permutation: no masked gather
        return keep.nonzero()[0]
    # a frame too large to pack: compare the triples (np.unique: each triple's first occurrence)
    _, first_rows = np.unique(np.stack([owner.astype(np.int64), x, y], axis=1), axis=0, return_index=True)
    return None if first_rows.size == owner.size else np.sort(first_rows)


def model_minimiser(views: LocalViews, direction: np.ndarray, log_scale: np.ndarray, bracket: np.ndarray,
                    comm_range: float, k: float, lookahead: float) -> np.ndarray:
    """t* [m] per robot: the minimiser along ``direction`` (N, 2) (unit) of the quadratic
    model of phi_i through the slopes at q_i and at q_i + ``lookahead`` direction (inf: no
    minimiser; 0 for a robot without a descent direction). ``log_scale``/``bracket``: the
    gradient of log phi_i at q_i (``agent.control.log_scaled_gradient_and_weights``, of_log)."""
    ahead = replaced(views, position=views.position + lookahead * direction)
    log_scale_ahead, bracket_ahead, _ = log_scaled_gradient_and_weights(ahead, comm_range, k, of_log=True)
    slope = dot_rows(bracket, direction)  # g0 / scale, < 0 along a descent direction
    slope_ahead = dot_rows(bracket_ahead, direction)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        # g1 / |g0|: the two slopes compared on one scale (their scales may underflow alone)
        ratio = np.exp(log_scale_ahead - log_scale) * slope_ahead / np.abs(slope)
        minimiser = np.where(ratio > -1.0, lookahead / (1.0 + ratio), np.inf)
    moving = ((direction[:, 0] != 0) | (direction[:, 1] != 0)) & (slope < 0)
    return np.where(moving, np.where(np.isnan(minimiser), np.inf, minimiser), 0.0)


def _repulsion_gradient(point: np.ndarray, owner: np.ndarray, bodies: np.ndarray, n: int, reach: float) -> np.ndarray:
    """(N, 2) gradient at ``point`` of sum_j (reach - d_j)^2 / 2 over the bodies closer than
    ``reach`` [m] (the soft shell round every other body)."""
    offset = point[owner] - bodies
    distance = np.linalg.norm(offset, axis=1)
    overlap = np.maximum(reach - distance, 0.0)
    push = np.where(distance[:, None] > 0, overlap[:, None] * offset / np.maximum(distance, 1e-300)[:, None], 0.0)
    return -segment_sum(owner, push, n)


def _body_velocity(views: LocalViews, inputs: LawInputs) -> np.ndarray:
    """Bodies (module docstring): descent of f_i(p) = |p - c_i|^2 / 2 + SHELL_STIFFNESS *
    sum_j (s - d_ij)^2 / 2, s = contact distance + SHELL_M, at the local-model speed."""
    n = views.robot_count
    links = replace(views, obstacle_owner=views.obstacle_owner[:0], obstacle_center=views.obstacle_center[:0],
                    obstacle_radius=views.obstacle_radius[:0])
    centroid, weight = weighted_centroid(views.link_owner, link_weights(links, inputs.comm_range, inputs.k),
                                         views.link_position, n)
    target = centroid
    pull = centroid - views.position
    if views.obstacle_owner.size:
        inflated = views.obstacle_radius + inputs.obstacle_clearance + DETOUR_BUFFER_M
        target = leave_obstacles(centroid, views.obstacle_owner, views.obstacle_center, inflated)
        heading = detour(views.position, target, views.obstacle_owner, views.obstacle_center, inflated)
        pull = heading * np.linalg.norm(target - views.position, axis=1)[:, None]
    shell = inputs.contact_distance + SHELL_M

    def slope_field(point: np.ndarray, attraction: np.ndarray, bodies: np.ndarray = views.body_position) -> np.ndarray:
        return -attraction + SHELL_STIFFNESS * _repulsion_gradient(point, views.body_owner, bodies, n, shell)

    gradient = slope_field(views.position, pull)
    norm = np.linalg.norm(gradient, axis=1)
    direction = np.where((norm[:, None] > 0) & (weight[:, None] > 0), -gradient / np.maximum(norm, 1e-300)[:, None], 0.0)
    reach = braking_travel_of(inputs.max_speed, inputs.max_accel, inputs.tick_s)
    lookahead = inputs.max_speed * inputs.tick_s + reach
    ahead = views.position + lookahead * direction
    slope = np.einsum("ij,ij->i", gradient, direction)
    # Pack mates (bodies within PACK_GAP_M beyond contact) take nearly the same command: in the
    # model they move along, so a pack pulled as a whole is not modelled as jammed by itself.
    owner = views.body_owner
    mate = norm_rows(views.body_position - views.position[owner]) < inputs.contact_distance + PACK_GAP_M
    bodies_ahead = views.body_position + where_rows(mate, lookahead * direction[owner], 0.0)
    slope_ahead = np.einsum("ij,ij->i", slope_field(ahead, pull - lookahead * direction, bodies_ahead), direction)
    with np.errstate(invalid="ignore", divide="ignore"):
        minimiser = np.where(slope_ahead > slope, lookahead * slope / (slope - slope_ahead), np.inf)
    minimiser = np.where(slope < 0, minimiser, 0.0)
    return direction * _speed(minimiser, inputs)[:, None]


def _speed(minimiser: np.ndarray, inputs: LawInputs) -> np.ndarray:
    """min(V, K' t*, s(t*)) of the module docstring [m/s]."""
    rate = min(inputs.gain, STEP_FRACTION / inputs.tick_s)
    with np.errstate(invalid="ignore"):
        speed = np.minimum(inputs.max_speed, np.minimum(rate * minimiser,
                                                         stopping_speed(minimiser, inputs.max_accel, inputs.tick_s)))
    return np.where(np.isnan(speed), 0.0, speed)


def velocity(views: LocalViews, inputs: LawInputs) -> np.ndarray:
    """The command of the module docstring, (N, 2) [m/s]."""
    if inputs.contact_distance > 0:
        return _body_velocity(views, inputs)
    n = views.robot_count
    views.link_groups()  # kept with the views: the copies below and the guard use them too
    keep = one_per_cell(views.link_owner, views.link_position, COINCIDENT_M)
    if keep is not None:  # coincident neighbours count once (the guard still sees every link)
        views = views.with_link_rows(keep, owners_and_positions_only=True)  # the law reads no other link array
    links = replaced(views, obstacle_owner=views.obstacle_owner[:0], obstacle_center=views.obstacle_center[:0],
                    obstacle_radius=views.obstacle_radius[:0])
    log_scale, bracket, weights = log_scaled_gradient_and_weights(links, inputs.comm_range, inputs.k, of_log=True)
    norm = norm_rows(bracket)
    descent = where_rows(norm > 0, divide_rows(-bracket, np.maximum(norm, 1e-300)), 0.0)
    reach = braking_travel_of(inputs.max_speed, inputs.max_accel, inputs.tick_s)
    lookahead = inputs.max_speed * inputs.tick_s + reach
    minimiser = model_minimiser(links, descent, log_scale, bracket, inputs.comm_range, inputs.k, lookahead)
    direction = descent
    if views.obstacle_owner.size:
        centroid, weight = weighted_centroid(views.link_owner, weights, views.link_position, n, links.link_groups())
        inflated = views.obstacle_radius + inputs.obstacle_clearance + DETOUR_BUFFER_M
        target = leave_obstacles(centroid, views.obstacle_owner, views.obstacle_center, inflated)
        heading = detour(views.position, target, views.obstacle_owner, views.obstacle_center, inflated)
        turned = (weight > 0) & (dot_rows(heading, descent) < 1.0 - 1e-12)
        direction = where_rows(weight > 0, heading, 0.0)
        minimiser = np.where(turned, norm_rows(target - views.position), minimiser)
    return scale_rows(_speed(minimiser, inputs), direction)


LAW = Law(name="fast", velocity=velocity, gains={"k": 3.0, "gain": 1.0}, bench_gain=5.0, rank=1)
