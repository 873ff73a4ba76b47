"""What every transport has heard, and the surface the agent runtime uses.

:class:`TransportBase` keeps, for one agent (or tool), a small table, never a queue: the
latest accepted state per robot, the latest truth per robot (``subscribe_truth``), the
liveliness of every peer, the e-stop latch and receive counters. A concrete transport
(:class:`~agent.transport.zenoh_transport.Transport` over Zenoh,
:class:`~agent.transport.memory.InMemoryTransport` in process) only moves bytes: it calls the
``_receive_*`` methods here from its receive threads and implements opening, publishing and
following. The receive methods only decode, validate and write the table under a lock (a
few microseconds, and a signature check of ~50 us), never block and never raise. Receive
times come from an injected clock (default ``time.monotonic``, seconds).

Trust (agent.identity, docs/design.md, Trust): what is published goes out in an envelope
signed with the transport's key; what is received is believed only if the roster says its
signer may say it. A liveliness token of a robot not in the roster is ignored; a robot
is alive by its own signed states (agent.peers), its token only speeds up discovery.
"""
from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Collection, Iterable, Self

from agent.estop import EstopLatch, LatchEvent
from agent.identity import Trust
from agent.messages import EstopMessage, StateDecoder, StateMessage, TruthMessage, decode_truth
from agent.transport.estop_side import EstopSide
from agent.transport.faults import FaultLayer
from agent.transport.keys import checked_key_chunk, estop_key, state_key, truth_key
from agent.transport.observer import OBSERVED_TOPICS, Observation, ObservedTopic, checked_topics

# ------------------------------------------------------------------ snapshots


@dataclass(frozen=True)
class PeerLiveness:
    """What liveliness says about one peer. Times on the transport's clock, seconds."""

    robot_id: str
    alive: bool
    """Its liveliness token is present now."""
    appeared_s: float
    """When its token was last seen appearing (last seen alive, if ``alive`` is False)."""
    vanished_s: float | None
    """When its token went away (None while alive)."""


@dataclass(frozen=True)
class EstopStatus:
    """The e-stop latch. Times on the transport's clock, seconds."""

    latched: bool
    """Stop every motion until a reset."""
    changed_s: float | None
    """When the latch last changed (None: never)."""
    sender: str
    """Who last changed it: the operator who released it or whose signed stop closed it, or
    what an unverified stop claimed (``unverified '...'``)."""
    messages: int
    """E-stop and reset messages received (or published by this transport)."""
    since_s: float | None = None
    """Wall time [s] the latch last closed (None: never)."""


@dataclass(frozen=True)
class TransportStatistics:
    """Counters of what was heard since the transport opened."""

    states_received: int
    """State samples that reached the decoder (after the fault layer)."""
    states_accepted: int
    """Of those, accepted into the table."""
    rejections: Counter[str]
    """Rejected by validation, by reason (see ``agent.messages.REJECTION_REASONS``)."""
    injected_drops: Counter[str]
    """Dropped on purpose by the fault layer: ``drop``, ``partition``, ``delay_overflow``."""
    callback_errors: int
    """Unexpected exceptions caught in receive callbacks (a bug if not 0)."""
    duplicates: int
    """Beacons of robots whose states we hear anyway: ignored, not decoded (a beacon can come
    after the robot's next state, and would be taken for a replay, ``old_seq``); and
    payloads identical to the sender's last accepted state (``StateDecoder.repeats``: a
    beacon copy heard as following changes, or a replay of the latest state)."""
    truth_rejections: Counter[str]
    """Truth messages rejected (``subscribe_truth`` only), by reason of
    ``agent.messages.REJECTION_REASONS``: a simulated robot whose truth is refused is
    missing from the metrics."""
    estop_rejected: Counter[str] = field(default_factory=Counter)
    """Releases of the e-stop refused, by reason of ``agent.estop.RELEASE_REJECTIONS``."""
    tokens_ignored: int = 0
    """Liveliness tokens of ids not in the roster, ignored."""
    datagrams: Counter[str] = field(default_factory=Counter)
    """Datagram states (agent.transport.datagrams; empty without them): ``sent``,
    ``send_failed``, ``withheld`` (states not sent to a peer: ``send_states_to``),
    ``personal`` (frames with a pair MAC), ``received``, ``estop`` (e-stop frames handed to the latch),
    ``malformed`` (not a frame, or a robot id that is not one), ``other_swarm``, ``own`` (our own frame back), ``not_followed`` (a
    robot we do not follow, not on its beacon tick: not decoded), ``unresolved`` peers."""


