"""The control-law registry (agent/laws/__init__.py): laws are found by name through the
``tether.law`` entry-point group, in their declared order; every law is capped; an unknown
name is an error that lists the known ones, in code and in files; a law declared by another
module (as a plugin package would) is accepted by the files, run by the brain and the bench."""
from __future__ import annotations

from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agent import laws
from agent.brain import ControllerSettings, decide
from agent.errors import InputError
from agent.laws import Law, LawInputs, law_named, law_names, law_velocity
from agent.scenario import parse_scenario
from agent.views import single_robot_views

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
INPUTS = LawInputs(comm_range=4.0, k=3.0, gain=50.0, max_speed=0.7)


def _paper3(**controller) -> dict:
    import tomllib

    data = tomllib.loads((SCENARIOS / "paper3.toml").read_text())
    data["controller"] = {**{k: v for k, v in data["controller"].items() if k not in ("gain", "k")}, **controller}
    return data


def test_the_shipped_laws_are_registered_in_their_declared_order():
    assert law_names() == ("paper", "fast", "ji-egerstedt", "consensus")
    for name in law_names():
        law = law_named(name)
        assert law.name == name and callable(law.velocity)


@pytest.mark.parametrize("name", law_names())
def test_every_law_is_capped(name):
    views = single_robot_views([0.0, 0.0], [[3.9, 0.0], [0.0, 3.9]], [[1.0, -1.0]], [0.3])
    velocity = law_velocity(name, views, INPUTS)
    assert 0.0 < np.linalg.norm(velocity[0]) <= 0.7 + 1e-12


def test_unknown_law_is_rejected_listing_the_known_ones():
    views = single_robot_views([0, 0], [[1, 0]])
    with pytest.raises(InputError, match=r"unknown control law 'teleport' \(known: paper, fast, ji-egerstedt, consensus\)"):
        law_velocity("teleport", views, INPUTS)
    with pytest.raises(InputError) as error:
        parse_scenario(_paper3(law="teleport"), "paper3.toml")
    assert str(error.value) == ("paper3.toml: controller.law: unknown control law 'teleport' "
                                "(known: paper, fast, ji-egerstedt, consensus)")


@pytest.mark.parametrize("name", law_names())
def test_a_file_without_gains_gets_the_law_s_defaults(name):
    controller = parse_scenario(_paper3(law=name), "paper3.toml").controller
    declared = law_named(name).gains
    assert controller.gain == declared["gain"]
    assert controller.k == declared.get("k", 3.0)  # a law that does not read k: the section default
    given = parse_scenario(_paper3(law=name, gain=0.25, k=2.0), "paper3.toml").controller
    assert (given.gain, given.k) == (0.25, 2.0)


def test_a_law_declares_only_controller_gains_and_positive_values():
    with pytest.raises(ValueError, match="kp"):
        Law(name="pid", velocity=lambda views, inputs: views.position, gains={"kp": 1.0}, bench_gain=None)
    with pytest.raises(ValueError, match="> 0"):
        Law(name="slow", velocity=lambda views, inputs: views.position, gains={"gain": 1.0}, bench_gain=0.0)


# --- a law from outside the package: one module-level LAW and one entry point ---------------


def _towards_origin(views, inputs: LawInputs) -> np.ndarray:
    """Every robot heads for (0, 0) at K times its distance."""
    return -inputs.gain * views.position


HOMING = Law(name="homing", velocity=_towards_origin, gains={"gain": 0.4}, bench_gain=0.8, rank=1)
NOT_A_LAW = object()


def _register(monkeypatch, **attributes: str) -> None:
    """Register this module's ``attributes`` (entry name -> attribute name) as a plugin
    package's entry points would."""
    installed = laws._registered()
    extra = {name: metadata.EntryPoint(name=name, value=f"{__name__}:{attribute}", group=laws.ENTRY_POINT_GROUP)
             for name, attribute in attributes.items()}
    monkeypatch.setattr(laws, "_registered", lambda: {**installed, **extra})
    monkeypatch.setattr(laws, "_loaded", dict(laws._loaded))  # what loads here is forgotten after


