"""The runtime's e-stop unit: the latch as the transport reports it, logged with who changed
it, and the start-up checks that keep a robot restarted during an e-stop from driving
(docs/design.md, Trust).

It reads the transport (``estop_latched``, ``estop_status``, ``estop_events``,
``latch_queries_done``, ``query_estop_latch``: each optional but the first, so a test double
needs only what it has) and logs on the logger it is given; it reads no clock.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from agent.logs import log_event

LATCH_QUERY_EVERY_TICKS = 5
"""Before its first move a robot asks the latched nodes every this many ticks (peers are still
being discovered)."""


class EstopWatch:
    """One robot's view of its swarm's e-stop latch."""

    def __init__(self, transport: Any, logger: logging.Logger) -> None:
        self.transport = transport
        self.logger = logger
        self.logged_latched = False

    def before_first_move(self, tick: int) -> None:
        """Every :data:`LATCH_QUERY_EVERY_TICKS` ticks, ask the swarm's latched nodes (their
        answers latch this robot)."""
        query = getattr(self.transport, "query_estop_latch", None)
        if query is None or tick % LATCH_QUERY_EVERY_TICKS:
            return
        try:
            query()
        except Exception:
            self.logger.exception("latch query failed", extra={"event": "latch_query_failed", "fields": {}})

    def latched(self, tick: int) -> bool:
        """The transport's latch; logs ``estop_latched`` / ``estop_reset`` on change, each naming
        who (``by``: the operator who released it, or who stopped it), and every release refused
        (``estop_release_rejected``, with the reason), and every latch-query answer ignored
        because an operator released that latch since (``estop_latch_reply_ignored``)."""
        events = getattr(self.transport, "estop_events", None)
        for event in (events() if events is not None else []):
            if event.kind == "rejected":
                log_event(self.logger, logging.WARNING, "estop_release_rejected", tick=tick, reason=event.reason,
                          claimed=event.by[:64])
            elif event.kind == "ignored":
                log_event(self.logger, logging.WARNING, "estop_latch_reply_ignored", tick=tick, reason=event.reason,
                          by=event.by[:320])
        latched = bool(self.transport.estop_latched())
        if latched != self.logged_latched:
            status = getattr(self.transport, "estop_status", None)
            by = getattr(status(), "sender", "") if status is not None else ""
            log_event(self.logger, logging.ERROR if latched else logging.WARNING,
                      "estop_latched" if latched else "estop_reset", tick=tick, by=by)
            self.logged_latched = latched
        return latched

    def swarm_may_be_stopped(self, tick: int, states: Mapping[str, tuple[Any, float]]) -> bool:
        """Before the first move: the latch query has not come back yet, or a peer's fresh
        (signed) state says it is e-stopped. Then hold: a robot that starts while its swarm
        is stopped must not drive before it knows (the latch query latches it)."""
        if getattr(self.transport, "latch_queries_done", 1) == 0:
            return True
        return any(message.mode == "estop" and tick - message.tick <= 1 for message, _ in states.values())
