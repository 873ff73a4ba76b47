"""Wire format of tether (docs/design.md, Wire format): pydantic models <-> msgpack bytes.

Three messages travel between processes (every key is built in agent.transport.keys):

- :class:`StateMessage` on ``tether/<swarm>/robot/<id>/state``: one per tick and robot;
  the same bytes on ``.../beacon`` every ``beacon_every_ticks``-th tick, heard by all.
- :class:`TruthMessage` on ``tether/<swarm>/robot/<id>/truth``: ground truth, simulated
  backends only (for the monitor).
- :class:`EstopMessage` on ``tether/<swarm>/estop``: stop every robot (latched) or reset.

Every message is a msgpack map carrying a format version ``v`` (:data:`FORMAT_VERSION`),
sent inside a signed envelope (agent.identity: ``[signer, body, signature]``, the signature
binding the key expression and the body). Decoding is pure and never raises: bad input is
dropped and counted by reason (see :class:`StateDecoder` and :data:`REJECTION_REASONS`).
Units: metres, seconds, radians.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Annotated, Any, Callable, Literal

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from agent.identity import Opened, Trust

FORMAT_VERSION = 2
"""Version of the wire format written by this code and the only one it accepts (2: signed
envelopes, session epochs, e-stop nonces)."""

MAX_PAYLOAD_BYTES = 64 * 1024
"""Payloads larger than this (bytes) are rejected before unpacking."""

MAX_LINKS = 1024
"""Most link ids one state may list."""

ROBOT_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
"""Robot ids (and swarm names) are 1-64 characters, safe as one key-expression chunk:
letters, digits, ``_``, ``.``, ``-``; no ``/``, ``*``, ``$``, ``?``, ``#`` or spaces."""

RobotId = Annotated[str, Field(pattern=ROBOT_ID_PATTERN)]
Mode = Literal["run", "hold", "estop", "done"]
"""What a robot is doing: ``run`` (moving under the law), ``hold`` (standing still by
choice, e.g. a stale neighbour), ``estop`` (stopped by the e-stop), ``done`` (finished)."""

_FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
_Int64 = Annotated[int, Field(ge=-(2**63), le=2**63 - 1)]
_Seq = Annotated[int, Field(ge=0, le=2**63 - 1)]

REJECTION_REASONS = (
    "oversize",  # payload larger than MAX_PAYLOAD_BYTES
    "undecodable",  # not msgpack, truncated, trailing bytes, too deep, or not an envelope / a map
    "unknown_sender",  # the robot id is not in the roster (a ghost)
    "unsigned",  # no envelope, or an empty signature (secure mode)
    "bad_signature",  # the signature is not the roster key's, for this key expression and body
    "wrong_version",  # a map whose ``v`` is not FORMAT_VERSION
    "non_finite",  # NaN or infinity in a number field
    "schema",  # missing/unknown/mistyped field, bad id, bad mode, ...
    "id_mismatch",  # ``id`` (or the envelope's signer) differs from the robot id in the key expression
    "old_seq",  # (epoch, seq) not after the last accepted one of that sender: a replay, reordering
    "impossible_jump",  # moved further than max_speed_mps * elapsed + the slack left (see StateDecoder)
    "future_time",  # ``t`` ahead of the receiver's clock by more than max_clock_lead_s
    "expired",  # ``t`` older than the receiver's clock by more than max_age_s (a recording replayed)
)
"""Every reason :meth:`StateDecoder.decode` can count a rejection under."""


