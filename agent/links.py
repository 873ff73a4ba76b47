"""The information graph with hysteresis, eqs. (3)-(4) as corrected in paper/NOTES.md.

- A link that does not exist is created only when d_ij < r - omega.
- A link that exists is kept while d_ij < r.
- At t = 0 every pair with d_ij < r is linked.
So the link set only grows in normal operation; a link is lost when it stretches to r
(counted as broken) or, in the runtime, when a neighbour is declared dead.

Robots that cannot stop at once (the guard's acceleration limit, agent/guard.py) can still
travel beta_i and beta_j (``agent.control.braking_travel``) after their step; a new link is
then created only when d_ij + beta_i + beta_j < r - omega, so the guard's invariant
Psi_ij = d_ij + beta_i + beta_j < r holds from the link's first tick (with beta = 0, eq. (3)).

Pure functions: the simulator keeps links as an (E, 2) array of index pairs (i < j); an
agent keeps a set of neighbour ids. Both decide with ``link_kept``. The simulator's update
(``update_links``) takes its candidate pairs from a ``PairTable`` it keeps from tick to tick
(every pair within r + 0.4 r, rebuilt once a robot has moved 0.45 of that skin) instead of a
KD-tree query every tick; ``update_pairs`` is the same rule with a fresh query.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from agent.views import gather_rows, norm_rows, replaced, take_rows

# Below this many robots, pairs come from a dense distance matrix; above it, from a KD-tree.
# Agents see few robots and so never load scipy (about 35 MB of resident memory).
DENSE_PAIR_LIMIT = 256


def link_kept(distance: np.ndarray, linked: np.ndarray, comm_range: float, hysteresis: float) -> np.ndarray:
    """sigma_ij after this tick, elementwise (eq. (3) corrected): kept while d < r if linked,
    created only when d < r - omega otherwise. ``distance`` in metres."""
    distance = np.asarray(distance, dtype=float)
    return np.where(linked, distance < comm_range, distance < comm_range - hysteresis)


def _pair_keys(pairs: np.ndarray, robot_count: int) -> np.ndarray:
    return pairs[:, 0].astype(np.int64) * robot_count + pairs[:, 1]


def pairs_within(positions: np.ndarray, radius: float) -> np.ndarray:
    """(P, 2) index pairs i < j with |q_i - q_j| < radius (KD-tree, not all pairs)."""
    robot_count = positions.shape[0]
    if robot_count < 2 or radius <= 0:
        return np.zeros((0, 2), dtype=np.intp)
    if robot_count <= DENSE_PAIR_LIMIT:
        first, second = np.triu_indices(robot_count, k=1)
        distance = np.linalg.norm(positions[first] - positions[second], axis=1)
        close = distance < radius
        return np.stack([first[close], second[close]], axis=1).astype(np.intp)
    from scipy.spatial import cKDTree  # only big swarms (the simulator) need it

    # query_pairs includes distance == radius; the hysteresis rule is strict.
    pairs = cKDTree(positions).query_pairs(np.nextafter(radius, 0.0), output_type="ndarray")
    if not pairs.size:
        return np.zeros((0, 2), dtype=np.intp)
    if not np.all(pairs[:, 0] < pairs[:, 1]):  # scipy documents i < j: sort only if not
        pairs = np.sort(pairs, axis=1)
    return pairs.astype(np.intp, copy=False)


def initial_pairs(positions: np.ndarray, comm_range: float) -> np.ndarray:
    """Links at t = 0: every pair closer than r, as a sorted (E, 2) array (i < j)."""
    pairs = pairs_within(positions, comm_range)
    order = np.argsort(_pair_keys(pairs, positions.shape[0]), kind="stable")
    return pairs[order]


def _pair_distance(positions: np.ndarray, pairs: np.ndarray, first: np.ndarray | None = None,
                   second: np.ndarray | None = None) -> np.ndarray:
    """(P,) |q_i - q_j| [m] of each pair (i, j) of ``pairs`` (P, 2); ``first``/``second``: the
    columns i and j as contiguous (P,) arrays when the caller keeps them (a take along a
    strided index column copies the index first)."""
    offset = gather_rows(positions, pairs[:, 0] if first is None else first)
    offset -= gather_rows(positions, pairs[:, 1] if second is None else second)  # q_i - q_j, in place
    return norm_rows(offset)


def update_pairs(
    pairs: np.ndarray, positions: np.ndarray, comm_range: float, hysteresis: float,
    reach: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One tick of eq. (3) for the whole graph; ``reach`` (N,) [m]: each robot's braking
    travel beta_i (module docstring; None: 0).

    Returns ``(links, broken)``: the sorted (E', 2) links after this tick and the (b, 2) links
    that stretched to d >= r (lost, and counted by the metrics).
    """
    robot_count = positions.shape[0]
    kept_mask = _pair_distance(positions, pairs) < comm_range
    kept, broken = pairs[kept_mask], pairs[~kept_mask]
    candidates = pairs_within(positions, comm_range - hysteresis)
    if reach is not None and candidates.size and np.any(reach > 0):
        gap = _pair_distance(positions, candidates)
        candidates = candidates[gap + reach[candidates[:, 0]] + reach[candidates[:, 1]] < comm_range - hysteresis]
    # The kept links are sorted; only candidates not among them are new (usually few).
    kept_keys = _pair_keys(kept, robot_count)
    candidate_keys = _pair_keys(candidates, robot_count)
    if kept_keys.size:
        slot = np.minimum(np.searchsorted(kept_keys, candidate_keys), kept_keys.size - 1)
        candidate_keys = candidate_keys[kept_keys[slot] != candidate_keys]
    if candidate_keys.size == 0:
        return kept, broken
    keys = np.sort(np.concatenate([kept_keys, candidate_keys]))
    links = np.stack([keys // robot_count, keys % robot_count], axis=1).astype(np.intp)
    return links, broken


@dataclass(frozen=True)
class PairTable:
    """The simulator's candidate pairs (a Verlet list): every pair i < j closer than
    ``radius`` [m] at the ``anchor`` (N, 2) positions [m], key-sorted: ``pairs`` (T, 2),
    ``keys`` (T,) = i N + j. While no robot has moved ``skin`` / 2 [m] from its anchor it
    holds every pair closer than radius - skin (the two ends moved less than skin together).
    ``links`` (E, 2): the link array it was last updated with, ``link_rows`` (E,) their rows.
    ``first``, ``second`` (T,): the columns of ``pairs`` as contiguous arrays (None: not kept)."""

    pairs: np.ndarray
    keys: np.ndarray
    anchor: np.ndarray
    radius: float
    skin: float
    links: np.ndarray | None = None
    link_rows: np.ndarray | None = None
    first: np.ndarray | None = None
    second: np.ndarray | None = None


@dataclass(frozen=True)
class LinkUpdate:
    """One tick of eq. (3) (``update_links``): the sorted (E', 2) ``links`` after it (the
    very array passed in when nothing changed), the (b, 2) ``broken`` links (d >= r), the
    (a, 2) ``added`` links (sorted), and the pair table for the next tick."""

    links: np.ndarray
    broken: np.ndarray
    added: np.ndarray
    table: PairTable


#: The simulator's pair table reaches this fraction of r beyond r: it is rebuilt (one KD-tree)
#: once a robot has moved TABLE_REBUILD of that since the last build (every 8 ticks or more at
#: 1 m/s, 0.1 s ticks, r = 4 m). A wider skin means fewer rebuilds but more pairs to measure
#: every tick: 0.4 was the fastest at 99, 1000 and 10 000 robots of bench/sim_scale.py (0.25:
#: 20-25 % more time in the link update; 0.5 about the same at 1000, slower at 10 000).
TABLE_SKIN_FRACTION = 0.4
#: ... a little under half the skin, so round-off in the distances never matters.
TABLE_REBUILD = 0.45


def pair_table(positions: np.ndarray, comm_range: float) -> PairTable:
    """A fresh ``PairTable`` at ``positions`` (N, 2) [m] for links of range ``comm_range`` [m]."""
    skin = TABLE_SKIN_FRACTION * comm_range
    robot_count = positions.shape[0]
    keys = np.sort(_pair_keys(pairs_within(positions, comm_range + skin), robot_count))
    first = np.floor_divide(keys, robot_count).astype(np.intp, copy=False)  # (keys // N, keys % N): keys >= 0
    second = np.subtract(keys, first * robot_count).astype(np.intp, copy=False)
    pairs = np.empty((keys.shape[0], 2), dtype=np.intp)
    pairs[:, 0] = first
    pairs[:, 1] = second
    return PairTable(pairs=pairs, keys=keys, anchor=positions.copy(), radius=comm_range + skin, skin=skin,
                     first=first, second=second)


def _table_serves(table: PairTable | None, positions: np.ndarray, comm_range: float) -> bool:
    if table is None or table.anchor.shape != positions.shape \
            or table.radius != comm_range + TABLE_SKIN_FRACTION * comm_range:
        return False
    return bool(positions.shape[0] == 0 or np.max(norm_rows(positions - table.anchor)) < TABLE_REBUILD * table.skin)


def update_links(
    pairs: np.ndarray, positions: np.ndarray, comm_range: float, hysteresis: float,
    reach: np.ndarray | None = None, table: PairTable | None = None,
) -> LinkUpdate:
    """``update_pairs`` for key-sorted ``pairs`` (E, 2), with what changed, its new pairs
    taken from a ``PairTable`` (rebuilt when ``table`` is None or no longer covers every
    pair in range) instead of a KD-tree query every tick. The same rule: a link is kept while
    d < r; a pair not linked becomes one when d (+ beta_i + beta_j with ``reach``) < r - omega
    (strict in the distances computed here; ``pairs_within`` decides d < r - omega up to the
    KD-tree's own round-off)."""
    robot_count = positions.shape[0]
    if not _table_serves(table, positions, comm_range):
        table = pair_table(positions, comm_range)
    table_distance = _pair_distance(positions, table.pairs, table.first, table.second)
    if table.links is pairs:
        rows = table.link_rows
        kept_mask = gather_rows(table_distance, rows) < comm_range  # the same distances as _pair_distance's
    else:
        kept_mask = _pair_distance(positions, pairs) < comm_range
        link_keys = _pair_keys(pairs, robot_count)
        slot = np.minimum(np.searchsorted(table.keys, link_keys), max(table.keys.size - 1, 0))
        found = table.keys[slot] == link_keys if table.keys.size else np.zeros(link_keys.shape[0], dtype=bool)
        if np.any(kept_mask & ~found):  # a link in range the table lacks: not built for these links
            table = pair_table(positions, comm_range)
            table_distance = _pair_distance(positions, table.pairs, table.first, table.second)
            slot = np.minimum(np.searchsorted(table.keys, link_keys), max(table.keys.size - 1, 0))
        rows = slot  # rows of the kept links are exact; the others are dropped below
    all_kept = bool(kept_mask.all())
    kept_rows = rows if all_kept else rows[kept_mask]
    linked = np.zeros(table.keys.shape[0], dtype=bool)
    linked[kept_rows] = True
    # candidates as update_pairs's: d < r - omega, then (with reach) d + beta_i + beta_j < r - omega
    limit = comm_range - hysteresis
    near = (table_distance < limit).nonzero()[0]
    new_rows = near[~gather_rows(linked, near)]
    if reach is not None and new_rows.size and np.any(reach > 0):
        new_pairs = take_rows(table.pairs, new_rows)
        gap = take_rows(table_distance, new_rows) + take_rows(reach, new_pairs[:, 0]) + take_rows(reach, new_pairs[:, 1])
        new_rows = new_rows[gap < limit]
    broken = pairs[:0] if all_kept else take_rows(pairs, (~kept_mask).nonzero()[0])
    if new_rows.size == 0 and broken.shape[0] == 0:
        return LinkUpdate(pairs, broken, table.pairs[:0], replaced(table, links=pairs, link_rows=rows))
    # both sorted and disjoint: their union in order is the rows marked in ``linked``
    if new_rows.size:
        linked[new_rows] = True
        link_rows = linked.nonzero()[0]
    else:
        link_rows = kept_rows
    links = gather_rows(table.pairs, link_rows)
    return LinkUpdate(links, broken, take_rows(table.pairs, new_rows), replaced(table, links=links, link_rows=link_rows))


def next_link_set(
    own_position: np.ndarray,
    links: frozenset[str],
    neighbour_positions: Mapping[str, np.ndarray],
    comm_range: float,
    hysteresis: float,
    first_tick: bool = False,
    reach: float = 0.0,
    neighbour_reach: Mapping[str, float] | None = None,
) -> tuple[frozenset[str], frozenset[str]]:
    """One robot's links after this tick, from the neighbours' positions it knows.

    ``reach`` [m]: this robot's braking travel, ``neighbour_reach``: the neighbours' (module
    docstring; default 0). A linked neighbour whose position is unknown this tick stays linked
    (staleness and death are the runtime's decisions). Returns ``(links, broken)``.
    """
    if not neighbour_positions:
        return frozenset(links), frozenset()
    names = list(neighbour_positions)
    positions = np.array([neighbour_positions[name] for name in names], dtype=float).reshape(-1, 2)
    distance = np.hypot(*(positions - np.asarray(own_position, dtype=float).reshape(1, 2)).T)
    linked = np.array([name in links for name in names], dtype=bool)
    if reach > 0 or neighbour_reach:
        # a new link is judged on its reach (kept links on their distance: reach only adds to new ones)
        extra = reach + np.array([(neighbour_reach or {}).get(name, 0.0) for name in names], dtype=float)
        distance = np.where(linked, distance, distance + extra)
    kept = link_kept(distance, linked, comm_range, 0.0 if first_tick else hysteresis)
    next_links = set(links)
    broken: set[str] = set()
    for name, is_linked, is_kept in zip(names, linked.tolist(), kept.tolist()):
        if is_kept:
            next_links.add(name)
        elif is_linked:
            next_links.discard(name)
            broken.add(name)
    return frozenset(next_links), frozenset(broken)


def is_connected(pairs: np.ndarray, robot_count: int) -> bool:
    """True if the undirected graph on ``robot_count`` nodes with edges ``pairs`` is connected."""
    if robot_count <= 1:
        return True
    if pairs.shape[0] < robot_count - 1:
        return False
    # Minimum-label propagation with pointer jumping: every node ends with the smallest
    # index of its component, in O(E log N) vectorised passes.
    first, second = pairs[:, 0], pairs[:, 1]
    labels = np.arange(robot_count)
    while True:
        updated = labels.copy()
        np.minimum.at(updated, first, labels[second])
        np.minimum.at(updated, second, labels[first])
        updated = updated[updated]
        if np.array_equal(updated, labels):
            return bool(np.all(labels == 0))
        labels = updated


def robots_to_follow(
    own_position: np.ndarray,
    known: Mapping[str, tuple[np.ndarray, float]],
    unknown: Iterable[str],
    links: frozenset[str],
    followed: frozenset[str],
    reach_range_m: float,
    max_speed_mps: float,
    update_period_s: float,
) -> frozenset[str]:
    """The robots whose state one robot must hear every tick: those that could come within
    ``reach_range_m`` (the communication range r, or a body's reach if larger) before it next
    learns where they are. The others it follows by their beacons only.

    :param known: robot id -> (last known position [m], its age [s]).
    :param unknown: robots alive or expected whose position was never heard: followed.
    :param links: linked neighbours: always followed.
    :param followed: the robots followed now (they stay until clearly out of reach).
    :param update_period_s: longest time until a new position of every robot arrives if
        nothing is lost (beacon period plus delivery and subscription set-up).

    Robot j, last seen ``age`` s ago at distance d, can be within r of this robot before
    the next update only if d < r + V (age + 2 T): both move at most V, j for ``age + T``
    and this robot for ``T``.
    A lost beacon ages the position, which widens the reach: a silent robot is followed.
    Once followed, a robot stays until d >= reach + V T (hysteresis against churn).
    """
    own = np.asarray(own_position, dtype=float).reshape(2)
    chosen = set(links) | set(unknown)
    if not known:
        return frozenset(chosen)
    travel_m = max_speed_mps * update_period_s
    robots = list(known)  # one pass over arrays: an agent calls this twice a tick for every robot it knows
    positions = np.array([known[robot][0] for robot in robots], dtype=float).reshape(-1, 2)
    ages_s = np.array([known[robot][1] for robot in robots], dtype=float)
    reach_m = (reach_range_m + max_speed_mps * np.maximum(ages_s, 0.0) + 2.0 * travel_m
               + travel_m * np.array([robot in followed for robot in robots], dtype=float))
    distance_m = np.hypot(positions[:, 0] - own[0], positions[:, 1] - own[1])
    chosen.update(robot for robot, inside in zip(robots, (distance_m < reach_m).tolist()) if inside)
    return frozenset(chosen)


SEND_MARGIN_PERIODS = 2.5
"""How many update periods of travel the send rule (``robots_to_send_to``) adds, against the
follow rule's 1: enough that a robot sends its states every tick to every robot that may
follow it (see there)."""


def robots_to_send_to(
    own_position: np.ndarray,
    known: Mapping[str, tuple[np.ndarray, float]],
    unknown: Iterable[str],
    links: frozenset[str],
    linked_to_me: Iterable[str],
    not_seen_moving: Iterable[str],
    sent_to: frozenset[str],
    reach_range_m: float,
    max_speed_mps: float,
    update_period_s: float,
) -> frozenset[str]:
    """The robots one robot sends its state to every tick (the others get it on its beacon
    ticks): a superset of the robots that follow it (``robots_to_follow`` run by each of
    them), judged from this robot's own knowledge only.

    :param known: robot id -> (its last known position [m], that position's age [s]).
    :param unknown: robots alive or expected whose position this robot never heard.
    :param links: this robot's linked neighbours.
    :param linked_to_me: robots whose latest state lists this robot among its links.
    :param not_seen_moving: robots not seen moving yet (no state of their session with a
        non-zero velocity): before its first move a robot follows every robot.
    :param sent_to: the robots sent to now (they stay until clearly out of reach).

    Robot j follows this robot i when d_j < r + V (a_j + 2 T) (+ V T once followed), with d_j
    the distance from j to where j last heard of i, a_j that knowledge's age, T the update
    period. i moved at most V a_j since, so the true distance D < r + V (2 a_j + 3 T), and
    i's distance to where it last heard of j, of age a_i, is d_i <= D + V a_i. While nothing
    is lost j hears i at least every T (i's beacons), a_j <= T, so d_i < r + V (a_i + 5 T):
    that is ``robots_to_follow`` with an update period of ``SEND_MARGIN_PERIODS`` = 2.5 T.
    Robots i knows nothing of, robots not yet seen moving, linked robots and robots that
    list i among their links are always sent to. When beacons are lost j's knowledge ages
    and its reach widens beyond this margin: j then hears i at the beacon rate until i's own
    rule, from j's fresh states, takes it in (j sends to i every tick, as it follows i).
    """
    chosen = robots_to_follow(
        own_position, known, unknown, links, sent_to, reach_range_m, max_speed_mps,
        SEND_MARGIN_PERIODS * update_period_s)
    return chosen | frozenset(linked_to_me) | frozenset(not_seen_moving)
