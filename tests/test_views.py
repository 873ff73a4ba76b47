"""agent/views.py: one agent's views from its neighbours' states, and the obstacles it
considers (what ``agent.runtime`` hands the brain each tick)."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agent.views import obstacles_in_range, single_robot_views, views_from_states


def state(pos, links=(), vel=(0.0, 0.0)):
    return SimpleNamespace(pos=pos, vel=vel, links=tuple(links))


STATES = {"c": state((0.0, 3.0), ["a"], (0.1, 0.0)), "b": state((2.0, 0.0), vel=(0.0, -0.5)),
          "d": state((5.0, 5.0), ["a"])}
AGES = {"b": 0, "c": 2, "d": 1}


def test_views_from_states_carry_the_links_in_id_order_with_ages_and_handshakes():
    views = views_from_states(np.array([1.0, 1.0]), "a", {"c", "b"}, STATES, AGES,
                              np.zeros((0, 2)), np.zeros(0), with_bodies=False)
    assert views.robot_count == 1 and views.position.tolist() == [[1.0, 1.0]]
    assert views.link_owner.tolist() == [0, 0]
    assert views.link_position.tolist() == [[2.0, 0.0], [0.0, 3.0]]  # b, then c
    assert views.ages().tolist() == [0, 2]
    assert views.confirmed().tolist() == [False, True]  # c lists a, b does not
    assert views.link_velocity.tolist() == [[0.0, -0.5], [0.1, 0.0]]  # what their states said
    assert views.own_velocity().tolist() == [[0.0, 0.0]]  # none given: at rest
    assert views.body_position.shape == (0, 2) and views.body_owner.shape == (0,)


def test_every_robot_heard_is_a_body_with_bodies():
    views = views_from_states(np.zeros(2), "a", set(), STATES, AGES, np.zeros((0, 2)), np.zeros(0),
                              with_bodies=True)
    assert views.link_position.shape == (0, 2)
    assert views.body_position.tolist() == [[2.0, 0.0], [0.0, 3.0], [5.0, 5.0]]
    assert views.body_age_ticks.tolist() == [0, 2, 1] and views.body_owner.tolist() == [0, 0, 0]


def test_views_pass_the_obstacles_through():
    centers, radii = np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([0.5, 0.25])
    views = views_from_states(np.zeros(2), "a", {"b"}, STATES, AGES, centers, radii, with_bodies=False)
    assert views.obstacle_center.tolist() == centers.tolist() and views.obstacle_radius.tolist() == [0.5, 0.25]
    assert views.obstacle_owner.tolist() == [0, 0]


def test_single_robot_views_default_to_fresh_confirmed_links_and_no_bodies():
    views = single_robot_views([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]])
    assert views.ages().tolist() == [0, 0] and views.confirmed().tolist() == [True, True]
    assert views.obstacle_center.shape == (0, 2) and views.body_position.shape == (0, 2)
    assert views.body_age_ticks is None


def test_obstacles_in_range_adds_the_sensed_ones_and_keeps_those_whose_surface_is_near():
    known_centers, known_radii = np.array([[3.0, 0.0], [20.0, 0.0]]), np.array([0.5, 1.0])
    sensed = [((0.0, 2.0), 0.25)]
    centers, radii = obstacles_in_range(np.zeros(2), known_centers, known_radii, sensed, 2.6)
    assert centers.tolist() == [[3.0, 0.0], [0.0, 2.0]] and radii.tolist() == [0.5, 0.25]  # surfaces 2.5, 1.75
    centers, radii = obstacles_in_range(np.zeros(2), known_centers, known_radii, [], math.inf)
    assert centers.tolist() == known_centers.tolist() and radii.tolist() == [0.5, 1.0]
    centers, radii = obstacles_in_range(np.zeros(2), known_centers, known_radii, [], 2.5)
    assert centers.shape == (0, 2) and radii.shape == (0,)  # 2.5 is not nearer than 2.5
    empty = obstacles_in_range(np.zeros(2), np.zeros((0, 2)), np.zeros(0), [], 1.0)
    assert empty[0].shape == (0, 2)


@pytest.mark.parametrize("with_bodies", [False, True])
def test_views_from_states_equal_hand_built_views(with_bodies):
    from agent.views import LocalViews

    views = views_from_states(np.array([0.5, 0.5]), "a", {"b", "d"}, STATES, AGES,
                              np.array([[9.0, 9.0]]), np.array([1.0]), with_bodies=with_bodies,
                              velocity=np.array([0.3, -0.2]))
    ids = sorted(STATES) if with_bodies else []
    expected = LocalViews(
        position=np.array([[0.5, 0.5]]), link_owner=np.zeros(2, dtype=np.intp),
        link_position=np.array([[2.0, 0.0], [5.0, 5.0]]), link_age_ticks=np.array([0, 1]),
        link_confirmed=np.array([False, True]), obstacle_owner=np.zeros(1, dtype=np.intp),
        obstacle_center=np.array([[9.0, 9.0]]), obstacle_radius=np.array([1.0]),
        body_owner=np.zeros(len(ids), dtype=np.intp),
        body_position=np.array([STATES[j].pos for j in ids], dtype=float).reshape(-1, 2),
        body_age_ticks=np.array([AGES[j] for j in ids], dtype=np.int64),
        velocity=np.array([[0.3, -0.2]]), link_velocity=np.array([[0.0, -0.5], [0.0, 0.0]]),
        body_velocity=np.array([STATES[j].vel for j in ids], dtype=float).reshape(-1, 2))
    for name in vars(expected):
        got, want = getattr(views, name), getattr(expected, name)
        assert got.dtype.kind == want.dtype.kind and got.shape == want.shape and np.array_equal(got, want), name


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 300), st.integers(-6, 6))
def test_row_helpers_give_exactly_the_plain_numpy_values(seed, rows, exponent):
    """agent.views's row helpers are faster spellings of numpy expressions: bit for bit the
    same values (zeros, signs and all)."""
    from agent.views import dot_rows, norm_rows, scale_rows, squared_norm_rows, take_rows, where_rows

    rng = np.random.default_rng(seed)
    first = rng.normal(size=(rows, 2)) * 10.0 ** exponent
    second = rng.normal(size=(rows, 2))
    first[rng.random(rows) < 0.1] = 0.0
    factor = rng.normal(size=rows)
    mask = rng.random(rows) < 0.5
    index = rng.integers(0, max(rows, 1), size=2 * rows) if rows else np.zeros(0, dtype=np.intp)
    same = lambda a, b: a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()  # noqa: E731
    assert same(dot_rows(first, second), np.einsum("ij,ij->i", first, second))
    assert same(norm_rows(first), np.linalg.norm(first, axis=1))
    assert same(squared_norm_rows(first), np.einsum("ij,ij->i", first, first))
    signed = -first  # products of -0 and +0 (einsum's zero start turns a -0 sum into +0)
    assert same(dot_rows(signed, first), np.einsum("ij,ij->i", signed, first))
    wide = rng.normal(size=(rows, 4)) * 10.0 ** exponent  # columns of a wider array: strided rows
    assert same(norm_rows(wide[:, 1:3]), np.linalg.norm(wide[:, 1:3], axis=1))
    assert same(dot_rows(wide[:, ::2], second), np.einsum("ij,ij->i", wide[:, ::2], second))
    assert same(squared_norm_rows(wide[:, 2:]), np.einsum("ij,ij->i", wide[:, 2:], wide[:, 2:]))
    assert same(scale_rows(factor, first), factor[:, None] * first)
    assert same(where_rows(mask, first, second), np.where(mask[:, None], first, second))
    assert same(where_rows(mask, first, 0.0), np.where(mask[:, None], first, 0.0))
    assert same(where_rows(mask, -0.0, second), np.where(mask[:, None], -0.0, second))
    assert same(where_rows(mask, first[:, ::-1], second), np.where(mask[:, None], first[:, ::-1], second))
    if rows:
        assert same(take_rows(first, index), first[index])
        assert same(take_rows(factor, index), factor[index])


@given(st.integers(0, 2**32 - 1), st.integers(0, 300), st.integers(0, 40))
def test_put_rows_writes_exactly_what_fancy_assignment_writes(seed, rows, count):
    """agent.views.put_rows(target, index, values) is ``target[index] = values``, also for
    repeated indices (the last write wins) and for arrays it cannot view as 16-byte items."""
    from agent.views import put_rows

    rng = np.random.default_rng(seed)
    target = rng.normal(size=(rows, 2))
    target[rng.random(rows) < 0.1] = -0.0
    index = rng.integers(0, rows, size=count) if rows else np.zeros(0, dtype=np.intp)
    values = rng.normal(size=(index.shape[0], 2))
    for first, second in ((target.copy(), target.copy()), (target[:, ::-1].copy(order="F"), target[:, ::-1].copy(order="F"))):
        put_rows(first, index, values)
        second[index] = values
        assert first.tobytes() == second.tobytes()
    flat, plain = target[:, 0].copy(), target[:, 0].copy()
    put_rows(flat, index, values[:, 1])
    plain[index] = values[:, 1]
    assert flat.tobytes() == plain.tobytes()


def test_replaced_is_dataclasses_replace():
    """agent.views.replaced: the same new instance as dataclasses.replace, the original
    unchanged; unknown fields and dataclasses with __post_init__ go through replace."""
    from dataclasses import dataclass, replace

    from agent.views import LocalViews, replaced

    views = single_robot_views(np.array([1.0, 2.0]), np.array([[3.0, 4.0]]), velocity=np.array([0.5, 0.0]))
    moved = replaced(views, position=np.array([[0.0, 0.0]]))
    assert type(moved) is LocalViews
    assert moved.position.tolist() == [[0.0, 0.0]] and views.position.tolist() == [[1.0, 2.0]]
    assert moved.link_position is views.link_position and moved.velocity is views.velocity
    assert repr(moved) == repr(replace(views, position=np.array([[0.0, 0.0]])))
    with pytest.raises(TypeError):
        replaced(views, nonsense=1)

    @dataclass(frozen=True)
    class Checked:
        value: int

        def __post_init__(self) -> None:
            if self.value < 0:
                raise ValueError("negative")

    assert replaced(Checked(1), value=2) == Checked(2)
    with pytest.raises(ValueError):
        replaced(Checked(1), value=-1)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 120), st.integers(0, 3000), st.booleans())
def test_grouped_sums_are_bincount_bit_for_bit(seed, robots, edges, special):
    """agent.views.owner_groups: per-robot sums over owner-sorted edges by scipy's CSR product
    are np.bincount's, bit for bit (signed zeros, infinities and NaN included); unsorted or
    out-of-range owners and small edge sets get no groups (bincount)."""
    from agent.views import GROUPED_SUM_EDGES, owner_groups, segment_sum, segment_sum_scaled

    rng = np.random.default_rng(seed)
    owner = np.sort(rng.integers(0, robots, size=edges))
    values = rng.normal(size=edges) * 10.0 ** rng.integers(-300, 300, size=edges)
    vectors = rng.normal(size=(edges, 2))
    if special and edges:
        picks = rng.integers(0, edges, size=max(1, edges // 10))
        values[picks] = rng.choice([0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324], size=picks.size)
        vectors[picks, 0] = -0.0
    groups = owner_groups(owner, robots)
    assert (groups is None) == (edges < GROUPED_SUM_EDGES)
    same = lambda a, b: a.shape == b.shape and a.tobytes() == b.tobytes()  # noqa: E731
    with np.errstate(invalid="ignore"):  # inf * 0
        assert same(segment_sum(owner, values, robots, groups), np.bincount(owner, weights=values, minlength=robots))
        assert same(segment_sum(owner, vectors, robots, groups), segment_sum(owner, vectors, robots))
        assert same(segment_sum_scaled(owner, values, vectors, robots, groups),
                    segment_sum_scaled(owner, values, vectors, robots))
    if edges >= GROUPED_SUM_EDGES and robots > 1 and owner[0] != owner[-1]:
        assert owner_groups(owner[::-1].copy(), robots) is None
        assert owner_groups(owner, int(owner[-1])) is None


def test_views_keep_their_link_groups_and_views_with_other_links_make_their_own():
    from agent.views import LocalViews, replaced

    owner = np.repeat(np.arange(100), 8)
    views = LocalViews(position=np.zeros((100, 2)), link_owner=owner, link_position=np.zeros((800, 2)))
    groups = views.link_groups()
    assert groups is not None and views.link_groups() is groups
    assert replaced(views, position=np.ones((100, 2))).link_groups() is groups
    fewer = replaced(views, link_owner=owner[:600], link_position=np.zeros((600, 2)))
    assert fewer.link_groups() is not groups and fewer.link_groups().starts[-1] == 600


@given(st.integers(0, 2**32 - 1), st.integers(1, 80))
def test_rows_of_robots_from_groups_are_the_renumbered_nonzero(seed, robots):
    """OwnerGroups.rows_of: the edge rows of some robots, and their owners renumbered, as a
    renumbering of every owner and a nonzero over all edges give them."""
    from agent.views import GROUPED_SUM_EDGES, owner_groups

    rng = np.random.default_rng(seed)
    owner = np.sort(rng.integers(0, robots, size=GROUPED_SUM_EDGES + int(rng.integers(0, 500))))
    chosen = np.flatnonzero(rng.random(robots) < 0.3)
    rows, renumbered = owner_groups(owner, robots).rows_of(chosen)
    number = np.full(robots, -1, dtype=np.intp)
    number[chosen] = np.arange(chosen.size)
    expected = (number[owner] >= 0).nonzero()[0]
    assert rows.dtype == expected.dtype and np.array_equal(rows, expected)
    assert renumbered.dtype == np.intp and np.array_equal(renumbered, number[owner][expected])


@given(st.integers(0, 2**32 - 1), st.integers(1, 80), st.floats(0.0, 1.0))
def test_groups_of_kept_rows_are_the_groups_of_their_owners(seed, robots, share):
    """OwnerGroups.of_rows (what LocalViews.with_link_rows carries over): the groups of some
    edges alone are what owner_groups of their owners gives, and None below its threshold."""
    from agent.views import GROUPED_SUM_EDGES, LocalViews, owner_groups

    rng = np.random.default_rng(seed)
    owner = np.sort(rng.integers(0, robots, size=GROUPED_SUM_EDGES + int(rng.integers(0, 1500))))
    kept = np.flatnonzero(rng.random(owner.size) < share)
    carried = owner_groups(owner, robots).of_rows(kept)
    fresh = owner_groups(owner[kept], robots)
    assert (carried is None) == (fresh is None) == (kept.size < GROUPED_SUM_EDGES)
    if fresh is not None:
        assert carried.starts.dtype == fresh.starts.dtype and np.array_equal(carried.starts, fresh.starts)
        assert np.array_equal(carried.columns, fresh.columns) and np.array_equal(carried.ones, fresh.ones)
    views = LocalViews(position=np.zeros((robots, 2)), link_owner=owner, link_position=rng.normal(size=(owner.size, 2)))
    views.link_groups()
    fewer = views.with_link_rows(kept)
    assert np.array_equal(fewer.link_owner, owner[kept]) and np.array_equal(fewer.link_position, views.link_position[kept])
    groups = fewer.link_groups(compute=False)  # carried over, not recomputed
    assert (groups is None) == (fresh is None) and (fresh is None or np.array_equal(groups.starts, fresh.starts))
    full = LocalViews(position=views.position, link_owner=owner, link_position=views.link_position,
                      link_age_ticks=rng.integers(0, 3, owner.size), link_confirmed=rng.random(owner.size) < 0.5,
                      link_velocity=rng.normal(size=(owner.size, 2)))
    full.link_groups()
    lean = full.with_link_rows(kept, owners_and_positions_only=True)  # the fast law's kept links
    assert np.array_equal(lean.link_owner, owner[kept]) and np.array_equal(lean.link_position, full.link_position[kept])
    assert lean.link_age_ticks is None and lean.link_confirmed is None and lean.link_velocity is None
    kept_groups = lean.link_groups(compute=False)
    assert (kept_groups is None) == (fresh is None) and (fresh is None or np.array_equal(kept_groups.starts, fresh.starts))
    every = full.with_link_rows(kept)
    assert np.array_equal(every.link_age_ticks, full.link_age_ticks[kept])
    assert np.array_equal(every.link_confirmed, full.link_confirmed[kept])
    assert np.array_equal(every.link_velocity, full.link_velocity[kept])
    bare = views.with_link_rows(kept, with_groups=False)  # the guard's binding links: no groups carried
    assert np.array_equal(bare.link_owner, owner[kept]) and bare.link_groups(compute=False) is None
    again = bare.link_groups()  # computed when asked after all
    assert (again is None) == (fresh is None) and (fresh is None or np.array_equal(again.starts, fresh.starts))


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 30), st.booleans())
def test_own_speed_is_norm_rows_of_the_views_velocity_kept_with_it(seed, robots, given_velocity):
    """LocalViews.own_speed: bit for bit norm_rows(own_velocity()) (zeros without a velocity),
    read only, the same array when asked again, and recomputed for views made by ``replaced``
    with another velocity or another number of robots (kept through a replace of the links)."""
    from agent.views import LocalViews, norm_rows, replaced

    rng = np.random.default_rng(seed)
    velocity = rng.normal(size=(robots, 2)) * rng.choice([0.0, 1e-200, 1.0, 1e150], size=(robots, 1))
    velocity[rng.random((robots, 2)) < 0.1] = -0.0
    views = LocalViews(position=rng.normal(size=(robots, 2)), velocity=velocity if given_velocity else None)
    speed = views.own_speed()
    expected = norm_rows(views.own_velocity())
    assert speed.dtype == expected.dtype and speed.tobytes() == expected.tobytes() and not speed.flags.writeable
    assert views.own_speed() is speed
    assert replaced(views, link_owner=np.zeros(0, dtype=np.intp)).own_speed() is speed
    other = 2.0 * rng.normal(size=(robots, 2))
    assert replaced(views, velocity=other).own_speed().tobytes() == norm_rows(other).tobytes()
    half = velocity[: robots // 2] if given_velocity else None
    fewer = replaced(views, position=views.position[: robots // 2], velocity=half)
    assert fewer.own_speed().tobytes() == norm_rows(fewer.own_velocity()).tobytes()


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 50), st.integers(0, 200), st.sampled_from(["f8", "f8x2", "i8", "b1"]),
       st.booleans())
def test_gather_rows_is_take_rows_for_indices_in_range(seed, size, count, kind, negative):
    """agent.views.gather_rows (numpy's wrap mode) gives the very rows, dtype and shape of
    take_rows (the default raise mode) for every index in -len..len-1: 1-D and (E, 2) values,
    float, int and bool, empty values and indices, negative entries."""
    from agent.views import gather_rows, take_rows

    rng = np.random.default_rng(seed)
    shape = (size, 2) if kind == "f8x2" else (size,)
    values = {"f8": rng.normal(size=shape), "f8x2": rng.normal(size=shape),
              "i8": rng.integers(-5, 5, size=shape), "b1": rng.random(shape) < 0.5}[kind]
    if size == 0:
        count = 0
    index = rng.integers(-size if negative else 0, max(size, 1), size=count).astype(np.intp)
    got, expected = gather_rows(values, index), take_rows(values, index)
    assert got.dtype == expected.dtype and got.shape == expected.shape and got.tobytes() == expected.tobytes()
