"""Reach-limited following: whose states a robot hears every tick, and whom it sends its own.

Before its first move (or with ``follow = "all"``) a robot hears every robot. Once moving
it hears only the robots that could come within reach before it next learns where they are
(``agent.links.robots_to_follow``); the others it knows by their beacons, one state in
every ``beacon_every_ticks``.

The sending side mirrors it: once moving, a robot sends its state every tick only to the
robots that may follow it (``agent.links.robots_to_send_to``, the same rule with a wider
margin, plus every robot not yet seen moving, linked, or listing it among its links), and
to every node on its beacon ticks. On datagram states (agent.transport.datagrams) that is
what saves the work: each state a receiver would drop unread is not sent at all.
"""
from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from agent.links import robots_to_follow, robots_to_send_to
from agent.logs import log_event


class Following:
    """The set of robots the transport follows, and its updates.

    :param transport: whose ``follow`` takes a sorted list of robot ids, or None for all.
    :param settings: the brain's settings (``comm_range`` r, ``robot_radius``, ``max_speed``
        V [m/s]).
    :param tick_s: one tick in robot time [s].
    :param beacon_every_ticks: the beacon period in ticks.
    :param follow_all: never narrow (config ``follow = "all"``).
    """

    def __init__(self, transport: Any, settings: Any, tick_s: float,
                 beacon_every_ticks: int, follow_all: bool, logger: logging.Logger) -> None:
        self.transport = transport
        self.logger = logger
        self.tick_s = tick_s
        self.follow_all = follow_all
        self.max_speed_mps = settings.max_speed
        # Within r a link can form; within 2 radii + 2 V h two bodies can meet in one step.
        self.reach_range_m = max(settings.comm_range, 2.0 * settings.robot_radius + 2.0 * settings.max_speed * tick_s)
        # Longest wait for a new position of every robot: a beacon period, plus delivery and
        # the subscription's set-up.
        self.update_period_s = (beacon_every_ticks + 2) * tick_s
        self.followed: frozenset[str] | None = None
        """The robots followed now (None: every robot, as a transport starts)."""
        self.sent_to: frozenset[str] | None = None
        """The robots this robot's states go to every tick (None: every node)."""
        self._seen_moving: dict[str, int] = {}  # robot id -> the session (epoch) it was seen moving in

    def wanted(self, tick: int, moved: bool, position: np.ndarray,
               states: Mapping[str, tuple[Any, float]], peers: Iterable[str],
               links: frozenset[str]) -> frozenset[str] | None:
        """The robots to follow from the next tick on (None: all), at ``tick``, from this
        robot's ``position`` [m], the latest ``states`` (robot id -> (state, receive time)),
        the ``peers`` alive or expected and the ``links``."""
        if self.follow_all or not moved:
            return None
        known = self._known(tick, states)
        return robots_to_follow(
            position, known, unknown=[j for j in peers if j not in known], links=links,
            followed=self.followed or frozenset(), reach_range_m=self.reach_range_m,
            max_speed_mps=self.max_speed_mps, update_period_s=self.update_period_s,
        )

    def _known(self, tick: int, states: Mapping[str, tuple[Any, float]]) -> dict[str, tuple[Any, float]]:
        """Robot id -> (last known position [m], its age at ``tick`` [s]) from ``states``."""
        return {j: (m.pos, (tick - m.tick) * self.tick_s) for j, (m, _) in states.items()}

    def recipients(self, tick: int, moved: bool, position: np.ndarray,
                   states: Mapping[str, tuple[Any, float]], peers: Iterable[str],
                   links: frozenset[str], own_id: str) -> frozenset[str] | None:
        """The robots to send this robot's states to every tick from the next tick on (None:
        every node), at ``tick``, from the same inputs as :meth:`wanted` and this robot's id
        ``own_id`` (to find the robots that list it among their links)."""
        for robot, (message, _) in states.items():
            if message.vel[0] != 0.0 or message.vel[1] != 0.0:
                self._seen_moving[robot] = max(message.epoch, self._seen_moving.get(robot, message.epoch))
        if self.follow_all or not moved:
            return None
        known = self._known(tick, states)
        everyone = set(peers) | set(known)
        return robots_to_send_to(
            position, known, unknown=[j for j in everyone if j not in known], links=links,
            linked_to_me=[j for j, (m, _) in states.items() if own_id in m.links],
            not_seen_moving=[j for j in everyone
                             if j not in states or self._seen_moving.get(j) != states[j][0].epoch],
            sent_to=self.sent_to or frozenset(), reach_range_m=self.reach_range_m,
            max_speed_mps=self.max_speed_mps, update_period_s=self.update_period_s,
        )

    def update(self, tick: int, moved: bool, position: np.ndarray,
               states: Mapping[str, tuple[Any, float]], peers: Iterable[str],
               links: frozenset[str], own_id: str | None = None) -> None:
        """Tell the transport whom to follow (``wanted``) and, given ``own_id``, whom to send
        to (``recipients``) if that changed; logs ``follow`` and ``send_to`` (DEBUG), or
        ``follow_failed`` if the transport raised (tried again next tick)."""
        wanted = self.wanted(tick, moved, position, states, peers, links)
        recipients = self.sent_to if own_id is None else self.recipients(
            tick, moved, position, states, peers, links, own_id)
        try:
            if wanted != self.followed:
                self.transport.follow(None if wanted is None else sorted(wanted))
                self.followed = wanted
                log_event(self.logger, logging.DEBUG, "follow", tick=tick,
                          robots="all" if wanted is None else sorted(wanted))
            if recipients != self.sent_to:
                self.transport.send_states_to(None if recipients is None else sorted(recipients))
                self.sent_to = recipients
                log_event(self.logger, logging.DEBUG, "send_to", tick=tick,
                          robots="all" if recipients is None else sorted(recipients))
        except Exception:
            self.logger.exception("follow failed", extra={"event": "follow_failed", "fields": {"tick": tick}})
