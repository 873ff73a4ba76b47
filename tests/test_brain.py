"""agent/brain.py: the pull that brings back a neighbour lost to a partition
(``rejoin_velocity``), and that ``decide`` lets the guard limit it like any command."""
from __future__ import annotations

import math

import numpy as np
import pytest

from agent import guard
from agent.brain import ControllerSettings, decide, rejoin_velocity
from agent.guard_sets import inside
from agent.views import views_from_states
from agent.messages import StateMessage


def test_the_pull_points_at_the_target_adds_to_the_law_and_is_capped():
    position = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0], [5.0, 5.0]])
    law = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.0], [0.2, 0.1]])
    toward = np.array([[3.0, 4.0], [1.0, 5.0], [math.nan, math.nan], [5.0, 5.0]])
    velocity = rejoin_velocity(position, law, toward, max_speed=1.0)
    assert velocity[0] == pytest.approx([0.6, 0.8])  # the law at rest: the cap, straight at it
    assert np.hypot(*velocity[1]) == pytest.approx(1.0) and velocity[1][0] > 0 and velocity[1][1] > 0.9
    assert velocity[2] == pytest.approx([0.0, 0.0])  # no target: the law's
    assert velocity[3] == pytest.approx([0.2, 0.1])  # at the target already: the law's
    assert law[0] == pytest.approx([0.0, 0.0])  # the input is not changed


def _views(position, others, velocity=(0.0, 0.0)):
    states = {j: StateMessage(id=j, seq=0, tick=0, t=0.0, pos=pos, heading=0.0, vel=(0.0, 0.0), links=("a",))
              for j, pos in others.items()}
    return views_from_states(np.asarray(position, dtype=float), "a", frozenset(others), states,
                             {j: 0 for j in others}, np.zeros((0, 2)), np.zeros(0), with_bodies=False,
                             velocity=np.asarray(velocity, dtype=float))


SETTINGS = ControllerSettings(law="fast", guard=True, comm_range=4.0, max_speed=1.0, max_accel=2.0, tick_s=0.1,
                              margin=0.01)


def test_decide_pulls_toward_the_target_within_the_guards_sets_and_not_unguarded():
    # a between two links near their length, moving up at 0.2 m/s; the target straight up
    views = _views((0.0, 0.0), {"b": (-3.97, 0.0), "c": (3.97, 0.0)}, velocity=(0.0, 0.2))
    target = np.array([[0.0, 10.0]])
    sets = guard.constraints(views, SETTINGS)
    raw = rejoin_velocity(views.position, np.zeros((1, 2)), target, SETTINGS.max_speed)
    assert not inside(views.position, raw, sets, SETTINGS.tick_s, SETTINGS.max_accel)[0]  # would stretch b, c too far
    pulled = decide(views, SETTINGS, rejoin_toward=target)
    plain = decide(views, SETTINGS)
    assert inside(views.position, pulled, sets, SETTINGS.tick_s, SETTINGS.max_accel)[0]
    assert np.hypot(*(pulled[0] - views.own_velocity()[0])) <= SETTINGS.max_accel * SETTINGS.tick_s + 1e-9
    assert pulled[0][1] > plain[0][1] + 0.05  # the pull is in the command, as far as the sets allow
    unguarded = ControllerSettings(law="fast", guard=False, comm_range=4.0, max_speed=1.0)
    assert decide(views, unguarded, rejoin_toward=target)[0] == pytest.approx(decide(views, unguarded)[0])
