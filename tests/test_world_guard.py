"""Simulator paths that exist for the guard: body views, the link handshake, staleness
bookkeeping, and the done-when numbers of issue 3 on the paper9 variants (simulated time,
not wall time)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agent.brain import ControllerSettings
from agent.scenario import load_scenario
from sim.metrics import MetricsRecorder
from sim.world import World, WorldConfig, deliver_states, initial_state, local_views, transition, world_from_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def _config(**overrides) -> WorldConfig:
    settings = dict(law="fast", guard=True, comm_range=4.0, hysteresis=0.05, max_speed=1.0, tick_s=0.1)
    settings.update(overrides.pop("settings", {}))
    return WorldConfig(
        settings=ControllerSettings(**settings),
        obstacle_centers=overrides.pop("centers", np.zeros((0, 2))),
        obstacle_radii=overrides.pop("radii", np.zeros(0)),
        sensing_range=math.inf,
        **overrides,
    )


def test_body_views_cover_every_pair_in_range_and_nothing_else():
    q = np.array([[0.0, 0.0], [1.0, 0.0], [4.5, 0.0], [10.0, 0.0]])
    state = initial_state(q, np.zeros(4), comm_range=4.0, bodies=True)
    pairs = set(zip(state.body_owner.tolist(), state.body_other.tolist()))
    assert pairs == {(0, 1), (1, 0), (1, 2), (2, 1)}
    np.testing.assert_allclose(state.body_known_position, q[state.body_other])
    views = local_views(state, _config(settings={"robot_radius": 0.25}))
    assert views.body_owner.shape == (4,)
    # Point robots: no body tracking at all.
    assert initial_state(q, np.zeros(4), comm_range=4.0).body_owner.size == 0


def test_one_draw_per_message_serves_link_and_body_views():
    q = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    state = initial_state(q, np.zeros(3), comm_range=4.0, bodies=True)
    moved = state.__class__(**{**state.__dict__, "position": q + 0.05})
    delivered = deliver_states(moved, packet_loss=0.5, rng=np.random.default_rng(1))
    keys = delivered.body_owner * 3 + delivered.body_other
    for e, (i, j) in enumerate(zip(delivered.edge_owner, delivered.edge_other)):
        b = int(np.nonzero(keys == i * 3 + j)[0][0])
        assert delivered.edge_age_ticks[e] == delivered.body_age_ticks[b]
        np.testing.assert_allclose(delivered.edge_known_position[e], delivered.body_known_position[b])
    assert set(delivered.body_age_ticks.tolist()) <= {0, 1}
    assert 0 < delivered.body_age_ticks.sum() < delivered.body_age_ticks.size  # some lost, some not


def test_lost_states_age_and_received_states_are_fresh():
    q = np.array([[0.0, 0.0], [3.0, 0.0]])
    world = World(_config(packet_loss=0.6), q, np.zeros(2), seed=4)
    ages = []
    for _ in range(40):
        world.step()
        state = world.state
        ages.append(state.edge_age_ticks.copy())
        fresh = state.edge_age_ticks == 0
    ages = np.array(ages)
    assert ages.max() >= 2  # staleness accumulates over consecutive losses
    # An age grows by exactly one per tick or resets to 0.
    step = np.diff(ages, axis=0)
    assert np.all((step == 1) | (ages[1:] == 0))
    assert fresh.dtype == bool


def test_new_link_starts_unconfirmed_and_is_confirmed_by_first_received_state():
    # Robots 0 and 2 start out of range and come together through robot 1.
    q = np.array([[0.0, 0.0], [3.5, 0.0], [5.25, 3.03]])  # 0-2 not linked at t = 0
    config = _config(settings={"guard": True}, packet_loss=0.0)
    state = initial_state(q, np.zeros(3), comm_range=4.0)
    assert np.all(state.edge_confirmed)
    rng = np.random.default_rng(0)
    seen_unconfirmed = False
    for _ in range(60):
        before = {tuple(p) for p in state.links.tolist()}
        state, _ = transition(state, config, rng)
        after = {tuple(p) for p in state.links.tolist()}
        if after - before:
            new = after - before
            for e, (i, j) in enumerate(zip(state.edge_owner, state.edge_other)):
                if (min(i, j), max(i, j)) in new:
                    assert not state.edge_confirmed[e]
                    seen_unconfirmed = True
            # The next delivery (no loss) confirms it.
            state_next, _ = transition(state, config, rng)
            assert np.all(state_next.edge_confirmed)
            break
    assert seen_unconfirmed


def test_handshake_waits_for_a_received_state_under_loss():
    q = np.array([[0.0, 0.0], [3.5, 0.0], [5.25, 3.03]])  # 0-2 not linked at t = 0
    config = _config(packet_loss=0.9)
    state = initial_state(q, np.zeros(3), comm_range=4.0)
    rng = np.random.default_rng(3)
    for _ in range(400):
        state, _ = transition(state, config, rng)
        if not np.all(state.edge_confirmed):
            break
    assert not np.all(state.edge_confirmed)
    unconfirmed = ~state.edge_confirmed
    confirmations = 0
    # Confirmation only ever comes with a fresh (age 0) state; the link set is unchanged here.
    for _ in range(50):
        state, _ = transition(state, config, rng)
        assert state.edge_owner.shape == unconfirmed.shape
        newly = state.edge_confirmed & unconfirmed
        assert np.all(state.edge_age_ticks[newly] == 0)
        confirmations += int(newly.sum())
        unconfirmed &= ~state.edge_confirmed
    assert confirmations > 0


def _run(path: Path) -> dict:
    scenario = load_scenario(path)
    world = world_from_scenario(scenario)
    centers, radii = scenario.obstacle_arrays()
    recorder = MetricsRecorder(
        scenario.name, len(scenario.robots), scenario.swarm.comm_range, scenario.swarm.robot_radius,
        scenario.swarm.rendezvous_radius, centers, radii,
    )

    def observe(state, info) -> bool:  # noqa: ANN001
        recorder.observe(state.time_s, state.position, info.links_before, np.linalg.norm(info.velocity, axis=1))
        return recorder.converged

    world.run(int(scenario.sim.duration / scenario.sim.dt), observe)
    return recorder.result(0.0)


def test_paper9_guarded_fast_law_agrees_in_under_20_s_with_every_link():
    result = _run(SCENARIOS / "paper9-fast.toml")
    assert result["converged"] and result["rendezvous_time_s"] < 20.0
    assert result["links_broken"] == 0 and result["connected_throughout"]
    assert result["min_obstacle_clearance_m"] > 0
    assert result["max_speed_mps"] <= 1.0 + 1e-12


def test_paper9_with_30_percent_loss_agrees_in_under_3x_its_loss_free_time():
    loss_free = _run(SCENARIOS / "paper9-fast.toml")["rendezvous_time_s"]
    lossy = _run(SCENARIOS / "paper9-loss30.toml")
    assert lossy["converged"] and lossy["rendezvous_time_s"] < 3 * loss_free
    assert lossy["links_broken"] == 0


def test_paper9_bodies_reach_a_cluster_within_1_m_without_collision():
    scenario = load_scenario(SCENARIOS / "paper9-bodies.toml")
    assert scenario.swarm.robot_radius == 0.25 and scenario.swarm.rendezvous_radius == 1.0
    result = _run(SCENARIOS / "paper9-bodies.toml")
    assert result["converged"] and result["final_spread_m"] <= 1.0
    assert result["min_robot_gap_m"] > 0
    assert result["links_broken"] == 0 and result["min_obstacle_clearance_m"] > 0


@pytest.mark.parametrize("law", ["paper", "fast", "ji-egerstedt", "consensus"])
def test_guarded_bodies_with_loss_never_collide(law):
    rng = np.random.default_rng(11)
    q = np.array([[x, y] for x in range(4) for y in range(3)], dtype=float) * 0.8 + rng.uniform(-0.1, 0.1, (12, 2))
    config = _config(settings={"law": law, "robot_radius": 0.25, "tick_s": 0.3, "gain": 5.0}, packet_loss=0.5)
    world = World(config, q, np.zeros(12), seed=2)
    for _ in range(100):
        world.step()
        d = np.linalg.norm(world.state.position[:, None] - world.state.position[None], axis=2)
        np.fill_diagonal(d, np.inf)
        assert d.min() > 0.5


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 60))
def test_edges_merged_for_a_link_change_equal_edges_rebuilt_from_the_links(seed, robot_count):
    """sim.world: the directed-edge arrays after a link change, merged from what changed,
    are those rebuilt from the new link set (knowledge of kept links carried over, new links
    fresh and unconfirmed)."""
    from sim.world import _merged_edges, _rekey_edges

    rng = np.random.default_rng(seed)
    positions = rng.uniform(0, 4.0 * np.sqrt(robot_count), size=(robot_count, 2))
    state = initial_state(positions, np.zeros(robot_count), comm_range=4.0)
    state = deliver_states(state.__class__(**{**state.__dict__, "position": positions + 0.1,
                                              "velocity": rng.normal(size=(robot_count, 2))}), 0.5, rng)
    state = state.__class__(**{**state.__dict__, "edge_confirmed": rng.random(state.edge_owner.shape[0]) < 0.5})
    links = {tuple(pair) for pair in state.links.tolist()}
    removed = sorted(pair for pair in links if rng.random() < 0.3)
    candidates = [(i, j) for i in range(robot_count) for j in range(i + 1, robot_count) if (i, j) not in links]
    added = sorted(pair for pair in candidates if rng.random() < 0.05)
    new_links = np.array(sorted((links - set(removed)) | set(added)), dtype=np.intp).reshape(-1, 2)
    as_array = lambda pairs: np.array(pairs, dtype=np.intp).reshape(-1, 2)  # noqa: E731
    rebuilt = _rekey_edges(state, new_links)
    merged = _merged_edges(state, new_links, as_array(removed), as_array(added))
    assert merged is not None
    for name in ("links", "edge_owner", "edge_other", "edge_known_position", "edge_known_velocity",
                 "edge_age_ticks", "edge_confirmed"):
        np.testing.assert_array_equal(getattr(merged, name), getattr(rebuilt, name), err_msg=name)
        assert getattr(merged, name).dtype == getattr(rebuilt, name).dtype, name


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 80), st.floats(0.0, 1.0))
def test_delivered_link_knowledge_is_the_row_wise_select(seed, robot_count, packet_loss):
    """sim.world.deliver_states: the link knowledge after delivery (fresh rows copied over,
    lost ones kept and one tick older) is bit for bit the row-wise select it replaces."""
    from agent.views import take_rows, where_rows

    rng = np.random.default_rng(seed)
    positions = rng.uniform(0, 3.0 * np.sqrt(robot_count), size=(robot_count, 2))
    state = initial_state(positions, np.zeros(robot_count), comm_range=4.0)
    edges = state.edge_owner.shape[0]
    state = state.__class__(**{**state.__dict__, "position": positions + rng.normal(size=(robot_count, 2)),
                               "velocity": rng.normal(size=(robot_count, 2)),
                               "edge_known_velocity": rng.normal(size=(edges, 2)),
                               "edge_age_ticks": rng.integers(0, 5, size=edges)})
    received = np.random.default_rng(seed).random(edges) >= packet_loss
    delivered = deliver_states(state, packet_loss, np.random.default_rng(seed))
    expected = {
        "edge_known_position": where_rows(received, take_rows(state.position, state.edge_other), state.edge_known_position),
        "edge_known_velocity": where_rows(received, take_rows(state.velocity, state.edge_other), state.edge_known_velocity),
        "edge_age_ticks": np.where(received, 0, state.edge_age_ticks + 1),
        "edge_confirmed": state.edge_confirmed | received,
    }
    for name, value in expected.items():
        got = getattr(delivered, name)
        assert got.dtype == value.dtype and got.shape == value.shape and got.tobytes() == value.tobytes(), name


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 60), st.booleans(), st.booleans())
def test_edge_starts_kept_through_merges_are_the_searched_starts(seed, robot_count, removals, seeded):
    """sim.world: the edge starts a state keeps through ``_merged_edges`` (links added only)
    are where each robot's edges start in the merged ``edge_owner`` (np.searchsorted), and
    views built from a state give the link groups ``agent.views.owner_groups`` computes; a
    merge with removals or of a state without starts keeps none."""
    from agent.views import owner_groups
    from sim.world import _merged_edges, edge_starts

    rng = np.random.default_rng(seed)
    positions = rng.uniform(0, 2.0 * np.sqrt(robot_count), size=(robot_count, 2))
    state = initial_state(positions, np.zeros(robot_count), comm_range=4.0)
    starts = (state.edge_owner, np.searchsorted(state.edge_owner, np.arange(robot_count + 1)).astype(np.int64))
    state = state.__class__(**{**state.__dict__, "edge_starts": starts if seeded else None})
    links = {tuple(pair) for pair in state.links.tolist()}
    removed = sorted(pair for pair in links if removals and rng.random() < 0.2)
    candidates = [(i, j) for i in range(robot_count) for j in range(i + 1, robot_count) if (i, j) not in links]
    added = sorted(pair for pair in candidates if rng.random() < rng.choice([0.02, 0.3, 1.0]))
    new_links = np.array(sorted((links - set(removed)) | set(added)), dtype=np.intp).reshape(-1, 2)
    as_array = lambda pairs: np.array(pairs, dtype=np.intp).reshape(-1, 2)  # noqa: E731
    merged = _merged_edges(state, new_links, as_array(removed), as_array(added))
    expected = np.searchsorted(merged.edge_owner, np.arange(robot_count + 1))
    if seeded and not removed:
        owner, kept = merged.edge_starts
        assert owner is merged.edge_owner and kept.dtype == np.int64 and np.array_equal(kept, expected)
    else:
        assert merged.edge_starts is None
    merged = merged.__class__(**{**merged.__dict__, "edge_starts": edge_starts(merged)})
    views = local_views(merged, _config())
    groups, fresh = views.link_groups(compute=False), owner_groups(merged.edge_owner, robot_count)
    assert (groups is None) == (fresh is None)
    assert fresh is None or (np.array_equal(groups.starts, fresh.starts) and groups.starts.dtype == fresh.starts.dtype)


def test_a_guarded_run_keeps_its_edge_starts_from_step_to_step():
    """sim.world.transition: with many links the starts are searched once and then carried
    through every merge (the chain unbroken), equal to the searched ones at every step."""
    rng = np.random.default_rng(3)
    positions = rng.uniform(0, 12.0, size=(120, 2))
    world = World(_config(packet_loss=0.1), positions, np.zeros(120), seed=2)
    owners = []
    for _ in range(30):
        world.step()
        s = world.state
        assert s.edge_starts is not None and s.edge_starts[0] is s.edge_owner
        assert np.array_equal(s.edge_starts[1], np.searchsorted(s.edge_owner, np.arange(121)))
        owners.append(s.edge_starts[0].shape[0])
    assert owners[-1] > owners[0] and owners[0] >= 512  # links were added, and groups sum them


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 60), st.integers(0, 8), st.sampled_from([0.5, 3.0, math.inf]))
def test_perceived_obstacles_are_the_robot_by_obstacle_distances_below_the_range(seed, robots, obstacles, sensing):
    """sim.world.perceived_obstacles (distances laid out obstacle by robot): the (owner,
    obstacle) pairs, robot by robot, of np.nonzero on the (N, M) distances minus radii."""
    from sim.world import perceived_obstacles

    rng = np.random.default_rng(seed)
    position = rng.uniform(-5, 5, size=(robots, 2))
    centers, radii = rng.uniform(-5, 5, size=(obstacles, 2)), rng.uniform(0, 2, size=obstacles)
    if robots and obstacles:  # a robot exactly at the range from an obstacle's surface
        position[0] = centers[0] + np.array([radii[0] + (sensing if math.isfinite(sensing) else 1.0), 0.0])
    owner, obstacle = perceived_obstacles(position, centers, radii, sensing)
    if not obstacles:
        assert owner.size == obstacle.size == 0
        return
    if not math.isfinite(sensing):
        expected = np.nonzero(np.ones((robots, obstacles), dtype=bool))
    else:
        across = position[:, 0, None] - centers[None, :, 0]
        along = position[:, 1, None] - centers[None, :, 1]
        expected = np.nonzero(np.sqrt(across * across + along * along) - radii[None, :] < sensing)
    assert np.array_equal(owner, expected[0]) and np.array_equal(obstacle, expected[1])
    assert owner.dtype.kind == obstacle.dtype.kind == "i"
