"""The ``fast`` law's bodies (agent/laws/fast.py, ``_body_velocity``): a pack pulled as a
whole moves as one, and packs close up within the bench's agreement radius. (The point-robot
law and its speed rule: tests/test_control.py; its detour: tests/test_laws.py.)"""
from __future__ import annotations

import numpy as np
import pytest

from agent.laws import LawInputs, fast
from agent.views import LocalViews

RADIUS, MARGIN = 0.25, 0.01
INPUTS = LawInputs(comm_range=4.0, k=3.0, gain=5.0, max_speed=1.0, contact_distance=2.1 * (RADIUS + MARGIN),
                   obstacle_clearance=RADIUS + MARGIN, tick_s=0.1, max_accel=2.0)


def _row(gap: float) -> LocalViews:
    """Two bodies ``gap`` [m] apart on the x axis, both linked to a third 3 m away ahead."""
    q = np.array([[0.0, 0.0], [gap, 0.0], [3.0, 0.0]])
    pairs = [(i, j) for i in range(3) for j in range(3) if i != j]
    owner, other = np.array([i for i, _ in pairs]), np.array([j for _, j in pairs])
    return LocalViews(position=q, velocity=np.zeros((3, 2)), link_owner=owner, link_position=q[other],
                      link_velocity=np.zeros((6, 2)), body_owner=owner, body_position=q[other],
                      body_velocity=np.zeros((6, 2)))


@pytest.mark.parametrize("gap", [0.56, 0.6, 0.7])
def test_a_body_behind_its_pack_mate_moves_with_it(gap):
    """The body behind, within PACK_GAP_M of contact, takes its mate's speed: the mate is
    pulled the same way and moves along (before, modelled as standing: 0.04 m/s at 0.56 m)."""
    assert gap < INPUTS.contact_distance + fast.PACK_GAP_M
    command = fast.velocity(_row(gap), INPUTS)
    assert command[0, 0] == pytest.approx(command[1, 0]) and command[0, 0] > 0.9
    assert abs(command[0, 1]) < 1e-12


def test_a_lone_body_still_stops_short_of_a_standing_one():
    """A body far from the other (no mate) that heads straight at it slows before the shell:
    a standing body ahead is not modelled as moving."""
    q = np.array([[0.0, 0.0], [1.2, 0.0]])
    owner, other = np.array([0, 1]), np.array([1, 0])
    views = LocalViews(position=q, velocity=np.zeros((2, 2)), link_owner=owner, link_position=q[other],
                       body_owner=owner, body_position=q[other])
    speed = np.linalg.norm(fast.velocity(views, INPUTS), axis=1)
    gap = 1.2 - INPUTS.contact_distance - fast.SHELL_M  # distance to the other's shell
    # at most as fast as stops within that gap, in steps of at most half of it
    assert np.all(speed <= 0.5 * gap / INPUTS.tick_s + 1e-9)


def test_guarded_bodies_of_paper9_meet_within_the_agreement_radius_in_time():
    """paper9 with 0.25 m bodies, guarded: meets (every centre within 1.0 m of the centroid)
    in 16.3 s with no collision (20.7 s before the pack mates moved along and the thinner shell)."""
    from sim.bench import Task, run_task, scene_suite

    scene = next(s for s in scene_suite(6) if s["name"] == "paper9-bodies")
    result = run_task(Task(scene, "fast", True))
    assert result["success"] and not result["collision"]
    assert result["rendezvous_time_s"] <= 17.0


# ---------------------------------------------------------------- coincident neighbours (points)

def test_one_per_cell_keeps_one_neighbour_per_cell_of_each_robot():
    owner = np.array([0, 0, 0, 0, 1, 1])
    points = np.array([[0.0, 0.0], [0.003, 0.002], [0.5, 0.0], [0.004, 0.001], [0.0, 0.0], [0.5, 0.0]])
    keep = fast.one_per_cell(owner, points, 0.01)
    assert keep.tolist() == [0, 2, 4, 5]  # robot 0's three at the origin count once: its first listed stays
    assert fast.one_per_cell(owner[[0, 2, 4, 5]], points[[0, 2, 4, 5]], 0.01) is None
    assert fast.one_per_cell(owner[:1], points[:1], 0.01) is None


def test_one_per_cell_in_a_frame_too_large_to_pack_compares_the_triples():
    owner = np.array([0, 0, 1, 1])
    points = np.array([[0.0, 0.0], [0.001, 0.0], [1e16, -1e16], [1e16, -1e16]])
    assert fast.one_per_cell(owner, points, 0.01).tolist() == [0, 2]


def _cluster(members: int, distance: float) -> LocalViews:
    """``members`` robots (nearly) at one point and one ``distance`` [m] away, all linked."""
    q = np.array([[0.005, 0.005]] * members + [[distance, 0.005]])  # the cluster inside one 1 cm cell
    q[:members] += np.random.default_rng(0).uniform(-1e-4, 1e-4, size=(members, 2))
    n = members + 1
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    return LocalViews(position=q, link_owner=np.array([i for i, _ in pairs]),
                      link_position=q[np.array([j for _, j in pairs])])


def test_a_cluster_of_coincident_robots_is_pulled_as_one_neighbour():
    """Ten robots at one point, linked to one 2 m away: each counts its coincident neighbours
    once, so the cluster heads for the other as fast as a pair would (0.89 m/s at h = 0.3 s;
    counted ten times, the far robot's share of the pull was a tenth: 0.34 m/s)."""
    inputs = LawInputs(comm_range=4.0, k=3.0, gain=5.0, max_speed=1.0, tick_s=0.3, max_accel=2.0)
    ten, two = fast.velocity(_cluster(10, 2.0), inputs), fast.velocity(_cluster(2, 2.0), inputs)
    assert np.allclose(ten[:10], two[0], atol=1e-3) and ten[0, 0] > 0.8
    assert np.allclose(ten[10], two[2], atol=1e-3)