# ------------------------------------------------------------------ the base


class TransportBase(EstopSide, ABC):
    """One agent's (or tool's) endpoint on the swarm's network and what it has heard.

    :param swarm: swarm name, the second chunk of every key.
    :param robot_id: this robot's id; None for a listener (tools) or an observer, which
        declares no liveliness token and cannot publish states.
    :param clock: source of receive times, seconds.
    :param fault_layer: drops and delays received states on purpose (None: no faults).
    :param decoder: validates received states (None: the default :class:`StateDecoder`).
    :param subscribe_truth: also keep the latest truth message per robot (tools).
    :param observe: observer mode: every sample goes raw to this callback (see
        agent.transport.observer); the tables stay empty. Needs ``robot_id`` None.
    :param observe_topics: what an observer subscribes to (default: every topic).
    :param trust: this node's key and the fleet roster (None: insecure, signs nothing and
        believes everything).
    """

    def __init__(
        self,
        swarm: str,
        robot_id: str | None,
        *,
        clock: Callable[[], float] = time.monotonic,
        fault_layer: FaultLayer | None = None,
        decoder: StateDecoder | None = None,
        subscribe_truth: bool = False,
        observe: Callable[[Observation], None] | None = None,
        observe_topics: Collection[ObservedTopic] = OBSERVED_TOPICS,
        trust: Trust | None = None,
    ) -> None:
        self.swarm = checked_key_chunk("swarm", swarm)
        self.robot_id = None if robot_id is None else checked_key_chunk("robot id", robot_id)
        if observe is not None and robot_id is not None:
            raise ValueError(f"an observer has no robot id (got {robot_id!r})")
        self.fault_layer = fault_layer if fault_layer is not None else FaultLayer()
        self._clock = clock
        self.trust = trust if trust is not None else Trust.insecure()
        self._decoder = decoder if decoder is not None else StateDecoder(trust=self.trust)
        self._latch = EstopLatch(self.trust)
        self._wall_clock: Callable[[], float] = time.time  # e-stop times are wall-clock (operators' t)
        self._subscribe_truth = subscribe_truth
        self._observe = observe
        self._observe_topics = checked_topics(observe_topics)

        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._states: dict[str, tuple[StateMessage, float]] = {}
        self._awaited: set[str] = set()  # robots a gather waits for (wait_for_states)
        self._awaited_tick = 0
        self._sending_to: frozenset[str] | None = None  # send_states_to
        self._truths: dict[str, tuple[TruthMessage, float]] = {}
        self._peers: dict[str, PeerLiveness] = {}
        self._estop = EstopStatus(latched=False, changed_s=None, sender="", messages=0)
        self._estop_events: list[LatchEvent] = []
        self.latch_queries_done = 0
        """Latch queries answered in full (every reply in, or timed out): before the first one
        a starting robot does not know whether its swarm is stopped."""
        self._tokens_ignored = 0
        self._states_received = 0
        self._duplicates = 0
        self._truth_rejections: Counter[str] = Counter()
        self._injected: Counter[str] = Counter()
        self._callback_errors = 0

    @property
    def is_observer(self) -> bool:
        """Observer mode: samples go raw to the ``observe`` callback, nothing is published."""
        return self._observe is not None

    # -------------------------------------------------------------- lifecycle

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @abstractmethod
    def open(self) -> None:
        """Join the network: subscribers first, then publishers, the liveliness token last."""

    @abstractmethod
    def close(self) -> None:
        """Leave the network. Safe to call twice, and after a failed :meth:`open`."""

    # -------------------------------------------------------------- what a concrete transport does

    @abstractmethod
    def publish_state(self, message: StateMessage, beacon: bool = False) -> None:
        """Publish this robot's state; with ``beacon``, on the beacon key too."""

    @abstractmethod
    def publish_truth(self, message: TruthMessage) -> None:
        """Publish this robot's ground-truth pose (simulated backends only)."""

    @abstractmethod
    def publish_estop(self, reset: bool = False, sender: str | None = None) -> None:
        """Stop every robot of the swarm (latched), or release the latch with ``reset``."""

    @abstractmethod
    def follow(self, robot_ids: Iterable[str] | None) -> None:
        """Hear the states of ``robot_ids`` only (None: of every robot, as at open)."""

    @property
    @abstractmethod
    def followed(self) -> frozenset[str] | None:
        """Robots whose states we hear (None: every robot)."""

    def send_states_to(self, robot_ids: Iterable[str] | None) -> None:
        """Send this robot's states to ``robot_ids`` only (None: to every node, as at open);
        beacons still go to every node, and so does every state to a node not known to be
        one of the other robots (a monitor, a robot not heard yet). The agent narrows it to
        the robots that may follow it (``agent.following``)."""
        self._sending_to = None if robot_ids is None else frozenset(robot_ids) - {self.robot_id}

    @property
    def sending_to(self) -> frozenset[str] | None:
        """The robots this robot's states are sent to (None: every node)."""
        return self._sending_to

    @abstractmethod
    def connected(self) -> bool:
        """This endpoint reaches some other node now."""

    def _hears_states_of(self, sender_id: str) -> bool:
        """We hear ``sender_id`` on its state key (so its beacons are copies)."""
        followed = self.followed
        return followed is None or sender_id in followed

    def _check_publishable(self, what: str, sender_id: str) -> None:
        if self._observe is not None:
            raise RuntimeError("an observer publishes nothing")
        if sender_id != self.robot_id:
            raise ValueError(f"{what} of {sender_id!r} published by robot {self.robot_id!r}")

    def _seal(self, key_expr: str, body: bytes) -> bytes:
        """``body`` in its envelope for ``key_expr``, signed with this node's key if it has one."""
        return self.trust.seal(key_expr, body)

    def _state_key(self, robot_id: str) -> str:
        """The key a state of ``robot_id`` is signed for (its beacons too)."""
        return state_key(self.swarm, robot_id)

    # ---------------------------------------------------------------- reading

    def latest_states(self) -> dict[str, tuple[StateMessage, float]]:
        """Latest accepted state per robot id, with its receive time (clock, seconds).
        A snapshot: later arrivals do not change the returned dict. A robot's entry stays
        after its token goes away (the caller decides stale/dead from the times)."""
        with self._lock:
            return dict(self._states)

    def wait_for_states(
        self, tick: int, robot_ids: Iterable[str], timeout_s: float
    ) -> dict[str, tuple[StateMessage, float]]:
        """Wait until every robot in ``robot_ids`` has a latest state with tick >= ``tick``,
        or ``timeout_s`` (real seconds) passes; return :meth:`latest_states` then.
        The gather step of a tick (docs/design.md, One tick)."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._changed:
            # The receive side strikes arrivals off this set and wakes us once, when it is
            # empty (not once per message: at 25 robots that was 24 wake-ups a tick).
            self._awaited = {r for r in robot_ids if r not in self._states or self._states[r][0].tick < tick}
            self._awaited_tick = tick
            try:
                while self._awaited:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    self._changed.wait(remaining)
            finally:
                self._awaited = set()
            return dict(self._states)

    def latest_truths(self) -> dict[str, tuple[TruthMessage, float]]:
        """Latest truth message per robot id with its receive time (``subscribe_truth``)."""
        with self._lock:
            return dict(self._truths)

    def alive_peers(self) -> set[str]:
        """Ids of the other robots whose liveliness token is present now."""
        with self._lock:
            return {r for r, p in self._peers.items() if p.alive and r != self.robot_id}

    def peer_liveness(self) -> dict[str, PeerLiveness]:
        """Liveliness of every other robot ever seen, alive or gone."""
        with self._lock:
            return {r: p for r, p in self._peers.items() if r != self.robot_id}

    def rejections(self) -> Counter[str]:
        """State messages rejected by validation, by reason (a copy)."""
        with self._lock:
            return Counter(self._decoder.rejections)

    def statistics(self) -> TransportStatistics:
        """All receive counters (a snapshot)."""
        with self._lock:
            return TransportStatistics(
                states_received=self._states_received,
                states_accepted=self._decoder.accepted,
                rejections=Counter(self._decoder.rejections),
                injected_drops=+self._injected,
                callback_errors=self._callback_errors,
                duplicates=self._duplicates + self._decoder.repeats,
                truth_rejections=Counter(self._truth_rejections),
                estop_rejected=Counter(self._latch.rejected),
                tokens_ignored=self._tokens_ignored,
            )

    # ------------------------------------------------ receive side (receive threads)
    # Rules: no network calls, no blocking, no exception escapes.

    def _admit_state(self, sender_id: str, beacon: bool) -> bool:
        """Whether a state (or beacon) sample from ``sender_id`` goes on to be decoded:
        not a beacon copy of a robot we hear anyway, not dropped by the fault layer. Asked
        before its payload is copied; what it turns away is counted."""
        if beacon and self._hears_states_of(sender_id):
            # A copy (and, on its own callback thread, it may even come after the next state).
            with self._lock:
                self._duplicates += 1
            return False
        verdict = self.fault_layer.decide(sender_id)
        if verdict is not None:
            self._count_injected(verdict)
            return False
        return True

    def _receive_state(self, sender_id: str, payload: bytes, source: tuple | None = None) -> None:
        """Decode a state heard on ``sender_id``'s key and table it if it is accepted (and
        then, for a datagram, learn its ``source`` address: :meth:`_accepted_from`)."""
        try:
            with self._lock:
                self._states_received += 1
                message = self._decoder.decode(sender_id, payload, self._state_key(sender_id),
                                               pair_mac=source is not None)  # a datagram may carry a pair MAC
                if message is not None:
                    self._table_state(sender_id, message)
            if message is not None and source is not None:
                self._accepted_from(sender_id, source)
        except Exception:
            self._count_callback_error()

    def _accepted_from(self, sender_id: str, source: tuple) -> None:
        """A state of ``sender_id`` that came as a datagram from ``source`` was accepted
        (transports with datagram links learn the address; others have none)."""

    def _table_state(self, sender_id: str, message: StateMessage) -> None:
        """Make ``message`` the latest state of ``sender_id`` (lock held) and wake a gather
        waiting for it."""
        self._states[sender_id] = (message, self._clock())
        if sender_id in self._awaited and message.tick >= self._awaited_tick:
            self._awaited.discard(sender_id)
            if not self._awaited:
                self._changed.notify_all()

    def _receive_truth(self, robot_id: str, payload: bytes) -> None:
        """Decode a truth heard on ``robot_id``'s key and table it, or count why not."""
        try:
            message, reason = decode_truth(robot_id, payload, trust=self.trust,  # counts oversize payloads too
                                           key_expr=truth_key(self.swarm, robot_id))
            with self._lock:
                if message is None:
                    self._truth_rejections[reason] += 1
                else:
                    self._truths[robot_id] = (message, self._clock())
        except Exception:
            self._count_callback_error()

    def _receive_token(self, robot_id: str, present: bool) -> None:
        """``robot_id``'s liveliness token appeared (``present``) or went away."""
        try:
            now_s = self._clock()
            with self._lock:
                if not self.trust.knows_robot(robot_id):
                    self._tokens_ignored += 1  # a ghost's token: not one of the fleet
                    return
                previous = self._peers.get(robot_id)
                if present:
                    self._peers[robot_id] = PeerLiveness(robot_id, True, now_s, None)
                else:
                    appeared_s = previous.appeared_s if previous is not None else now_s
                    self._peers[robot_id] = PeerLiveness(robot_id, False, appeared_s, now_s)
                # No decoder.forget: anyone can declare or drop a token; a restarted robot
                # signs a new, larger epoch instead.
                self._changed.notify_all()
        except Exception:
            self._count_callback_error()

    def _observed(self, topic: ObservedTopic, key: str, payload: bytes, put: bool = True) -> None:
        """Hand one raw sample to the observer callback."""
        try:
            if topic in self._observe_topics and self._observe is not None:
                self._observe(Observation(topic, key, payload, self._clock(), put))
        except Exception:
            self._count_callback_error()

    def _count_injected(self, reason: str) -> None:
        with self._lock:
            self._injected[reason] += 1

    def _count_callback_error(self) -> None:
        with self._lock:
            self._callback_errors += 1
