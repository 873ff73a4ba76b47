"""The e-stop latch as a safety function (docs/design.md, Trust: e-stop).

- **Stop from anyone.** Any payload on ``tether/<swarm>/estop`` that is not an accepted
  release latches the stop: garbled, unsigned or forged, it can only make robots safer.
- **Release from an operator only**, fresh: the envelope signed by an ``[operators]`` key of
  the roster for the e-stop key, the message's ``sender`` that operator's name, its time
  ``t`` (wall clock, epoch s) newer than the latch it releases (less ``max_skew_s`` of clock
  offset) and than the last release accepted from that operator, not more than
  ``max_skew_s`` in the future, and its ``nonce`` not seen before. Anything else is counted
  by reason (:attr:`EstopLatch.rejected`) and changes nothing.
- **The latch survives restarts.** Every latched node answers queries on
  ``tether/<swarm>/estop/latch`` with :func:`latch_reply` (when it latched and on whose
  word); a starting node asks and, if any node is latched, starts latched since then
  (:meth:`EstopLatch.latch_from_peer`). Such a reply is a stop, so it needs no signature.

Insecure mode (no roster): any well-formed release releases, as before identity.

Pure bookkeeping: the clock is passed in (wall seconds), nothing is sent from here.
"""
from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

import msgpack

from agent.identity import Trust
from agent.messages import FORMAT_VERSION, MAX_PAYLOAD_BYTES, EstopMessage, decode_estop_body, open_signed

RELEASE_REJECTIONS = ("undecodable", "unsigned", "unknown_sender", "bad_signature", "id_mismatch",
                      "future_time", "before_latch", "replay", "not_latched")
"""Why a release was not accepted (``not_latched``: a valid release with nothing to release)."""


@dataclass(frozen=True)
class LatchEvent:
    """What a message did: ``latched`` (a stop closed the latch), ``released`` (an operator
    opened it), ``rejected`` (a release refused, ``reason``), ``ignored`` (a latch-query answer
    reporting a latch an operator has released since, ``reason``) or ``repeat`` (nothing
    changed)."""

    kind: str
    by: str
    reason: str = ""