class _WireModel(BaseModel):
    # frozen: a decoded message can be shared between threads without copying.
    # extra="forbid": any change to the format, even additive, comes with a new ``v``.
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class StateMessage(_WireModel):
    """One robot's state for one tick.

    Positions are of the controlled point ``q_i`` (``lookahead_m`` ahead of the axle, see
    agent/hal/kinematics.py), in the swarm's world frame.
    """

    v: Literal[2] = FORMAT_VERSION
    """Format version (:data:`FORMAT_VERSION`)."""
    id: RobotId
    """Sender's robot id; must equal the id in the key expression it was published on."""
    epoch: _Seq = 0
    """Sender's session: the wall-clock time its process started, microseconds since the Unix
    epoch. A restarted robot has a larger one, so its seq may start again from 0."""
    seq: _Seq
    """Sender's message counter, >= 0, strictly increasing within one epoch."""
    tick: _Int64
    """Control tick k this state belongs to (tick k starts at ``t0 + k h``)."""
    t: _FiniteFloat
    """Time of the state on the sender's clock, seconds."""
    pos: tuple[_FiniteFloat, _FiniteFloat]
    """Position [x, y], metres."""
    heading: _FiniteFloat
    """Heading, radians (counter-clockwise from the world x axis)."""
    vel: tuple[_FiniteFloat, _FiniteFloat]
    """Velocity [vx, vy], metres per second."""
    links: tuple[RobotId, ...] = Field(default=(), max_length=MAX_LINKS)
    """Ids of the robots the sender considers established links (the link handshake)."""
    mode: Mode = "run"
    """What the sender is doing (see :data:`Mode`)."""


class TruthMessage(_WireModel):
    """Ground-truth pose of a simulated robot, for the monitor's metrics (docs/design.md,
    Result metrics)."""

    v: Literal[2] = FORMAT_VERSION
    """Format version (:data:`FORMAT_VERSION`)."""
    id: RobotId
    """Robot id; must equal the id in the key expression."""
    t: _FiniteFloat
    """Time on the sender's clock, seconds."""
    pos: tuple[_FiniteFloat, _FiniteFloat]
    """True position [x, y], metres."""
    heading: _FiniteFloat
    """True heading, radians."""
    tick: _Int64 | None = None
    """The tick this pose belongs to (the start of step ``tick``); None: the receiver
    derives it from ``t`` (which a robot whose clock is off by half a tick defeats)."""


class EstopMessage(_WireModel):
    """Emergency stop of a whole swarm, latched by every robot until a release.

    Receivers treat ANY payload on the e-stop key that is not a valid release as a stop
    (see :func:`decode_estop`, agent.estop): a garbled e-stop must still stop the robots. A
    release counts only signed by an operator of the roster, fresh (agent.estop).
    """

    v: Literal[2] = FORMAT_VERSION
    """Format version (:data:`FORMAT_VERSION`)."""
    reset: bool = False
    """False: stop every robot and latch. True: release the latch."""
    sender: str = Field(default="", max_length=256)
    """Who sends it: the operator's roster name for a signed message (it must be the
    envelope's signer), else free-form for logs, e.g. ``"tether estop@host"``."""
    t: _FiniteFloat = 0.0
    """Time of sending, wall clock, seconds since the Unix epoch (a release must be newer
    than the latch it releases)."""
    nonce: _Seq = 0
    """Random per message: a release is accepted once."""


# ----------------------------------------------------------------------------- codec


def _pack(message: _WireModel) -> bytes:
    return msgpack.packb(message.model_dump(mode="python"), use_bin_type=True)


def encode_state(message: StateMessage) -> bytes:
    """Serialise a state to msgpack bytes (a map with the field names as keys)."""
    return _pack(message)


def encode_truth(message: TruthMessage) -> bytes:
    """Serialise a ground-truth pose to msgpack bytes."""
    return _pack(message)


def encode_estop(message: EstopMessage) -> bytes:
    """Serialise an e-stop or reset to msgpack bytes."""
    return _pack(message)


