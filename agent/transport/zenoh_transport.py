"""The Zenoh transport of one agent (or observer): one ``zenoh.Session``, its publishers,
subscribers and liveliness token; what arrives goes into the table of
:class:`~agent.transport.base.TransportBase`.

Wire format and keys: docs/design.md, Wire format; agent.transport.keys. A robot::

    with Transport(config, swarm="paper9", robot_id="r1") as transport:
        transport.publish_state(state)
        states = transport.wait_for_states(tick, transport.alive_peers(), timeout_s=0.04)

An observer (``tether monitor``), handed every sample raw (agent.transport.observer)::

    queue = ObservationQueue(capacity=200_000)
    with Transport(config, swarm="paper9", robot_id=None, observe=queue.put) as observer:
        queue.wait(0.1)
        for observation in queue.drain(): ...

Always close a transport (``with``, or ``close()`` in a ``finally``): zenoh-python 1.10
hangs interpreter exit when a session with callback subscribers is left open (measured;
an ``atexit`` hook does not help).
"""
from __future__ import annotations

import dataclasses
import time
from collections import Counter
from typing import Any, Callable, Collection, Iterable

import zenoh

from agent.identity import Trust
from agent.messages import MAX_PAYLOAD_BYTES, StateDecoder, StateMessage, TruthMessage, encode_estop, encode_state, encode_truth
from agent.transport.base import TransportBase, TransportStatistics
from agent.transport.datagrams import DatagramLink, decode_frame, encode_frame
from agent.transport.faults import DelayLine, FaultLayer
from agent.transport.keys import (
    all_robots_key,
    alive_key,
    beacon_key,
    checked_key_chunk,
    estop_key,
    estop_latch_key,
    is_robot_id,
    robot_id_from_key,
    state_key,
    truth_key,
)
from agent.transport.observer import MAX_OBSERVED_PAYLOAD_BYTES, OBSERVED_TOPICS, Observation, ObservedTopic
from agent.transport.zenoh_config import TransportConfig, build_zenoh_config


class _LatchQueries:
    """The e-stop key and the latch query over Zenoh (mixed into :class:`Transport`):
    agent.estop decides, agent.transport.estop_side keeps the latch."""

    _session: Any
    _closed: bool
    swarm: str
    is_observer: bool

    # Its methods use _receive_estop, _receive_latch_reply, _latch_reply, _latch_query_done
    # (agent.transport.estop_side) and _count_callback_error (the base) of the transport.

    def query_estop_latch(self, timeout_s: float = 2.0) -> None:
        """Ask every latched node of the swarm (their answers latch this one). Returns at
        once; the answers arrive on a Zenoh thread. A node that starts while its swarm is
        stopped starts stopped: the runtime asks again each tick of start-up, as peers are
        discovered. Call from the tick loop's thread, never from a callback."""
        session = self._session
        if session is None or self._closed or self.is_observer:
            return
        try:
            handler = zenoh.handlers.Callback(self._on_latch_reply, self._latch_query_done)
            session.get(estop_latch_key(self.swarm), handler, target=zenoh.QueryTarget.ALL,
                        consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s,
                        allowed_destination=zenoh.Locality.REMOTE)
        except Exception:
            self._count_callback_error()
            self._latch_query_done()

    def _on_estop_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            payload = sample.payload
            # Fail-safe: an oversized or garbled message on the e-stop key still stops.
            data = payload.to_bytes() if len(payload) <= MAX_PAYLOAD_BYTES else b""
            self._receive_estop(data)
        except Exception:
            self._count_callback_error()

    def _on_latch_query(self, query: zenoh.Query) -> None:
        try:
            reply = self._latch_reply()
            if reply is not None:
                query.reply(estop_latch_key(self.swarm), reply)
        except Exception:
            self._count_callback_error()

    def _on_latch_reply(self, reply: zenoh.Reply) -> None:
        try:
            ok = reply.ok
            if ok is not None and len(ok.payload) <= 4096:
                self._receive_latch_reply(ok.payload.to_bytes())
        except Exception:
            self._count_callback_error()


