"""agent/following.py: whom the transport follows, without running ticks."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from agent.brain import ControllerSettings
from agent.following import Following
from agent.messages import StateMessage

SETTINGS = ControllerSettings(comm_range=4.0, max_speed=1.0, robot_radius=0.0)
TICK_S = 0.1


class RecordingTransport:
    def __init__(self, fail: bool = False) -> None:
        self.follows: list[list[str] | None] = []
        self.sends: list[list[str] | None] = []
        self.fail = fail

    def follow(self, robot_ids):
        if self.fail:
            raise RuntimeError("session closed")
        self.follows.append(robot_ids)

    def send_states_to(self, robot_ids):
        self.sends.append(robot_ids)


def state(robot: str, tick: int, pos, vel=(0.0, 0.0), links=(), epoch: int = 0) -> tuple[StateMessage, float]:
    message = StateMessage(id=robot, epoch=epoch, seq=tick, tick=tick, t=tick * TICK_S, pos=pos, heading=0.0, vel=vel,
                           links=links)
    return message, 0.0


def following(transport=None, follow_all: bool = False, settings=SETTINGS) -> Following:
    return Following(transport or RecordingTransport(), settings, TICK_S, 10, follow_all, logging.getLogger("test.following"))


def test_everyone_is_heard_before_the_first_move_or_with_follow_all():
    states = {"far": state("far", 0, (100.0, 0.0))}
    assert following().wanted(5, False, np.zeros(2), states, ["far"], frozenset()) is None
    assert following(follow_all=True).wanted(5, True, np.zeros(2), states, ["far"], frozenset()) is None


def test_once_moving_links_unheard_peers_and_robots_within_reach_are_followed():
    states = {"b": state("b", 10, (30.0, 0.0)), "near": state("near", 10, (5.0, 0.0)),
              "far": state("far", 10, (30.0, 0.0))}
    wanted = following().wanted(10, True, np.zeros(2), states, ["b", "near", "far", "ghost"], frozenset({"b"}))
    # b: linked, however far; ghost: never heard, could be anywhere; near: 5 m < r + 2 V (12 h)
    assert wanted == {"b", "near", "ghost"}


def test_an_old_position_widens_the_reach():
    position = np.zeros(2)
    fresh = {"far": state("far", 100, (8.0, 0.0))}
    old = {"far": state("far", 40, (8.0, 0.0))}  # 6 s old: it may have come 6 m closer
    assert following().wanted(100, True, position, fresh, ["far"], frozenset()) == frozenset()
    assert following().wanted(100, True, position, old, ["far"], frozenset()) == {"far"}


def test_reach_covers_two_bodies_meeting_in_one_step():
    bodies = ControllerSettings(comm_range=0.5, max_speed=2.0, robot_radius=0.5)
    assert following(settings=bodies).reach_range_m == pytest.approx(2 * 0.5 + 2 * 2.0 * TICK_S)
    assert following().reach_range_m == pytest.approx(4.0)
    assert following().update_period_s == pytest.approx(12 * TICK_S)


def test_update_tells_the_transport_only_on_change_and_logs_it(caplog):
    caplog.set_level(logging.DEBUG, logger="test.following")
    transport = RecordingTransport()
    unit = following(transport)
    states = {"b": state("b", 10, (2.0, 0.0))}
    unit.update(10, False, np.zeros(2), states, ["b"], frozenset({"b"}))  # all, as it starts
    assert transport.follows == []
    unit.update(10, True, np.zeros(2), states, ["b", "c"], frozenset({"b"}))
    unit.update(11, True, np.zeros(2), states, ["c", "b"], frozenset({"b"}))
    assert transport.follows == [["b", "c"]] and unit.followed == {"b", "c"}
    events = [(r.event, r.fields) for r in caplog.records]
    assert events == [("follow", {"tick": 10, "robots": ["b", "c"]})]


def test_a_failing_follow_is_logged_and_tried_again(caplog):
    transport = RecordingTransport(fail=True)
    unit = following(transport)
    for tick in (10, 11):
        unit.update(tick, True, np.zeros(2), {}, ["c"], frozenset())
    assert unit.followed is None  # still all: nothing changed in the transport
    assert [r.event for r in caplog.records] == ["follow_failed", "follow_failed"]
    transport.fail = False
    unit.update(12, True, np.zeros(2), {}, ["c"], frozenset())
    assert transport.follows == [["c"]]


def test_states_go_to_all_before_the_first_move_then_to_robots_that_may_follow():
    moving = (0.5, 0.0)
    states = {"near": state("near", 10, (5.0, 0.0), moving), "far": state("far", 10, (30.0, 0.0), moving),
              "still": state("still", 10, (30.0, 0.0)), "linker": state("linker", 10, (30.0, 0.0), moving, links=("me",))}
    unit = following()
    assert unit.recipients(10, False, np.zeros(2), states, ["ghost"], frozenset(), "me") is None
    assert following(follow_all=True).recipients(10, True, np.zeros(2), states, ["ghost"], frozenset(), "me") is None
    # near: 5 m < r + 5 V T; far: moving, unlinked, 30 m away; still: never seen moving (it may
    # not have moved yet, and then it follows everyone); linker lists me; ghost: never heard
    assert unit.recipients(10, True, np.zeros(2), states, ["ghost"], frozenset(), "me") == {"near", "still", "linker", "ghost"}
    # a robot seen moving in an earlier session is not yet seen moving in its new one
    states["far"] = state("far", 11, (30.0, 0.0), epoch=1)
    assert "far" in unit.recipients(11, True, np.zeros(2), states, [], frozenset(), "me")


def test_update_tells_the_transport_whom_to_send_to_only_on_change(caplog):
    caplog.set_level(logging.DEBUG, logger="test.following")
    transport = RecordingTransport()
    unit = following(transport)
    states = {"b": state("b", 10, (2.0, 0.0), (0.5, 0.0)), "far": state("far", 10, (40.0, 0.0), (0.5, 0.0))}
    unit.update(10, False, np.zeros(2), states, ["b", "far"], frozenset({"b"}), "me")
    assert transport.sends == []  # all, as it starts
    unit.update(10, True, np.zeros(2), states, ["b", "far"], frozenset({"b"}), "me")
    unit.update(11, True, np.zeros(2), states, ["b", "far"], frozenset({"b"}), "me")
    assert transport.sends == [["b"]] and unit.sent_to == {"b"}
    assert ("send_to", {"tick": 10, "robots": ["b"]}) in [(r.event, r.fields) for r in caplog.records]
