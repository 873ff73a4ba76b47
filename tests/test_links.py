"""Information graph with hysteresis (agent/links.py), eq. (3) as corrected in NOTES.md."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from agent.links import (_pair_distance, initial_pairs, is_connected, link_kept, next_link_set, pair_table,
                         robots_to_follow, robots_to_send_to, update_links, update_pairs)

RANGE, HYSTERESIS = 4.0, 0.1


def test_existing_link_is_kept_inside_the_hysteresis_band():
    assert link_kept(3.95, True, RANGE, HYSTERESIS)
    assert not link_kept(4.0, True, RANGE, HYSTERESIS)


def test_new_link_needs_distance_below_range_minus_hysteresis():
    assert not link_kept(3.95, False, RANGE, HYSTERESIS)
    assert link_kept(3.89, False, RANGE, HYSTERESIS)


def test_initial_links_are_all_pairs_inside_range():
    positions = np.array([[0.0, 0.0], [3.95, 0.0], [8.0, 0.0]])
    assert initial_pairs(positions, RANGE).tolist() == [[0, 1]]


def test_update_reports_stretched_links_as_broken_and_adds_close_pairs():
    links = np.array([[0, 1]])
    positions = np.array([[0.0, 0.0], [4.2, 0.0], [-0.5, 0.0]])
    new_links, broken = update_pairs(links, positions, RANGE, HYSTERESIS)
    assert broken.tolist() == [[0, 1]]
    assert new_links.tolist() == [[0, 2]]


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 40))
def test_pair_update_matches_the_elementwise_rule(seed, robot_count):
    rng = np.random.default_rng(seed)
    before = rng.uniform(0, 10, size=(robot_count, 2))
    links = initial_pairs(before, RANGE)
    after = before + rng.normal(0, 0.5, size=before.shape)
    new_links, broken = update_pairs(links, after, RANGE, HYSTERESIS)
    linked_before = {tuple(pair) for pair in links.tolist()}
    expected = set()
    for i in range(robot_count):
        for j in range(i + 1, robot_count):
            distance = np.linalg.norm(after[i] - after[j])
            if link_kept(distance, (i, j) in linked_before, RANGE, HYSTERESIS):
                expected.add((i, j))
    assert {tuple(pair) for pair in new_links.tolist()} == expected
    assert {tuple(pair) for pair in broken.tolist()} == {p for p in linked_before if p not in expected}


def test_one_robot_link_set_follows_the_same_rule():
    links, broken = next_link_set(
        np.zeros(2), frozenset({"a", "b"}), {"a": np.array([3.95, 0]), "b": np.array([4.1, 0]), "c": np.array([3.95, 0])},
        RANGE, HYSTERESIS,
    )
    assert links == {"a"} and broken == {"b"}
    first, _ = next_link_set(np.zeros(2), frozenset(), {"c": np.array([3.95, 0])}, RANGE, HYSTERESIS, first_tick=True)
    assert first == {"c"}


def test_connectivity():
    assert is_connected(np.array([[0, 1], [1, 2]]), 3)
    assert not is_connected(np.array([[0, 1]]), 3)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_kd_tree_and_dense_pair_search_agree(seed):
    from agent.links import DENSE_PAIR_LIMIT, pairs_within

    rng = np.random.default_rng(seed)
    positions = rng.uniform(0, 40, size=(DENSE_PAIR_LIMIT + 50, 2))
    tree_pairs = {tuple(p) for p in pairs_within(positions, RANGE).tolist()}
    dense_small = set()
    for first in range(positions.shape[0]):
        distance = np.linalg.norm(positions[first + 1:] - positions[first], axis=1)
        dense_small.update((first, first + 1 + int(k)) for k in np.nonzero(distance < RANGE)[0])
    assert tree_pairs == dense_small


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 60), st.floats(0.0, 0.2))
def test_connectivity_matches_scipy(seed, robot_count, density):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(seed)
    first, second = np.triu_indices(robot_count, k=1)
    keep = rng.random(first.shape[0]) < density
    pairs = np.stack([first[keep], second[keep]], axis=1)
    graph = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(robot_count, robot_count))
    expected = connected_components(graph, directed=False)[0] == 1
    assert is_connected(pairs, robot_count) == expected


@settings(max_examples=2000, deadline=None)
@given(
    own=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
    other=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
    age_s=st.floats(0.0, 5.0),
    speed_mps=st.floats(0.01, 2.0),
    # the other robot's motion since it was seen, and both robots' motion until the next update
    drift=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
    own_velocity=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
    other_velocity=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
    followed=st.booleans(),
)
def test_a_robot_not_followed_cannot_come_within_range_before_the_next_update(
        own, other, age_s, speed_mps, drift, own_velocity, other_velocity, followed):
    comm_range, update_s = 4.0, 1.2

    def capped(vector, limit):  # a direction of length <= limit
        vector = np.asarray(vector, dtype=float) * limit
        norm = np.linalg.norm(vector)
        return vector if norm <= limit else vector * (limit / norm)

    chosen = robots_to_follow(np.array(own), {"j": (np.array(other), age_s)}, unknown=[], links=frozenset(),
                              followed=frozenset({"j"}) if followed else frozenset(),
                              reach_range_m=comm_range, max_speed_mps=speed_mps, update_period_s=update_s)
    if "j" in chosen:
        return
    # j is now anywhere within V age of where it was seen; until the next update (beacon,
    # delivery and subscription set-up) both move at most V: they never get within r.
    now_other = np.array(other) + capped(drift, 1.0) * speed_mps * age_s
    for fraction in np.linspace(0.0, 1.0, 11):
        t = fraction * update_s
        a = np.array(own) + capped(own_velocity, 1.0) * speed_mps * t
        b = now_other + capped(other_velocity, 1.0) * speed_mps * t
        assert np.linalg.norm(a - b) >= comm_range - 1e-9


vectors = st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))


@settings(max_examples=300, deadline=None)
@given(
    own_now=st.tuples(st.floats(-10, 10), st.floats(-10, 10)),
    other_now=st.tuples(st.floats(-10, 10), st.floats(-10, 10)),
    own_drift=vectors, other_drift=vectors,
    age_mine_s=st.floats(0.0, 3.0), age_theirs_fraction=st.floats(0.0, 1.0),
    speed_mps=st.floats(0.05, 2.0), followed_by_j=st.booleans(), sent_before=st.booleans(),
)
def test_a_robot_sends_to_every_robot_that_may_follow_it(
        own_now, other_now, own_drift, other_drift, age_mine_s, age_theirs_fraction, speed_mps,
        followed_by_j, sent_before):
    """Robot i's send rule, from i's knowledge of j, covers j's follow rule, from j's knowledge
    of i, when j heard of i within one update period (i's beacons): both robots move at
    most V, so each one's last known position is within V * its age of where it is now."""
    comm_range, update_s = 4.0, 1.2

    def moved_by(vector, limit):  # a displacement of length <= limit
        vector = np.asarray(vector, dtype=float)
        norm = float(np.linalg.norm(vector))
        return vector * limit if norm <= 1.0 else vector * (limit / norm)

    own, other = np.array(own_now), np.array(other_now)
    age_theirs_s = age_theirs_fraction * update_s
    other_as_i_knows = other + moved_by(other_drift, speed_mps * age_mine_s)
    own_as_j_knows = own + moved_by(own_drift, speed_mps * age_theirs_s)
    common = dict(reach_range_m=comm_range, max_speed_mps=speed_mps, update_period_s=update_s)
    j_follows_i = "i" in robots_to_follow(other, {"i": (own_as_j_knows, age_theirs_s)}, unknown=[],
                                          links=frozenset(), followed=frozenset({"i"}) if followed_by_j else frozenset(),
                                          **common)
    i_sends_to_j = "j" in robots_to_send_to(own, {"j": (other_as_i_knows, age_mine_s)}, unknown=[], links=frozenset(),
                                            linked_to_me=[], not_seen_moving=[],
                                            sent_to=frozenset({"j"}) if sent_before else frozenset(), **common)
    assert i_sends_to_j or not j_follows_i


def test_the_send_margin_is_tight_at_the_worst_case():
    """j heard of i a whole update period ago and i has since moved away by V T; i's last
    news of j is V a_i old and j has moved away from it: the largest d_i for which j still
    follows i is r + V (a_i + 5 T), and i sends to j just inside it."""
    r, speed, update_s, age_mine_s = 4.0, 1.0, 1.2, 0.3
    common = dict(reach_range_m=r, max_speed_mps=speed, update_period_s=update_s)
    distance_j_sees = r + speed * update_s + 3 * speed * update_s - 1e-6  # just inside j's followed reach
    own_as_j_knows, other = np.array([0.0, 0.0]), np.array([distance_j_sees, 0.0])
    assert "i" in robots_to_follow(other, {"i": (own_as_j_knows, update_s)}, unknown=[], links=frozenset(),
                                   followed=frozenset({"i"}), **common)
    own = own_as_j_knows - [speed * update_s, 0.0]  # i moved away since
    other_as_i_knows = other + [speed * age_mine_s, 0.0]  # and j moved away from where i last heard of it
    chosen = robots_to_send_to(own, {"j": (other_as_i_knows, age_mine_s)}, unknown=[], links=frozenset(),
                               linked_to_me=[], not_seen_moving=[], sent_to=frozenset(), **common)
    assert chosen == {"j"}


def test_the_send_rule_always_includes_links_robots_linking_to_it_unknown_ones_and_those_not_seen_moving():
    far = {name: (np.array([50.0, 0.0]), 0.0) for name in ("linked", "linker", "still", "gone")}
    chosen = robots_to_send_to(np.zeros(2), far, unknown=["ghost"], links=frozenset({"linked"}), linked_to_me=["linker"],
                               not_seen_moving=["still"], sent_to=frozenset(), reach_range_m=4.0, max_speed_mps=1.0,
                               update_period_s=1.2)
    assert chosen == {"linked", "linker", "still", "ghost"}  # gone: far, moving, unlinked


def test_links_and_robots_never_heard_are_always_followed_and_followed_ones_stay_a_while():
    own = np.zeros(2)
    common = dict(reach_range_m=4.0, max_speed_mps=1.0, update_period_s=1.2)
    far = {"linked": (np.array([30.0, 0.0]), 0.0), "edge": (np.array([6.6, 0.0]), 0.0)}
    assert robots_to_follow(own, far, unknown=["ghost"], links=frozenset({"linked"}), followed=frozenset(),
                            **common) == {"linked", "ghost"}  # edge: 6.6 m >= 4 + 2 * 1.2
    # once followed, edge stays until 4 + 3 * 1.2 = 7.6 m
    assert "edge" in robots_to_follow(own, far, unknown=[], links=frozenset(), followed=frozenset({"edge"}), **common)
    far["edge"] = (np.array([7.7, 0.0]), 0.0)
    assert "edge" not in robots_to_follow(own, far, unknown=[], links=frozenset(), followed=frozenset({"edge"}), **common)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([2, 5, 20, 60, 300]), st.floats(0.0, 0.6), st.booleans())