class Transport(_LatchQueries, TransportBase):
    """One agent's (or observer's) Zenoh session and what it has heard. A context manager.

    :param config: how to join the network; its ``faults`` build the fault layer.
    :param swarm: swarm name, the second chunk of every key.
    :param robot_id: this robot's id; None for a listener (tools) or an observer.
    Keyword parameters as :class:`~agent.transport.base.TransportBase`; ``clock`` defaults
    to ``time.monotonic`` (seconds), ``fault_layer`` replaces the one built from
    ``config.faults`` (tests).
    """

    def __init__(self, config: TransportConfig, swarm: str, robot_id: str | None, *,
                 clock: Callable[[], float] = time.monotonic, fault_layer: FaultLayer | None = None,
                 decoder: StateDecoder | None = None, subscribe_truth: bool = False,
                 observe: Callable[[Observation], None] | None = None,
                 observe_topics: Collection[ObservedTopic] = OBSERVED_TOPICS, trust: Trust | None = None) -> None:
        super().__init__(
            swarm, robot_id, clock=clock,
            fault_layer=fault_layer if fault_layer is not None else FaultLayer(config.faults),
            decoder=decoder, subscribe_truth=subscribe_truth, observe=observe, observe_topics=observe_topics,
            trust=trust,
        )
        self.config = config
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        # zenoh.Publisher each, once open (None: not declared, e.g. an observer's).
        self._state_publisher = self._beacon_publisher = self._truth_publisher = self._estop_publisher = None
        # Whose states we subscribe to: the wildcard subscriber (every robot), or one
        # subscriber per followed robot (see follow()).
        self._all_states_subscriber: Any = None
        self._state_subscribers: dict[str, Any] = {}
        # Key expressions of the state and beacon subscribers not undeclared: a sample the
        # Zenoh thread queued for a subscriber just before it went is dropped, not delivered
        # twice (its replacement may deliver the same state: taken for a replay, old_seq).
        self._live_subscriptions: set[str] = set()
        self._delay_line: DelayLine | None = None
        # Datagram states (config.datagrams; agents only): states and beacons arrive on
        # this UDP link instead of Zenoh subscribers; follow() then only filters them.
        self._datagrams: DatagramLink | None = None
        self._datagram_followed: frozenset[str] | None = None
        self._datagram_counts: Counter[str] = Counter()
        self._closed = False

    # -------------------------------------------------------------- lifecycle

    def open(self) -> None:
        """Open the session and declare subscribers, publishers and the token.

        Raises ValueError for a bad configuration and ``zenoh.ZError`` if Zenoh cannot
        open (e.g. a listen port in use); then nothing is left running."""
        if self._session is not None:
            return
        if self._closed:
            raise RuntimeError("transport was closed; make a new one")
        session = zenoh.open(build_zenoh_config(self.config))
        self._session = session
        try:
            if self.is_observer:
                self._entities += declare_observer_subscribers(
                    session, self.swarm, self._observe_topics, self._on_observed_sample)
            else:
                # Only once the session is open (close() stops it), before what feeds it.
                self._delay_line = DelayLine(self._receive_state)
                if self.config.datagrams is not None and self.robot_id is not None:
                    self._datagrams = DatagramLink(self.config.datagrams, self._on_datagram)
                    self._datagrams.open()
                self._declare(session)
        except BaseException:
            self.close()
            raise

    def _declare(self, session: zenoh.Session) -> None:
        liveliness = session.liveliness()
        # Subscribers first, so nothing published right after open() is missed locally.
        if self._datagrams is None:
            self._all_states_subscriber = self._declare_state_subscriber(session, all_robots_key(self.swarm, "state"))
            if self.robot_id is not None:
                self._entities.append(self._declare_state_subscriber(session, all_robots_key(self.swarm, "beacon")))
        self._entities.append(liveliness.declare_subscriber(
            all_robots_key(self.swarm, "alive"), self._on_liveliness_sample, history=True))
        self._entities.append(session.declare_subscriber(
            estop_key(self.swarm), self._on_estop_sample, allowed_origin=zenoh.Locality.REMOTE))
        if self._subscribe_truth:
            self._entities.append(session.declare_subscriber(all_robots_key(self.swarm, "truth"),
                                                             self._on_truth_sample))
        # E-stop: reliable and never dropped under congestion; reaches remote robots only
        # (publish_estop sets our own latch directly).
        self._estop_publisher = session.declare_publisher(
            estop_key(self.swarm), congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME, reliability=zenoh.Reliability.RELIABLE,
            allowed_destination=zenoh.Locality.REMOTE,
        )
        self._entities.append(self._estop_publisher)
        if self.robot_id is None:
            return
        # States: a late state is worthless, so drop rather than block the tick loop;
        # express skips batching (lower latency). Best effort: on a link with a best-effort
        # path (zenoh_config.swarm_endpoints: QUIC datagrams) a lost state stays lost
        # instead of holding back the next ones; over TCP alone it rides TCP as before.
        self._state_publisher, self._beacon_publisher = (
            session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                      priority=zenoh.Priority.INTERACTIVE_HIGH, express=True,
                                      reliability=zenoh.Reliability.BEST_EFFORT)
            for key in (state_key(self.swarm, self.robot_id), beacon_key(self.swarm, self.robot_id))
        )
        # Truths (simulated backends, for the monitor's metrics) are measurements: reliable.
        self._truth_publisher = session.declare_publisher(
            truth_key(self.swarm, self.robot_id), congestion_control=zenoh.CongestionControl.DROP, express=True,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._entities += [self._state_publisher, self._beacon_publisher, self._truth_publisher]
        self._state_heard, self._beacon_heard, self._truth_heard = (
            Heard(publisher, self._entities) for publisher in
            (self._state_publisher, self._beacon_publisher, self._truth_publisher))
        # Every latched robot answers "latched since, by" here (agent.estop).
        self._entities.append(session.declare_queryable(estop_latch_key(self.swarm), self._on_latch_query,
                                                        allowed_origin=zenoh.Locality.REMOTE))
        # The token last: once peers see us alive, our subscribers already exist.
        self._entities.append(liveliness.declare_token(alive_key(self.swarm, self.robot_id)))
        self.query_estop_latch()

    def _declare_state_subscriber(self, session: zenoh.Session, key: str) -> Any:
        self._live_subscriptions.add(key)
        return session.declare_subscriber(key, lambda sample: self._on_state_sample(sample, key),
                                          allowed_origin=zenoh.Locality.REMOTE)

    def _undeclare_state_subscriber(self, subscriber: Any) -> None:
        self._live_subscriptions.discard(str(subscriber.key_expr))
        subscriber.undeclare()

    def follow(self, robot_ids: Iterable[str] | None) -> None:
        """Subscribe to the states of ``robot_ids`` only (None: of every robot, as at open).

        Robots out of reach need not be heard every tick: their beacons (every robot hears
        every beacon) say where they are. Following a few robots instead of the whole swarm
        cuts what Zenoh sends and delivers to this robot from N - 1 states a tick to its
        neighbourhood. A robot that stays followed keeps its subscriber; when switching
        between all and some, the old subscribers go first (a sample matched by both would
        be taken for a replay), so a state sent at that instant can be missed, as if lost.
        Call from the tick loop's thread; it calls Zenoh, so never from a callback."""
        session = self._session
        if session is None or self._closed or self.is_observer:
            return
        wanted = None if robot_ids is None else {checked_key_chunk("robot id", r) for r in robot_ids} - {self.robot_id}
        if wanted == self.followed:
            return
        if self._datagrams is not None:  # every peer sends us every state: only filter
            self._datagram_followed = None if wanted is None else frozenset(wanted)
            return
        if wanted is None:
            for subscriber in self._state_subscribers.values():
                self._undeclare_state_subscriber(subscriber)
            self._state_subscribers.clear()
            self._all_states_subscriber = self._declare_state_subscriber(session, all_robots_key(self.swarm, "state"))
            return
        if self._all_states_subscriber is not None:
            self._undeclare_state_subscriber(self._all_states_subscriber)
            self._all_states_subscriber = None
        for robot in sorted(set(self._state_subscribers) - wanted):
            self._undeclare_state_subscriber(self._state_subscribers.pop(robot))
        for robot in sorted(wanted - set(self._state_subscribers)):
            self._state_subscribers[robot] = self._declare_state_subscriber(session, state_key(self.swarm, robot))

    @property
    def followed(self) -> frozenset[str] | None:
        """Robots whose states we subscribe to (None: every robot, and an observer)."""
        if self._datagrams is not None:
            return self._datagram_followed
        if self._all_states_subscriber is not None or self.is_observer:
            return None
        return frozenset(self._state_subscribers)

    def _hears_states_of(self, sender_id: str) -> bool:
        if self._datagrams is not None:
            return super()._hears_states_of(sender_id)  # by `followed`, the datagram filter
        return self._all_states_subscriber is not None or sender_id in self._state_subscribers

    def close(self) -> None:
        """Undeclare everything and close the session. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        session, self._session = self._session, None
        if session is not None:
            try:
                session.close()  # undeclares every entity; no callback runs after it
            except Exception:
                pass
        self._entities.clear()
        self._all_states_subscriber = None
        self._state_subscribers.clear()
        self._live_subscriptions.clear()
        if self._datagrams is not None:
            self._datagrams.close()
            self._datagrams = None
        if self._delay_line is not None:
            self._delay_line.stop()
            self._delay_line = None

    @property
    def is_open(self) -> bool:
        """The session is open."""
        return self._session is not None and not self._closed

    @property
    def session(self) -> zenoh.Session:
        """The underlying Zenoh session (for tools; the agent should not need it)."""
        if self._session is None:
            raise RuntimeError("transport is not open")
        return self._session

    def connected(self) -> bool:
        """This session has a Zenoh session with at least one router or peer now. False
        for a client whose router is gone (restarting, out of reach): then every other
        robot's token vanishes at once although nobody died."""
        session = self._session
        if session is None:
            return False
        try:
            info = session.info
            return bool(info.routers_zid()) or bool(info.peers_zid())
        except Exception:
            return True  # cannot tell: do not stop deciding who is dead

    # ------------------------------------------------------------- publishing

    def publish_state(self, message: StateMessage, beacon: bool = False) -> None:
        """Publish this robot's state (never blocks on congestion: drops instead); with
        ``beacon``, the same bytes on the beacon key too (every robot hears those)."""
        if self._state_publisher is None:
            raise RuntimeError("transport is not open or has no robot id")
        self._check_publishable("state", message.id)
        key, body = self._state_key(message.id), encode_state(message)
        signed: list[bytes] = []

        def payload() -> bytes:  # signed once, when first needed (a beacon is signed as the state)
            if not signed:
                signed.append(self._seal(key, body))
            return signed[0]

        if self._datagrams is not None:  # a beacon to every peer, a state to those it is sent to
            header, seal_for = encode_frame(self.swarm, message.id, beacon, b""), self.trust.pair_sealer(key, body)

            def personal(robot_id: str) -> bytes | None:  # a pair MAC for a robot we know: no signature to wait for
                sealed = seal_for(robot_id)
                return None if sealed is None else header + sealed

            self._datagrams.send(lambda: encode_frame(self.swarm, message.id, beacon, payload()),
                                 None if beacon else self.sending_to, personal)
        # On Zenoh too, signed, for the monitor and tools (and, without datagrams, for every
        # robot): only if some subscriber matches, so nobody listening costs no signature.
        if self._state_heard.now:
            self._state_publisher.put(payload())
        if beacon and self._beacon_heard.now:
            self._beacon_publisher.put(payload())

    def publish_truth(self, message: TruthMessage) -> None:
        """Publish this robot's ground-truth pose (simulated backends only)."""
        if self._truth_publisher is None:
            raise RuntimeError("transport is not open or has no robot id")
        self._check_publishable("truth", message.id)
        if self._truth_heard.now:  # the monitor's; nobody listening costs no signature
            self._truth_publisher.put(self._seal(truth_key(self.swarm, message.id), encode_truth(message)))

    def publish_estop(self, reset: bool = False, sender: str | None = None) -> None:
        """Stop every robot of the swarm (latched), or release the latch with ``reset``.

        Latches (or releases) this transport's own e-stop at once, then publishes once,
        reliably. Remote robots that are still being discovered may miss a single message:
        callers that must reach everyone repeat it (``tether estop`` does)."""
        if self._estop_publisher is None:
            raise RuntimeError("an observer publishes nothing" if self.is_observer else "transport is not open")
        message = self._estop_message(reset, sender)
        self._apply_estop(message)
        self._estop_publisher.put(self._seal(estop_key(self.swarm), encode_estop(message)))

    def estop_subscribers_present(self) -> bool:
        """Some other node subscribes to this swarm's e-stop key."""
        if self._estop_publisher is None:
            return False
        return bool(self._estop_publisher.matching_status.matching)

    # ------------------------------------------- Zenoh callbacks (Zenoh threads)
    # Rules: no Zenoh calls, no blocking, no exception escapes.

    def _on_state_sample(self, sample: zenoh.Sample, subscription: str) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT or subscription not in self._live_subscriptions:
                return  # a sample queued for a subscriber that is gone
            key = str(sample.key_expr)
            beacon = key.endswith("/beacon")
            sender_id = robot_id_from_key(key, self.swarm, "beacon" if beacon else "state")
            if sender_id is None or not self._admit_state(sender_id, beacon):
                return
            # Oversize payloads are rejected by the decoder from their length alone, but
            # copying them first is a waste: give it an oversize stand-in instead.
            payload_zbytes = sample.payload
            if len(payload_zbytes) > self._decoder.max_payload_bytes:
                payload = b"\x00" * (self._decoder.max_payload_bytes + 1)
            else:
                payload = payload_zbytes.to_bytes()
            self._deliver_state(sender_id, payload)
        except Exception:
            self._count_callback_error()

    def _deliver_state(self, sender_id: str, payload: bytes, source: tuple | None = None) -> None:
        """Hand an admitted state to the decoder, now or after the fault layer's delay
        (``source``: the datagram's sender address, learned if the state is accepted)."""
        delay_s = self.fault_layer.added_delay_s
        if delay_s > 0.0 and self._delay_line is not None:
            if self._delay_line.push(delay_s, sender_id, payload, source):
                self._count_injected("delay_overflow")
        else:
            self._receive_state(sender_id, payload, source)

    def _accepted_from(self, sender_id: str, source: tuple) -> None:
        datagrams = self._datagrams
        if datagrams is not None:
            datagrams.learn(sender_id, source)

    def _on_datagram(self, data: bytes, source: tuple) -> None:
        # On the datagram link's receive thread. A frame names its sender; its envelope is
        # signed for that sender's state key, so the decoder checks the frame's claim.
        try:
            frame = decode_frame(data)
            if frame is not None and frame.estop and frame.swarm == self.swarm:
                with self._lock:
                    self._datagram_counts["estop"] += 1
                # As on the e-stop key: fail-safe, an oversized or garbled message still stops.
                self._receive_estop(frame.payload if len(frame.payload) <= MAX_PAYLOAD_BYTES else b"")
                return
            verdict = None
            if frame is None or not is_robot_id(frame.robot_id):
                verdict = "malformed"
            elif frame.swarm != self.swarm:
                verdict = "other_swarm"
            elif frame.robot_id == self.robot_id:
                verdict = "own"
            elif not frame.beacon and not self._hears_states_of(frame.robot_id):
                verdict = "not_followed"  # a robot out of reach: its beacon tick will come
            if verdict is not None:
                with self._lock:
                    self._datagram_counts[verdict] += 1
                return
            if not self._admit_state(frame.robot_id, beacon=False):
                return
            self._deliver_state(frame.robot_id, frame.payload, source)
        except Exception:
            self._count_callback_error()

    def statistics(self) -> TransportStatistics:
        """All receive counters (a snapshot), the datagram link's included."""
        statistics = super().statistics()
        datagrams = self._datagrams
        if datagrams is None and not self._datagram_counts:
            return statistics
        with self._lock:
            counts = +self._datagram_counts
        if datagrams is not None:
            counts.update(datagrams.counters())
        return dataclasses.replace(statistics, datagrams=counts)

    def _on_liveliness_sample(self, sample: zenoh.Sample) -> None:
        # Zenoh aggregates tokens per key: one PUT when the first token of a key appears,
        # one DELETE when the last goes (a restarted robot's new token keeps it alive even
        # if the old one's lease has not run out yet).
        try:
            robot_id = robot_id_from_key(str(sample.key_expr), self.swarm, "alive")
            if robot_id is not None:
                self._receive_token(robot_id, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            self._count_callback_error()

    def _on_truth_sample(self, sample: zenoh.Sample) -> None:
        try:
            robot_id = robot_id_from_key(str(sample.key_expr), self.swarm, "truth")
            if sample.kind != zenoh.SampleKind.PUT or robot_id is None:
                return
            payload = sample.payload
            # Too big to be a truth: rejected from its length (an oversize stand-in), not copied.
            data = payload.to_bytes() if len(payload) <= MAX_PAYLOAD_BYTES else b"\x00" * (MAX_PAYLOAD_BYTES + 1)
            self._receive_truth(robot_id, data)
        except Exception:
            self._count_callback_error()

    def _on_observed_sample(self, sample: zenoh.Sample, topic: ObservedTopic) -> None:
        try:
            payload = sample.payload
            data = payload.to_bytes() if len(payload) <= MAX_OBSERVED_PAYLOAD_BYTES else b""
            self._observed(topic, str(sample.key_expr), data, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            self._count_callback_error()


class Heard:
    """Whether some subscriber matches a publisher's key (Zenoh's matching status; a
    subscriber it does not know of yet would not be routed to either), kept up to date by a
    matching listener, so a publish asks a Python attribute, not Zenoh (asking Zenoh took
    50 us a call in the agent, three calls a tick). True if that cannot be told."""

    def __init__(self, publisher: zenoh.Publisher, entities: list[Any]) -> None:
        self.now = True  # stays so if Zenoh cannot tell
        try:
            entities.append(publisher.declare_matching_listener(self._changed))
            self.now = bool(publisher.matching_status.matching)  # after the listener: no change missed
        except Exception:
            pass

    def _changed(self, status: zenoh.MatchingStatus) -> None:  # a Zenoh thread
        try:
            self.now = bool(status.matching)
        except Exception:
            self.now = True


def declare_observer_subscribers(
    session: zenoh.Session, swarm: str, topics: Collection[ObservedTopic],
    on_sample: Callable[[zenoh.Sample, ObservedTopic], None],
) -> list[Any]:
    """Observer mode: one raw subscriber per observed topic (liveliness with history, so
    tokens older than the observer are seen), calling ``on_sample(sample, topic)``."""
    entities = []
    for topic in sorted(topics):
        def callback(sample: zenoh.Sample, topic: ObservedTopic = topic) -> None:
            on_sample(sample, topic)

        if topic == "alive":
            entities.append(session.liveliness().declare_subscriber(all_robots_key(swarm, "alive"), callback,
                                                                    history=True))
        elif topic == "estop":
            entities.append(session.declare_subscriber(estop_key(swarm), callback))
        else:
            entities.append(session.declare_subscriber(all_robots_key(swarm, topic), callback))
    return entities
