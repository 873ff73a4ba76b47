"""The guard's convex sets and the closed-form searches over them (agent/guard.py builds the
sets and plans with them; its module docstring has the proofs).

A robot's set C_i is an intersection of disks and half-planes (``Constraints``), each bounding
either its next point x = q + u h or its reach disk D(x, beta(|u|)) (agent/control.py,
``braking_travel``). ``segment_fraction`` finds, in closed form, how far along a segment of
commands a robot may go and stay provably inside; ``inside`` checks a command exactly;
``project`` approximates the nearest point of C_i (a liveness candidate).

Units: metres, seconds. No I/O, no clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agent.control import braking_travel
from agent.views import dot_rows, norm_rows, put_rows, scale_rows, squared_norm_rows, take_rows

# Numerical slack [m]: targets are placed this far inside each constraint so round-off can
# never put a robot on or beyond a boundary (and d < r stays strict with margin = 0).
EPS = 1e-9
# Rounds of projection onto the most violated constraint (liveness candidate).
PROJECTION_ROUNDS = 6
# The least positive double (a subnormal): ``project``'s per-robot maximum starts there, so a
# violation >= it is one > 0.
_LEAST_POSITIVE = float(np.nextafter(0.0, 1.0))
_EMPTY_INDEX = np.zeros(0, dtype=np.intp)


def _norm(vectors: np.ndarray) -> np.ndarray:
    return norm_rows(vectors)


@dataclass(frozen=True)
class Constraints:
    """The convex sets C_i of every robot, stacked. A constraint bounds the reach disk
    D(x, beta(|u|)) of the next position x = q + u h when its ``reach`` is 1, the point x
    alone when it is 0.

    Attributes:
        disk_owner: (K,) robot of each disk constraint.
        disk_center: (K, 2) centres [m].
        disk_radius: (K,) radii [m]: |x - centre| + reach beta' <= radius.
        disk_reach: (K,) 1.0 or 0.0.
        plane_owner: (P,) robot of each half-plane constraint.
        plane_normal: (P, 2) unit normals.
        plane_offset: (P,) offsets [m]: normal . x + reach beta' <= offset.
        plane_reach: (P,) 1.0 or 0.0.
        hold: (N,) robots that must brake this tick.
        blocking_owner: (Q,) robots with a body or obstacle constraint (right-hand rule).
    """

    disk_owner: np.ndarray
    disk_center: np.ndarray
    disk_radius: np.ndarray
    plane_owner: np.ndarray
    plane_normal: np.ndarray
    plane_offset: np.ndarray
    hold: np.ndarray
    blocking_owner: np.ndarray = field(default_factory=lambda: _EMPTY_INDEX)
    disk_reach: np.ndarray | None = None
    plane_reach: np.ndarray | None = None

    def disk_reach_or_zero(self) -> np.ndarray:
        return np.zeros(self.disk_owner.shape[0]) if self.disk_reach is None else self.disk_reach

    def plane_reach_or_zero(self) -> np.ndarray:
        return np.zeros(self.plane_owner.shape[0]) if self.plane_reach is None else self.plane_reach


def unit(vectors: np.ndarray, norm: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Row norms and unit rows; a zero row gets the unit vector (1, 0). ``norm``: the row
    norms (``norm_rows(vectors)``) when the caller has them already."""
    norm = _norm(vectors) if norm is None else norm
    safe = np.where(norm > 0, norm, 1.0)
    unit = np.empty((norm.shape[0], 2))
    np.divide(vectors[:, 0], safe, out=unit[:, 0])
    np.divide(vectors[:, 1], safe, out=unit[:, 1])
    zero = (norm == 0).nonzero()[0]
    if zero.size:
        unit[zero] = (1.0, 0.0)
    return norm, unit


def rotate(step: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1]], axis=1)