def _unpack_map(payload: bytes, max_payload_bytes: int) -> tuple[dict[str, Any] | None, str]:
    """Unpack one msgpack map, bounded in size. Returns (map, "") or (None, reason)."""
    if len(payload) > max_payload_bytes:
        return None, "oversize"
    try:
        # Limits make a hostile length prefix fail fast instead of allocating; arrays come
        # back as tuples so strict validation of the tuple fields applies.
        raw = msgpack.unpackb(
            payload,
            raw=False,
            use_list=False,
            strict_map_key=True,
            max_str_len=max_payload_bytes,
            max_bin_len=max_payload_bytes,
            max_array_len=MAX_LINKS + 16,
            max_map_len=64,
            max_ext_len=max_payload_bytes,
        )
    except Exception:  # msgpack raises several types (ExtraData, ValueError, ...)
        return None, "undecodable"
    if not isinstance(raw, dict):
        return None, "undecodable"
    return raw, ""


def _validate(model: type[_WireModel], raw: dict[str, Any]) -> tuple[Any, str]:
    """Validate a raw map against a model. Returns (message, "") or (None, reason)."""
    version = raw.get("v")
    if version is None:
        return None, "schema"
    if type(version) is not int or version != FORMAT_VERSION:
        return None, "wrong_version"
    try:
        return model.model_validate(raw, strict=True), ""
    except ValidationError as error:
        try:
            kinds = {detail["type"] for detail in error.errors()}
        except Exception:
            kinds = set()
        return None, ("non_finite" if "finite_number" in kinds else "schema")
    except Exception:  # defensive: validation of hostile input must never raise
        return None, "schema"


def open_signed(trust: Trust | None, key_expr: str, payload: bytes, max_payload_bytes: int = MAX_PAYLOAD_BYTES,
                *, robot: str | None = None, operator: bool = False,
                pair_mac: bool = False) -> tuple[bytes | None, str, Opened | None]:
    """The body of an envelope heard on ``key_expr`` if ``trust`` believes it (None:
    insecure; ``pair_mac``: a pair MAC for this node counts as a signature, see
    agent.identity): ``(body, "", opened)`` or ``(None, reason, None)``. Never raises."""
    if len(payload) > max_payload_bytes:
        return None, "oversize", None
    opened = (trust or _INSECURE).open(key_expr, payload, robot=robot, operator=operator, max_bytes=max_payload_bytes,
                                       pair_mac=pair_mac)
    if isinstance(opened, str):
        return None, opened, None
    return opened.body, "", opened


_INSECURE = Trust.insecure()


def decode_truth(
    key_robot_id: str, payload: bytes, max_payload_bytes: int = MAX_PAYLOAD_BYTES, *,
    trust: Trust | None = None, key_expr: str = "",
) -> tuple[TruthMessage | None, str]:
    """Decode a ground-truth message published under ``key_robot_id``'s key (``key_expr``,
    which its signature binds; ``trust`` None: insecure, nothing verified).

    Returns ``(message, "")`` or ``(None, reason)`` with a reason of
    :data:`REJECTION_REASONS`. Never raises.
    """
    body, reason, _ = open_signed(trust, key_expr, payload, max_payload_bytes, robot=key_robot_id)
    if body is None:
        return None, reason
    raw, reason = _unpack_map(body, max_payload_bytes)
    if raw is None:
        return None, reason
    message, reason = _validate(TruthMessage, raw)
    if message is None:
        return None, reason
    if message.id != key_robot_id:
        return None, "id_mismatch"
    return message, ""


def decode_estop(payload: bytes) -> EstopMessage:
    """Decode an e-stop message, believing it unverified (its envelope's signature is not
    checked: agent.estop does that for releases). Fail-safe: anything that is not a valid
    message comes back as a stop (``reset=False``, ``sender="<undecodable>"``). Never raises."""
    body, _, _ = open_signed(None, "", payload)
    message = decode_estop_body(body) if body is not None else None
    return message if message is not None else EstopMessage(reset=False, sender="<undecodable>")


def decode_estop_body(body: bytes) -> EstopMessage | None:
    """The e-stop message of an envelope's body, or None if it is not one. Never raises."""
    raw, _ = _unpack_map(body, MAX_PAYLOAD_BYTES)
    if raw is None:
        return None
    message, _ = _validate(EstopMessage, raw)
    return message