def test_link_update_from_the_pair_table_matches_update_pairs(seed, robot_count, step_m, with_reach):
    """update_links (the simulator's, candidates from a kept PairTable) gives update_pairs's
    links and broken links every tick, says which links it added, and passes the very link
    array back when nothing changed; the table is rebuilt when robots move too far."""
    rng = np.random.default_rng(seed)
    side = 4.0 * np.sqrt(np.pi * robot_count / 6.0)
    positions = rng.uniform(0, side, size=(robot_count, 2))
    links = initial_pairs(positions, RANGE)
    table = None
    for _ in range(8):
        positions = positions + rng.normal(0, step_m, size=positions.shape)
        reach = rng.uniform(0, 0.2, robot_count) if with_reach else None
        expected_links, expected_broken = update_pairs(links, positions, RANGE, HYSTERESIS, reach)
        update = update_links(links, positions, RANGE, HYSTERESIS, reach, table)
        assert update.links.tolist() == expected_links.tolist()
        assert update.broken.tolist() == expected_broken.tolist()
        before = {tuple(pair) for pair in links.tolist()}
        added = sorted(pair for pair in map(tuple, expected_links.tolist()) if pair not in before)
        assert [tuple(pair) for pair in update.added.tolist()] == added
        if not update.added.size and not update.broken.size:
            assert update.links is links
        links, table = update.links, update.table


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([2, 5, 40, 300]))
def test_pair_distances_from_the_table_s_columns_are_the_plain_norms(seed, robot_count):
    """The pair table keeps its pairs' columns contiguous (``first``, ``second``) and
    _pair_distance subtracts in place: bit for bit np.linalg.norm(q_i - q_j), with and
    without the columns (coincident robots included)."""
    rng = np.random.default_rng(seed)
    side = 4.0 * np.sqrt(np.pi * robot_count / 6.0)
    positions = rng.uniform(0, side, size=(robot_count, 2))
    positions[rng.random(robot_count) < 0.1] = positions[0]
    table = pair_table(positions, RANGE)
    assert table.first.flags.c_contiguous and table.second.flags.c_contiguous
    assert np.array_equal(table.first, table.pairs[:, 0]) and np.array_equal(table.second, table.pairs[:, 1])
    moved = positions + rng.normal(0, 0.3, size=positions.shape)
    plain = np.linalg.norm(moved[table.pairs[:, 0]] - moved[table.pairs[:, 1]], axis=1)
    assert _pair_distance(moved, table.pairs, table.first, table.second).tobytes() == plain.tobytes()
    assert _pair_distance(moved, table.pairs).tobytes() == plain.tobytes()