@pytest.fixture
def plugin(monkeypatch):
    _register(monkeypatch, homing="HOMING")


def test_a_plugin_law_is_listed_by_rank_and_run_by_the_brain(plugin):
    assert law_names()[:3] == ("paper", "fast", "homing")  # rank 1 after rank 0, ties by name
    views = single_robot_views([2.0, 0.0], [[1.0, 0.0]])
    velocity = decide(views, ControllerSettings(law="homing", gain=0.4, max_speed=0.5))
    assert np.allclose(velocity, [[-0.5, 0.0]])  # -0.4 * (2, 0), capped at 0.5


def test_a_plugin_law_is_valid_in_files_and_runs_in_the_bench(plugin):
    from sim import bench

    scenario = parse_scenario(_paper3(law="homing"), "paper3.toml")
    assert scenario.controller.gain == 0.4  # the plugin's default
    assert "`homing` 0.8" in bench.bench_gains_text()
    scene = bench.scene_suite(2)[1]  # paper3
    result = bench.run_task(bench.Task(scene, "homing", guard=True))
    assert result["law"] == "homing" and result["links_broken"] == 0


def test_an_entry_point_that_is_not_a_law_is_refused(monkeypatch):
    _register(monkeypatch, broken="NOT_A_LAW", missing="NO_SUCH_ATTRIBUTE")
    with pytest.raises(InputError, match="control law 'broken'.*not a Law"):
        law_named("broken")
    with pytest.raises(InputError, match="control law 'missing'.*cannot be loaded"):
        law_named("missing")


def _detour_before(position, target, owner, centre, radius):
    """agent.laws.detour.detour as it was before the blocked robots' headings were turned
    alone (2026-12-16): the reference of the property test below."""
    from agent.laws import detour as d
    from agent.views import divide_rows, norm_rows, take_rows, where_rows

    n = position.shape[0]
    offset = target - position
    distance = norm_rows(offset)
    heading = np.arctan2(offset[:, 1], offset[:, 0])
    direction = where_rows(distance > 0, divide_rows(offset, np.maximum(distance, 1e-300)), 0.0)
    if owner.size == 0:
        return direction
    towards = centre - take_rows(position, owner)
    far = norm_rows(towards)
    half = np.arcsin(np.clip(radius / np.maximum(far, 1e-300), 0.0, 1.0))
    middle = np.angle(np.exp(1j * (np.arctan2(towards[:, 1], towards[:, 0]) - take_rows(heading, owner))))
    low, high = middle - half, middle + half
    front = (far - radius < take_rows(distance, owner)) & (np.abs(middle) < 0.5 * np.pi + half)
    lo, hi = np.zeros(n), np.zeros(n)
    for _ in range(d.MERGE_ROUNDS):
        touching = front & (low <= hi[owner]) & (high >= lo[owner])
        new_lo = np.minimum(lo, d._segment_min(owner[touching], low[touching], n, 0.0))
        new_hi = np.maximum(hi, d._segment_max(owner[touching], high[touching], n, 0.0))
        if np.array_equal(new_lo, lo) and np.array_equal(new_hi, hi):
            break
        lo, hi = new_lo, new_hi
    blocked = (lo < 0) & (hi > 0) & (distance > 0)
    if not blocked.any():
        return direction
    left = hi < -lo - d.TIE_RAD
    turn = np.where(left, hi + d.DETOUR_PAD_RAD, lo - d.DETOUR_PAD_RAD)
    angle = heading + turn
    return where_rows(blocked, np.stack([np.cos(angle), np.sin(angle)], axis=1), direction)