@dataclass
class _SenderHistory:
    epoch: int
    seq: int
    t: float
    pos: tuple[float, float]
    slack_m: float
    """What is left of the jump slack [m] (it refills at ``jump_slack_m`` per ``jump_refill_s``)."""
    payload: bytes = b""
    """The accepted payload, byte for byte (a beacon is the same bytes as its state)."""


class StateDecoder:
    """Decodes and validates the state messages one receiver hears (one per receiver).

    Checks, cheapest first: size, envelope, roster (``unknown_sender``), signature
    (``unsigned``, ``bad_signature``: ``trust``), format, then against what this sender said
    before: (epoch, seq) strictly increasing (replays and reordering are ``old_seq``; a
    restarted sender has a new, larger epoch and may count seq from 0 again), the jump check
    and the time window. Every rejection is counted in :attr:`rejections` by reason (see
    :data:`REJECTION_REASONS`). Not thread-safe: callers serialise calls (the transport
    holds a lock).

    The jump check bounds motion by elapsed time, not per message: within one epoch, a state
    may lie at most ``max_speed_mps * elapsed`` beyond the last accepted one, plus what is left
    of a slack of ``jump_slack_m`` (odometry corrections, clock jitter) that each excess uses up
    and that refills at ``jump_slack_m`` per ``jump_refill_s`` of the sender's time. So over
    any T seconds a sender's states move at most ``max_speed_mps * T + jump_slack_m * (1 +
    T / jump_refill_s)``, however many states it sends.
    """

    def __init__(
        self,
        max_speed_mps: float = 2.0,
        jump_slack_m: float = 0.5,
        max_payload_bytes: int = MAX_PAYLOAD_BYTES,
        clock: Callable[[], float] | None = None,
        max_clock_lead_s: float = 1.0,
        *,
        trust: Trust | None = None,
        max_age_s: float | None = None,
        jump_refill_s: float = 10.0,
    ) -> None:
        """
        :param max_speed_mps: fastest plausible speed of any robot, m/s.
        :param jump_slack_m: allowance for odometry corrections and clock jitter, metres.
        :param max_payload_bytes: payloads above this size are rejected unread, bytes.
        :param clock: the receiver's clock on the senders' time base (robot time, s); with
            it, a state stamped more than ``max_clock_lead_s`` ahead of it is rejected
            (``future_time``) and, with ``max_age_s``, one older than that (``expired``).
        :param max_clock_lead_s: allowed clock offset plus jitter between robots, s.
        :param trust: the roster the signatures are checked against (None: insecure, every
            well-formed state is believed, signed or not).
        :param max_age_s: states older than this on ``clock`` are rejected (None: any age).
        :param jump_refill_s: the jump slack refills fully in this much sender time, s.
        """
        if not (math.isfinite(max_speed_mps) and max_speed_mps > 0):
            raise ValueError(f"max_speed_mps must be finite and > 0, got {max_speed_mps}")
        if not (math.isfinite(jump_slack_m) and jump_slack_m >= 0):
            raise ValueError(f"jump_slack_m must be finite and >= 0, got {jump_slack_m}")
        if max_payload_bytes <= 0:
            raise ValueError(f"max_payload_bytes must be > 0, got {max_payload_bytes}")
        if not (math.isfinite(jump_refill_s) and jump_refill_s > 0):
            raise ValueError(f"jump_refill_s must be finite and > 0, got {jump_refill_s}")
        if max_age_s is not None and not (max_age_s > 0):
            raise ValueError(f"max_age_s must be > 0, got {max_age_s}")
        self.max_speed_mps = float(max_speed_mps)
        self.jump_slack_m = float(jump_slack_m)
        self.jump_refill_s = float(jump_refill_s)
        self.max_payload_bytes = int(max_payload_bytes)
        if not (math.isfinite(max_clock_lead_s) and max_clock_lead_s >= 0):
            raise ValueError(f"max_clock_lead_s must be finite and >= 0, got {max_clock_lead_s}")
        self.clock = clock
        self.max_clock_lead_s = float(max_clock_lead_s)
        self.max_age_s = max_age_s
        self.trust = trust if trust is not None else _INSECURE
        self.rejections: Counter[str] = Counter()
        """Rejected payloads by reason."""
        self.accepted = 0
        """Number of states accepted so far."""
        self.repeats = 0
        """Payloads identical, byte for byte, to the sender's last accepted one: a state and
        its beacon copy both heard while following changes, or a replay of the latest state.
        Not decoded, not delivered (so they keep no silent robot alive), not a rejection."""
        self._history: dict[str, _SenderHistory] = {}

    def decode(self, key_robot_id: str, payload: bytes, key_expr: str = "", pair_mac: bool = False) -> StateMessage | None:
        """Decode a payload heard on ``tether/<swarm>/robot/<key_robot_id>/state`` (or its
        beacon key, or in a datagram: with ``pair_mac``, a pair MAC for this receiver counts
        as the signature); ``key_expr`` is the state key its signature binds.

        Returns the state if it is well formed, signed by the robot named by the key (secure
        mode), newer than that sender's last accepted state and physically reachable from
        it; otherwise counts the reason in :attr:`rejections` and returns None (a byte-for-byte
        repeat of the last accepted state is counted in :attr:`repeats` instead). Never raises.
        """
        try:
            previous = self._history.get(key_robot_id)
            if previous is not None and previous.payload == payload:
                self.repeats += 1
                return None
            message, reason = self._check(key_robot_id, payload, key_expr, pair_mac)
        except Exception:  # defensive: nothing may escape into a Zenoh callback
            message, reason = None, "schema"
        if message is None:
            self.rejections[reason] += 1
            return None
        self.accepted += 1
        return message

    def _check(self, key_robot_id: str, payload: bytes, key_expr: str,
               pair_mac: bool = False) -> tuple[StateMessage | None, str]:
        body, reason, _ = open_signed(self.trust, key_expr, bytes(payload), self.max_payload_bytes,
                                      robot=key_robot_id, pair_mac=pair_mac)
        if body is None:
            return None, reason
        raw, reason = _unpack_map(body, self.max_payload_bytes)
        if raw is None:
            return None, reason
        message, reason = _validate(StateMessage, raw)
        if message is None:
            return None, reason
        if message.id != key_robot_id:
            return None, "id_mismatch"
        if self.clock is not None:
            now = self.clock()
            if message.t > now + self.max_clock_lead_s:
                return None, "future_time"
            if self.max_age_s is not None and message.t < now - self.max_age_s:
                return None, "expired"
        previous = self._history.get(message.id)
        slack = self.jump_slack_m
        if previous is not None and message.epoch <= previous.epoch:
            if message.epoch < previous.epoch or message.seq <= previous.seq:
                return None, "old_seq"
            elapsed_s = max(message.t - previous.t, 0.0)
            slack = min(self.jump_slack_m, previous.slack_m + self.jump_slack_m * elapsed_s / self.jump_refill_s)
            moved_m = math.hypot(message.pos[0] - previous.pos[0], message.pos[1] - previous.pos[1])
            excess_m = moved_m - self.max_speed_mps * elapsed_s
            if excess_m > slack:
                return None, "impossible_jump"
            slack -= max(excess_m, 0.0)
        self._history[message.id] = _SenderHistory(message.epoch, message.seq, message.t, message.pos, slack,
                                                    bytes(payload))
        return message, ""

    def forget(self, robot_id: str) -> None:
        """Drop what is known of one sender, so its next state is accepted whatever its
        epoch and seq (tests; the transport no longer calls it: a restarted sender has a new
        epoch, and a liveliness token, which anyone can declare, proves nothing)."""
        self._history.pop(robot_id, None)

    def last_accepted_seq(self, robot_id: str) -> int | None:
        """The seq of the last state accepted from ``robot_id``, or None."""
        previous = self._history.get(robot_id)
        return None if previous is None else previous.seq
