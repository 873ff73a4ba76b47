"""Obstacle geometry of the ``fast`` law (agent/laws/fast.py): where a robot heads when its
target lies behind or inside obstacles. Pure numpy over a batch of robots; no Law here.

- ``leave_obstacles``: a target inside an (inflated) obstacle is moved out of it along the
  swarm's common direction ``EXIT_DIRECTION`` (all robots share the frame their states are
  in), so robots whose targets fall in one obstacle (a ring round it) all head for the same
  side of it instead of pressing round it from every side;
- ``detour``: if obstacles nearer than the target cover the direction to it, the robot heads
  along the edge of the angular shadow they cast together (tangent-bug), on the side that
  turns it less; a near tie (within ``TIE_RAD``) goes to the right, so a robot exactly
  behind an obstacle, or two robots on either side of one, do not hesitate between sides.
  Where the target comes into view the tangent meets the direction to it: no jump.
"""
from __future__ import annotations

import math

import numpy as np

from agent.views import (OwnerGroups, divide_rows, dot_rows, norm_rows, put_rows, segment_sum, segment_sum_scaled,
                         take_rows, where_rows)

#: The common direction a target inside an obstacle leaves it by (unit; any fixed direction
#: off the scene axes would do).
EXIT_DIRECTION = np.array([math.cos(1.1), math.sin(1.1)])
#: Two detour sides whose turns differ by less than this [rad] count as a tie: turn right.
TIE_RAD = 0.05
#: A detour heads this far outside the tangent of the shadow [rad].
DETOUR_PAD_RAD = 0.05
#: Rounds of merging overlapping shadows (walls of many disks).
MERGE_ROUNDS = 8


def _segment_max(owner: np.ndarray, values: np.ndarray, n: int, initial: float) -> np.ndarray:
    result = np.full(n, initial)
    np.maximum.at(result, owner, values)
    return result


def _segment_min(owner: np.ndarray, values: np.ndarray, n: int, initial: float) -> np.ndarray:
    result = np.full(n, initial)
    np.minimum.at(result, owner, values)
    return result


def leave_obstacles(target: np.ndarray, owner: np.ndarray, centre: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """``target`` (N, 2) [m] moved out of every disk (``owner`` (M,), ``centre`` (M, 2),
    ``radius`` (M,) [m]) that contains it, along EXIT_DIRECTION (a few rounds, for disks
    that overlap)."""
    if owner.size == 0:
        return target
    n = target.shape[0]
    point = target.copy()
    g = EXIT_DIRECTION
    for _ in range(MERGE_ROUNDS):
        offset = centre - take_rows(point, owner)
        along = offset @ g
        offset_sq = dot_rows(offset, offset)
        inside = offset_sq < radius * radius
        if not inside.any():
            break
        # the far crossing of the line point + s g with the circle
        exit_s = along + np.sqrt(np.maximum(along * along - (offset_sq - radius * radius), 0.0))
        step = _segment_max(owner[inside], exit_s[inside] + 1e-6, n, 0.0)
        point = point + step[:, None] * g
    return point


def detour(position: np.ndarray, target: np.ndarray, owner: np.ndarray, centre: np.ndarray,
           radius: np.ndarray) -> np.ndarray:
    """The unit direction (N, 2) each robot heads in toward ``target`` (N, 2) [m] round the
    disks (``owner`` (M,), ``centre`` (M, 2), ``radius`` (M,) [m], inflated by the caller)
    that lie nearer than the target and cover its direction; zero where the target is the
    robot's position."""
    n = position.shape[0]
    offset = target - position
    distance = norm_rows(offset)
    direction = where_rows(distance > 0, divide_rows(offset, np.maximum(distance, 1e-300)), 0.0)
    if owner.size == 0:
        return direction
    # The robots that see an obstacle (a few of a swarm), numbered 0..K-1 in index order: only
    # they can be blocked; the others head straight for their targets. Their shadows are
    # merged in arrays of K, not N (elementwise the same values: arctan2, cos and sin give an
    # element the same bits in any array).
    seen = np.zeros(n, dtype=bool)
    seen[owner] = True
    robots = seen.nonzero()[0]
    count = robots.shape[0]
    number = np.empty(n, dtype=np.intp)
    number[robots] = np.arange(count)
    local = take_rows(number, owner)  # each sighting's robot among the K
    robot_offset = take_rows(offset, robots)
    robot_distance = take_rows(distance, robots)
    heading = np.arctan2(robot_offset[:, 1], robot_offset[:, 0])
    towards = centre - take_rows(position, owner)
    far = norm_rows(towards)
    half = np.arcsin(np.clip(radius / np.maximum(far, 1e-300), 0.0, 1.0))  # half-width of the shadow
    middle = np.angle(np.exp(1j * (np.arctan2(towards[:, 1], towards[:, 0]) - take_rows(heading, local))))
    low, high = middle - half, middle + half
    front = (far - radius < take_rows(robot_distance, local)) & (np.abs(middle) < 0.5 * np.pi + half)
    lo = np.zeros(count)
    hi = np.zeros(count)
    for _ in range(MERGE_ROUNDS):
        touching = front & (low <= hi[local]) & (high >= lo[local])
        new_lo = np.minimum(lo, _segment_min(local[touching], low[touching], count, 0.0))
        new_hi = np.maximum(hi, _segment_max(local[touching], high[touching], count, 0.0))
        if np.array_equal(new_lo, lo) and np.array_equal(new_hi, hi):
            break
        lo, hi = new_lo, new_hi
    blocked = ((lo < 0) & (hi > 0) & (robot_distance > 0)).nonzero()[0]
    if not blocked.size:
        return direction
    # the turned heading of the blocked robots alone (elementwise: the values of all robots' rows)
    lo, hi = take_rows(lo, blocked), take_rows(hi, blocked)
    left = hi < -lo - TIE_RAD  # turning left is clearly shorter
    turn = np.where(left, hi + DETOUR_PAD_RAD, lo - DETOUR_PAD_RAD)
    angle = take_rows(heading, blocked) + turn
    put_rows(direction, take_rows(robots, blocked), np.stack([np.cos(angle), np.sin(angle)], axis=1))
    return direction


def weighted_centroid(owner: np.ndarray, weight: np.ndarray, points: np.ndarray, n: int,
                      groups: OwnerGroups | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(centroid (N, 2), total weight (N,)) of each robot's ``points`` (E, 2) weighted by
    ``weight`` (E,); the centroid is 0 for a robot with no weight. ``groups``: ``owner``'s
    (``agent.views.owner_groups``), for faster sums."""
    total = segment_sum(owner, weight, n, groups)
    moment = segment_sum_scaled(owner, weight, points, n, groups)
    return divide_rows(moment, np.maximum(total, 1e-300)), total