def subset(sets: Constraints, robots: np.ndarray) -> Constraints:
    """The constraints of the robots with indices ``robots`` (sorted), renumbered 0..k-1."""
    n = sets.hold.shape[0]
    renumber = np.full(n, -1, dtype=np.intp)
    renumber[robots] = np.arange(robots.shape[0])
    disk_number = take_rows(renumber, sets.disk_owner)
    plane_number = take_rows(renumber, sets.plane_owner)
    blocking_number = take_rows(renumber, sets.blocking_owner)
    disk = (disk_number >= 0).nonzero()[0]
    plane = (plane_number >= 0).nonzero()[0]
    return Constraints(
        disk_owner=take_rows(disk_number, disk),
        disk_center=take_rows(sets.disk_center, disk),
        disk_radius=take_rows(sets.disk_radius, disk),
        disk_reach=take_rows(sets.disk_reach_or_zero(), disk),
        plane_owner=take_rows(plane_number, plane),
        plane_normal=take_rows(sets.plane_normal, plane),
        plane_offset=take_rows(sets.plane_offset, plane),
        plane_reach=take_rows(sets.plane_reach_or_zero(), plane),
        hold=take_rows(sets.hold, robots),
        blocking_owner=blocking_number[blocking_number >= 0],
    )


# ---------------------------------------------------------------- searching a segment