class EstopLatch:
    """One node's e-stop latch.

    :param trust: the roster whose operators may release (insecure: anyone).
    :param max_skew_s: clock offset allowed between an operator's machine and this node, s.
    """

    def __init__(self, trust: Trust, max_skew_s: float = 2.0) -> None:
        self.trust = trust
        self.max_skew_s = float(max_skew_s)
        self.latched = False
        self.since_s: float | None = None
        """Wall time [s] the latch last closed (None: never latched)."""
        self.changed_s: float | None = None
        """Wall time [s] the latch last changed."""
        self.by = ""
        """Who closed or opened it last: an operator's name, or what an unverified message claimed."""
        self.messages = 0
        self.rejected: Counter[str] = Counter()
        """Releases refused, by reason of :data:`RELEASE_REJECTIONS`."""
        self._last_release_t: dict[str, float] = {}
        self._nonces: deque[tuple[str, int]] = deque(maxlen=4096)

    def receive(self, key_expr: str, payload: bytes, now_s: float) -> LatchEvent:
        """A message heard on the e-stop key ``key_expr`` at wall time ``now_s``. Never raises."""
        self.messages += 1
        try:
            return self._receive(key_expr, payload, now_s)
        except Exception:  # a bug here must still stop the robots
            return self._stop("<error>", now_s)

    def _receive(self, key_expr: str, payload: bytes, now_s: float) -> LatchEvent:
        body, reason, opened = open_signed(self.trust, key_expr, payload, MAX_PAYLOAD_BYTES, operator=True)
        if body is None:
            # Not an operator's: a stop, unless it claims to be a release (then refused).
            claimed = _unverified_body(payload)
            message = decode_estop_body(claimed) if claimed is not None else None
            if message is not None and message.reset:
                return self._reject(reason, message.sender)
            if message is None and claimed is not None and _claims_release(claimed):
                return self._reject(reason if reason != "undecodable" else "unsigned", "?")
            return self._stop(f"unverified {message.sender!r}" if message is not None else "<undecodable>", now_s)
        message = decode_estop_body(body)
        if message is None:
            return self._stop("<undecodable>", now_s)
        verified = opened is not None and opened.verified
        signer = opened.signer if opened is not None else ""
        if not message.reset:
            return self._stop(signer if verified else f"unverified {message.sender!r}", now_s)
        if not self.trust.secure:
            return self._release(f"{message.sender} (insecure: unverified)", now_s)
        if message.sender != signer:
            return self._reject("id_mismatch", message.sender)
        if not math.isfinite(message.t) or message.t > now_s + self.max_skew_s:
            return self._reject("future_time", signer)
        if (signer, message.nonce) in self._nonces or message.t <= self._last_release_t.get(signer, -math.inf):
            return self._reject("replay", signer)
        if self.latched and self.since_s is not None and message.t < self.since_s - self.max_skew_s:
            return self._reject("before_latch", signer)
        self._nonces.append((signer, message.nonce))
        self._last_release_t[signer] = message.t
        if not self.latched:
            self.rejected["not_latched"] += 1
            return LatchEvent("repeat", signer)
        return self._release(signer, now_s)

    def latch_from_peer(self, since_s: float, by: str, now_s: float) -> LatchEvent:
        """A latched node answered the latch query: latch, since ``since_s`` (its time of
        latching, at most now) so that the operator's release of that latch releases us too.

        Unless this node, not latched, has already heard an operator's verified release made
        more than ``max_skew_s`` after that latch closed: the answer then comes from a node
        the release has not reached yet (a release and a starting node's query crossed), and
        the operator has released what it reports (``ignored``, reason ``released_since``).
        A latch that closed later, or within the skew of the release, latches as before."""
        since = min(since_s, now_s) if math.isfinite(since_s) else now_s
        last_release_t = max(self._last_release_t.values(), default=-math.inf)
        if not self.latched and since < last_release_t - self.max_skew_s:
            return LatchEvent("ignored", by, "released_since")
        if self.latched:
            self.since_s = min(self.since_s if self.since_s is not None else since, since)
            return LatchEvent("repeat", self.by)
        event = self._stop(by, now_s)
        self.since_s = since
        return event

    def _stop(self, by: str, now_s: float) -> LatchEvent:
        if self.latched:
            return LatchEvent("repeat", self.by)
        self.latched, self.since_s, self.changed_s, self.by = True, now_s, now_s, by
        return LatchEvent("latched", by)

    def _release(self, by: str, now_s: float) -> LatchEvent:
        self.latched, self.changed_s, self.by = False, now_s, by
        return LatchEvent("released", by)

    def _reject(self, reason: str, by: str) -> LatchEvent:
        self.rejected[reason] += 1
        return LatchEvent("rejected", by, reason)

    def publish_local(self, message: EstopMessage, now_s: float) -> LatchEvent:
        """This node sends ``message`` itself (``Transport.publish_estop``): applied directly."""
        if message.reset:
            return self._release(message.sender, now_s) if self.latched else LatchEvent("repeat", message.sender)
        return self._stop(message.sender, now_s)


def _claims_release(body: bytes) -> bool:
    """A map saying ``reset: true`` (of any format version): a release claimed, not a stop."""
    try:
        raw = msgpack.unpackb(body, raw=False, max_str_len=4096, max_bin_len=4096, max_array_len=64, max_map_len=64)
    except Exception:
        return False
    return isinstance(raw, dict) and raw.get("reset") is True


def _unverified_body(payload: bytes) -> bytes | None:
    body, _, _ = open_signed(None, "", payload)
    return body


# ------------------------------------------------------------------ the latch query


def latch_reply(latch: EstopLatch, node: str) -> bytes | None:
    """What a latched node answers on the latch key (None: not latched, no answer)."""
    if not latch.latched:
        return None
    return msgpack.packb({"v": FORMAT_VERSION, "latched": True, "since": latch.since_s or 0.0,
                          "by": latch.by[:256], "node": node[:64]}, use_bin_type=True)


def parse_latch_reply(payload: bytes) -> tuple[float, str] | None:
    """``(since_s, by)`` of a latched node's answer, or None if it is not one. Never raises."""
    try:
        raw: Any = msgpack.unpackb(payload, raw=False, max_str_len=1024, max_bin_len=1024, max_array_len=16,
                                   max_map_len=16)
        if not isinstance(raw, dict) or raw.get("latched") is not True:
            return None
        since = float(raw.get("since", math.nan))
        by = f"latched at {str(raw.get('node', '?'))[:64]} by {str(raw.get('by', '?'))[:256]}"
        return since, by
    except Exception:
        return None