def test_detour_turns_the_blocked_robots_exactly_as_before():
    """agent.laws.detour.detour, which merges the shadows of the robots that see an obstacle
    alone and turns the blocked robots' headings alone, gives every robot the very direction
    of the version that did both for all robots (random scenes with obstacles between robots
    and their targets, sightings sorted by robot or not)."""
    from agent.laws.detour import detour

    rng = np.random.default_rng(14)
    blocked_seen = 0
    for _ in range(200):
        n, m = int(rng.integers(1, 60)), int(rng.integers(0, 12))
        position = rng.uniform(0, 10, size=(n, 2))
        target = rng.uniform(0, 10, size=(n, 2))
        at_target = rng.random(n) < 0.05
        target[at_target] = position[at_target]  # no direction at all
        owner = rng.integers(0, n, size=m)
        if rng.random() < 0.8:  # the simulator's sightings come robot by robot; unsorted ones too
            owner.sort()
        centre = 0.5 * (position[owner] + target[owner]) + rng.normal(scale=0.3, size=(m, 2))
        radius = rng.uniform(0.1, 1.0, size=m)
        got = detour(position, target, owner, centre, radius)
        expected = _detour_before(position, target, owner, centre, radius)
        assert got.shape == expected.shape and got.tobytes() == expected.tobytes()
        straight = _detour_before(position, target, owner[:0], centre[:0], radius[:0])
        blocked_seen += int(np.any(got != straight, axis=1).sum())
    assert blocked_seen > 50  # the scenes do turn robots


def _first_per_cell(owner: np.ndarray, points: np.ndarray, cell_m: float) -> list[int]:
    """The rows ``agent.laws.fast.one_per_cell`` keeps, one by one: of each robot's links in one
    cell (floor(x / cell), floor(y / cell)) the first listed."""
    seen: set[tuple[int, float, float]] = set()
    rows = []
    for row, (robot, (x, y)) in enumerate(zip(owner.tolist(), points.tolist())):
        key = (robot, float(np.floor(x / cell_m)), float(np.floor(y / cell_m)))
        if key not in seen:
            seen.add(key)
            rows.append(row)
    return rows


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), robots=st.integers(1, 40), links=st.integers(0, 600),
       spread=st.sampled_from([0.005, 0.03, 1.0, 100.0]), sorted_owners=st.booleans())
def test_one_per_cell_keeps_each_robot_s_first_listed_link_in_each_cell(seed, robots, links, spread, sorted_owners):
    """The packed sort gives the rows a plain walk over the links keeps (owners sorted, as the
    simulator's links are, or not; neighbours piled into a few cells or spread out, negative
    coordinates and points on cell borders included)."""
    from agent.laws.fast import one_per_cell

    rng = np.random.default_rng(seed)
    owner = rng.integers(0, robots, size=links)
    if sorted_owners:
        owner.sort()
    points = rng.uniform(-spread, spread, size=(links, 2))
    on_border = rng.random(links) < 0.2
    points[on_border] = np.round(points[on_border] / 0.01) * 0.01  # exactly on a cell border (or a hair off)
    copied = rng.random(links) < 0.3
    if links:
        points[copied] = points[rng.integers(0, links, size=int(copied.sum()))]  # same point, other links
    expected = _first_per_cell(owner, points, 0.01)
    keep = one_per_cell(owner, points, 0.01)
    if keep is None:
        assert expected == list(range(links))
    else:
        assert keep.dtype.kind == "i" and keep.tolist() == expected and len(expected) < links


def test_one_per_cell_beyond_the_packed_key_keeps_the_first_listed_too():
    """A frame too large for one int64 per (owner, cell, row) falls back to comparing triples,
    with the same rows."""
    from agent.laws.fast import one_per_cell

    owner = np.array([0, 0, 0, 1, 1, 1])
    points = np.array([[0.0, 0.0], [1e15, 0.0], [0.001, 0.0], [-1e15, 5.0], [-1e15, 5.001], [3.0, 3.0]])
    assert one_per_cell(owner, points, 0.01).tolist() == _first_per_cell(owner, points, 0.01) == [0, 1, 3, 5]