def _disk_interval(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row, the interval [lo, hi] of s in [0, 1] with |p0 + s p1| + b s <= a (a
    convex function of s, so an interval); lo > hi when there is none."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        return _disk_interval_quiet(p0, p1, a, b)


def _disk_interval_quiet(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``_disk_interval`` for callers that silence invalid, divide and overflow warnings already."""
    # |p1|^2 and |p0|^2: dot_rows less its trailing + 0.0 (a sum of two squares is never -0)
    p1_sq, p0_sq = squared_norm_rows(p1), squared_norm_rows(p0)
    f0 = np.sqrt(p0_sq) - a
    f1 = _norm(p0 + p1) + b - a
    qa = p1_sq - b * b
    qb = dot_rows(p0, p1) + a * b
    qc = p0_sq - a * a
    disc = qb * qb - qa * qc
    root = np.sqrt(np.maximum(disc, 0.0))
    t = -(qb + np.where(qb >= 0, root, -root))
    linear = np.abs(qa) <= 1e-12 * np.maximum(p1_sq + b * b, 1e-300)
    # both roots in one (2, M) array, tested together: row 0 the first,
    # np.where(linear, -qc / (2 qb), t / qa), row 1 the second, np.where(linear, first, qc / t)
    roots = np.empty((2, qa.shape[0]))
    first, second = roots
    np.divide(t, qa, out=first)
    np.copyto(first, -qc / (2.0 * qb), where=linear)
    np.divide(qc, t, out=second)
    np.copyto(second, first, where=linear)
    real = (disc >= 0) | linear
    floor = -1e-12 * (np.abs(a) + np.abs(b) + 1.0)
    # the roots s with a - b s >= 0 (|p0 + s p1| = a - b s needs it), in [0, 1] (so finite)
    valid = a - b * roots >= floor
    valid &= roots >= 0.0
    valid &= roots <= 1.0
    valid &= real
    low_root = np.minimum(*np.where(valid, roots, np.inf))  # np.minimum(first or inf, second or inf)
    high_root = np.maximum(*np.where(valid, roots, -np.inf))
    start_in, end_in = f0 <= 0, f1 <= 0
    lo = np.where(start_in, 0.0, np.minimum(low_root, np.where(end_in, 1.0, np.inf)))
    hi = np.where(end_in, 1.0, np.maximum(high_root, np.where(start_in, 0.0, -np.inf)))
    return lo, hi


def _plane_interval(f0: np.ndarray, f1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The interval of s in [0, 1] with (1 - s) f0 + s f1 <= 0; lo > hi when there is none."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return _plane_interval_quiet(f0, f1)


def _plane_interval_quiet(f0: np.ndarray, f1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``_plane_interval`` for callers that silence invalid and divide warnings already."""
    cross = f0 / (f0 - f1)
    start_in, end_in = f0 <= 0, f1 <= 0
    lo = np.where(start_in, 0.0, np.where(end_in, cross, np.inf))
    hi = np.where(end_in, 1.0, np.where(start_in, cross, -np.inf))
    return lo, hi


def segment_fraction(position: np.ndarray, start: np.ndarray, end: np.ndarray, sets: Constraints,
                     tick_s: float, max_accel: float) -> tuple[np.ndarray, np.ndarray]:
    """Along the commands u(s) = start + s (end - start), s in [0, 1], per robot: whether
    some s is provably inside every constraint (each tightened by EPS), and the largest such
    s. Returns ``(feasible (N,) bool, s (N,))``.

    |u(s)| <= sigma(s) = (1 - s)|start| + s |end|, and beta (convex, zero up to a h / 2) is
    bounded by its chord over the part of the segment where sigma exceeds a h / 2 (zero
    before): each constraint becomes |p0 + s p1| + b s <= a (disk) or linear in s (half-plane)
    on one or two pieces, closed form. Every constraint is convex in u, so the hull of the
    pieces' intervals is inside it too."""
    # One errstate for the whole search (its interval helpers' quiet versions inside).
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        return _segment_fraction_quiet(position, start, end, sets, tick_s, max_accel)


def _with_rows(arrays: tuple[np.ndarray, ...], extra: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Each array of ``arrays`` with the rows of its ``extra`` counterpart appended."""
    return tuple(np.concatenate([array, more]) for array, more in zip(arrays, extra))


def _segment_fraction_quiet(position: np.ndarray, start: np.ndarray, end: np.ndarray, sets: Constraints,
                            tick_s: float, max_accel: float) -> tuple[np.ndarray, np.ndarray]:
    n = position.shape[0]
    lo = np.zeros(n)
    hi = np.empty(n)
    hi.fill(1.0)
    # Both ends of every segment in one array each (the same values, elementwise, in half the
    # calls): commands (2, N, 2) [m/s], their speeds and reaches (2, N) [m/s, m], the next
    # points (2, N, 2) [m]; row 0 the start, row 1 the end.
    ends = np.empty((2, n, 2))
    ends[0] = start
    ends[1] = end
    squares = ends * ends
    speed = squares[:, :, 0] + squares[:, :, 1]
    np.sqrt(speed, out=speed)  # norm_rows of each end
    beta = braking_travel(speed, max_accel, tick_s)
    points = tick_s * ends
    points += position  # position + tick_s * end
    speed_start, speed_end, beta_start, beta_end = speed[0], speed[1], beta[0], beta[1]
    x_start, x_end = points[0], points[1]
    free = 0.5 * max_accel * tick_s if math.isfinite(max_accel) else math.inf  # beta = 0 up to this speed
    knee = np.where((speed_start < free) & (speed_end > free),
                    (free - speed_start) / np.where(speed_end > speed_start, speed_end - speed_start, 1.0), 0.0)
    split = knee > 0
    # After the knee: beta rises from 0 at the knee to beta_end at s = 1 (chord); without one,
    # the chord from beta_start to beta_end.
    slope = np.where(split, beta_end / np.where(split, 1.0 - knee, 1.0), beta_end - beta_start)
    offset = np.where(split, -slope * knee, beta_start)  # beta bound = offset + slope s
    # A constraint that holds at both ends holds along the whole segment (it is convex in u):
    # only the others are solved. A reach constraint whose segment has a knee is solved on
    # both pieces (beta = 0 before the knee), in the same batch (no copies when none has).
    if sets.disk_owner.size:
        reach_all = sets.disk_reach_or_zero()
        radius_all = sets.disk_radius - EPS
        o_all = sets.disk_owner
        # |x - centre| + reach beta - radius at both ends (2, K) (norm_rows of the offsets)
        offset_at_ends = points.take(o_all, axis=1)
        offset_at_ends -= sets.disk_center
        np.multiply(offset_at_ends, offset_at_ends, out=offset_at_ends)
        value = offset_at_ends[:, :, 0] + offset_at_ends[:, :, 1]
        np.sqrt(value, out=value)
        value += reach_all * beta.take(o_all, axis=1)
        value -= radius_all
        violated = value > 0
        active = np.logical_or(violated[0], violated[1]).nonzero()[0]
        if active.size:
            o, reach, radius = take_rows(o_all, active), take_rows(reach_all, active), take_rows(radius_all, active)
            start_o = take_rows(x_start, o)
            p0 = start_o - take_rows(sets.disk_center, active)
            p1 = take_rows(x_end, o) - start_o
            split_o, knee_o = take_rows(split, o), take_rows(knee, o)
            cut = (split_o & (reach > 0)).nonzero()[0]
            count = active.size
            pieces = (p0, p1, radius - reach * take_rows(offset, o), reach * take_rows(slope, o))
            if cut.size:  # the pieces before the knee, in the same batch (beta = 0 there)
                pieces = _with_rows(pieces, (take_rows(p0, cut), take_rows(p1, cut), take_rows(radius, cut),
                                             np.zeros(cut.size)))
            low, high = _disk_interval_quiet(*pieces)
            if cut.size:
                low, high, first_low, first_high = low[:count], high[:count], low[count:], high[count:]
            low = np.where(split_o, np.maximum(low, knee_o), low)
            if cut.size:
                first_high = np.minimum(first_high, take_rows(knee_o, cut))
                low[cut], high[cut] = _hull(first_low, first_high, take_rows(low, cut), take_rows(high, cut))
            np.maximum.at(lo, o, low)
            np.minimum.at(hi, o, high)
    if sets.plane_owner.size:
        reach_all = sets.plane_reach_or_zero()
        o_all = sets.plane_owner
        limit_all = sets.plane_offset - EPS
        # normal . x - limit at both ends (2, P) (dot_rows, its + 0.0 included)
        products = points.take(o_all, axis=1)
        np.multiply(sets.plane_normal, products, out=products)
        along = products[:, :, 0] + products[:, :, 1]
        along += 0.0
        along -= limit_all
        n0_all, n1_all = along[0], along[1]
        violated = along + reach_all * beta.take(o_all, axis=1) > 0
        active = np.logical_or(violated[0], violated[1]).nonzero()[0]
        if active.size:
            o, reach = take_rows(o_all, active), take_rows(reach_all, active)
            n0, n1 = take_rows(n0_all, active), take_rows(n1_all, active)
            offset_o, split_o, knee_o = take_rows(offset, o), take_rows(split, o), take_rows(knee, o)
            cut = (split_o & (reach > 0)).nonzero()[0]
            count = active.size
            pieces = (n0 + reach * offset_o, n1 + reach * (offset_o + take_rows(slope, o)))
            if cut.size:
                pieces = _with_rows(pieces, (take_rows(n0, cut), take_rows(n1, cut)))
            low, high = _plane_interval_quiet(*pieces)
            if cut.size:
                low, high, first_low, first_high = low[:count], high[:count], low[count:], high[count:]
            low = np.where(split_o, np.maximum(low, knee_o), low)
            if cut.size:
                first_high = np.minimum(first_high, take_rows(knee_o, cut))
                low[cut], high[cut] = _hull(first_low, first_high, take_rows(low, cut), take_rows(high, cut))
            np.maximum.at(lo, o, low)
            np.minimum.at(hi, o, high)
    feasible = lo <= hi
    # np.clip(hi, 0.0, 1.0) as its two comparisons (the same values, -0 and NaN included)
    return feasible, np.where(feasible, np.minimum(np.maximum(0.0, hi), 1.0), 0.0)


def _hull(low_a: np.ndarray, high_a: np.ndarray, low_b: np.ndarray, high_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The hull of two intervals each of which may be empty (low > high)."""
    empty_a, empty_b = low_a > high_a, low_b > high_b
    low = np.where(empty_a, low_b, np.where(empty_b, low_a, np.minimum(low_a, low_b)))
    high = np.where(empty_a, high_b, np.where(empty_b, high_a, np.maximum(high_a, high_b)))
    return low, high


def inside(position: np.ndarray, velocity: np.ndarray, sets: Constraints, tick_s: float,
           max_accel: float = math.inf, tolerance: float = 0.5 * EPS) -> np.ndarray:
    """(N,) True where robot i's command ``velocity`` satisfies every one of its constraints
    exactly (next point x = q + u h and exact reach beta(|u|)), each tightened by
    ``tolerance`` [m]."""
    n = position.shape[0]
    ok = np.ones(n, dtype=bool)
    points = position + tick_s * velocity
    beta = braking_travel(_norm(velocity), max_accel, tick_s)
    if sets.disk_owner.size:
        o = sets.disk_owner
        value = _norm(take_rows(points, o) - sets.disk_center) + sets.disk_reach_or_zero() * take_rows(beta, o)
        bad = (value > sets.disk_radius - tolerance) | (sets.disk_radius - tolerance < 0)
        ok[take_rows(o, bad.nonzero()[0])] = False
    if sets.plane_owner.size:
        o = sets.plane_owner
        value = dot_rows(sets.plane_normal, take_rows(points, o)) + sets.plane_reach_or_zero() * take_rows(beta, o)
        ok[take_rows(o, (value > sets.plane_offset - tolerance).nonzero()[0])] = False
    return ok


def project(points: np.ndarray, sets: Constraints, reach: np.ndarray | None = None,
            rounds: int = PROJECTION_ROUNDS) -> np.ndarray:
    """Approximate projection of each robot's point onto its C_i (constraints with reach
    tightened by ``reach`` (N,) [m]): ``rounds`` times, move it onto its most violated
    constraint (disk: radially; half-plane: along the normal), each tightened by 2 EPS. Not
    guaranteed inside: callers search the result's segment."""
    n = points.shape[0]
    k = sets.disk_owner.shape[0]
    owner = np.concatenate([sets.disk_owner, sets.plane_owner])
    if owner.size == 0:
        return points
    reach = np.zeros(n) if reach is None else reach
    disk_limit = (sets.disk_radius - sets.disk_reach_or_zero() * take_rows(reach, sets.disk_owner)) - 2 * EPS
    plane_limit = (sets.plane_offset - sets.plane_reach_or_zero() * take_rows(reach, sets.plane_owner)) - 2 * EPS
    y = points.copy()
    # Each round as the plain version (``_project_plain`` in tests/test_guard.py) in fewer
    # calls: the offsets of the disks and the half-planes' normals in one array (the unit
    # vector of the chosen constraint alone, divided by its length, 1.0 for a half-plane), the
    # squares and products written into arrays kept over the rounds, and the most violated
    # constraint found as the one >= a per-robot maximum that starts at the least positive
    # double (``_LEAST_POSITIVE``: >= it is > 0; the plain version's start at 0 and test > 0).
    offset = np.empty((owner.shape[0], 2))
    offset[k:] = sets.plane_normal
    squares = np.empty((k, 2))
    products = np.empty((owner.shape[0] - k, 2))
    length = np.empty(owner.shape[0])
    length.fill(1.0)
    violation = np.empty(owner.shape[0])
    disk_offset, disk_squares, disk_length = offset[:k], squares, length[:k]
    plane_violation = violation[k:]
    least_positive = np.empty(n)
    least_positive.fill(_LEAST_POSITIVE)
    none_picked = np.empty(n, dtype=np.intp)
    none_picked.fill(-1)
    for _ in range(rounds):
        at = y.take(owner, axis=0)  # each constraint's robot's point: disks first, then half-planes
        np.subtract(at[:k], sets.disk_center, out=disk_offset)
        np.multiply(disk_offset, disk_offset, out=disk_squares)
        np.add(disk_squares[:, 0], disk_squares[:, 1], out=disk_length)
        np.sqrt(disk_length, out=disk_length)
        np.subtract(disk_length, disk_limit, out=violation[:k])
        # normal . point - limit (dot_rows less its + 0.0: a -0 violation is not > 0 either way)
        np.multiply(sets.plane_normal, at[k:], out=products)
        np.add(products[:, 0], products[:, 1], out=plane_violation)
        plane_violation -= plane_limit
        worst = least_positive.copy()
        np.maximum.at(worst, owner, violation)
        candidates = (violation >= worst.take(owner)).nonzero()[0]
        if candidates.size == 0:
            break
        pick = none_picked.copy()  # np.full(n, -1) without its Python-level wrapper
        pick[owner.take(candidates)] = candidates  # one most violated constraint per robot: the last listed
        chosen = pick[pick >= 0]
        moved = owner.take(chosen)
        # disk: radially (``unit`` of its offset: (1, 0) at length 0), half-plane: along its normal
        chosen_length = length.take(chosen)
        toward = offset.take(chosen, axis=0) / np.where(chosen_length > 0, chosen_length, 1.0)[:, None]
        at_centre = (chosen_length == 0).nonzero()[0]
        if at_centre.size:
            toward[at_centre] = (1.0, 0.0)
        put_rows(y, moved, y.take(moved, axis=0) + (-violation.take(chosen))[:, None] * toward)
    return y


def with_accel_disk(sets: Constraints, position: np.ndarray, velocity: np.ndarray, tick_s: float,
                    max_accel: float) -> Constraints:
    """``sets`` plus each robot's acceleration disk |x - (q + v h)| <= a h^2 (the next points
    its commands can reach)."""
    if not math.isfinite(max_accel):
        return sets
    n = position.shape[0]
    robots = np.arange(n, dtype=np.intp)
    return Constraints(
        disk_owner=np.concatenate([sets.disk_owner, robots]),
        disk_center=np.concatenate([sets.disk_center, position + tick_s * velocity]),
        disk_radius=np.concatenate([sets.disk_radius, np.full(n, max_accel * tick_s ** 2)]),
        disk_reach=np.concatenate([sets.disk_reach_or_zero(), np.zeros(n)]),
        plane_owner=sets.plane_owner, plane_normal=sets.plane_normal, plane_offset=sets.plane_offset,
        plane_reach=sets.plane_reach, hold=sets.hold, blocking_owner=sets.blocking_owner,
    )


def tile(sets: Constraints, n: int, copies: int) -> Constraints:
    """``copies`` copies of the constraints of ``n`` robots, copy c for robots c n .. c n + n - 1."""
    def owners(owner: np.ndarray) -> np.ndarray:
        return (owner[None, :] + n * np.arange(copies)[:, None]).ravel()

    def rows(values: np.ndarray) -> np.ndarray:
        return np.tile(values, (copies,) + (1,) * (values.ndim - 1))

    return Constraints(
        disk_owner=owners(sets.disk_owner), disk_center=rows(sets.disk_center), disk_radius=rows(sets.disk_radius),
        disk_reach=rows(sets.disk_reach_or_zero()), plane_owner=owners(sets.plane_owner),
        plane_normal=rows(sets.plane_normal), plane_offset=rows(sets.plane_offset),
        plane_reach=rows(sets.plane_reach_or_zero()), hold=rows(sets.hold), blocking_owner=owners(sets.blocking_owner),
    )


def stack_copies(sets: Constraints, robots: np.ndarray, copies: int) -> Constraints:
    """``stack(sets, n, tile(subset(sets, robots), robots.size, copies))`` (n = the robots of
    ``sets``): the constraints of every robot, then ``copies`` copies of those of ``robots``
    (sorted), numbered from n on; one gather per field instead of three passes."""
    n, k = sets.hold.shape[0], robots.shape[0]
    renumber = np.full(n, -1, dtype=np.intp)
    renumber[robots] = np.arange(k)
    shift = (n + k * np.arange(copies))[:, None]

    def rows_and_owners(owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        number = take_rows(renumber, owner)
        rows = (number >= 0).nonzero()[0]
        copied = (take_rows(number, rows)[None, :] + shift).ravel()
        return np.concatenate([np.arange(owner.shape[0])] + [rows] * copies), np.concatenate([owner, copied])

    disk, disk_owner = rows_and_owners(sets.disk_owner)
    plane, plane_owner = rows_and_owners(sets.plane_owner)
    blocking_number = take_rows(renumber, sets.blocking_owner)
    blocking = blocking_number[blocking_number >= 0]
    return Constraints(
        disk_owner=disk_owner, disk_center=take_rows(sets.disk_center, disk),
        disk_radius=take_rows(sets.disk_radius, disk), disk_reach=take_rows(sets.disk_reach_or_zero(), disk),
        plane_owner=plane_owner, plane_normal=take_rows(sets.plane_normal, plane),
        plane_offset=take_rows(sets.plane_offset, plane), plane_reach=take_rows(sets.plane_reach_or_zero(), plane),
        hold=take_rows(sets.hold, np.concatenate([np.arange(n)] + [robots] * copies)),
        blocking_owner=np.concatenate([sets.blocking_owner, (blocking[None, :] + shift).ravel()]),
    )


def stack(first: Constraints, first_count: int, second: Constraints) -> Constraints:
    """The constraints of ``first``'s ``first_count`` robots followed by those of ``second``'s,
    numbered from ``first_count`` on."""
    def owners(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.concatenate([a, b + first_count])

    return Constraints(
        disk_owner=owners(first.disk_owner, second.disk_owner),
        disk_center=np.concatenate([first.disk_center, second.disk_center]),
        disk_radius=np.concatenate([first.disk_radius, second.disk_radius]),
        disk_reach=np.concatenate([first.disk_reach_or_zero(), second.disk_reach_or_zero()]),
        plane_owner=owners(first.plane_owner, second.plane_owner),
        plane_normal=np.concatenate([first.plane_normal, second.plane_normal]),
        plane_offset=np.concatenate([first.plane_offset, second.plane_offset]),
        plane_reach=np.concatenate([first.plane_reach_or_zero(), second.plane_reach_or_zero()]),
        hold=np.concatenate([first.hold, second.hold]),
        blocking_owner=owners(first.blocking_owner, second.blocking_owner),
    )
