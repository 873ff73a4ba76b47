"""An in-memory transport: endpoints on a named in-process bus, as python-can's ``virtual``
interface is for CAN. For tests, and for running several agents in one process.

    with InMemoryTransport(swarm="s", robot_id="a") as a, InMemoryTransport(swarm="s", robot_id="b") as b:
        a.publish_state(state_of_a)
        b.latest_states()["a"]                  # (StateMessage, receive time s)
        b.alive_peers()                         # {"a"}

Endpoints of the same swarm on the same bus (``bus``, a name; a bus exists while it has
endpoints; without a name, an endpoint has a bus of its own) hear each other as over Zenoh: states are encoded and decoded through the
receiver's :class:`~agent.messages.StateDecoder`, beacons reach every robot and are ignored
where states are heard, liveliness tokens appear and vanish with the endpoints (counted per
key, as Zenoh aggregates them), the e-stop latches everyone, observers get raw samples.
Delivery is immediate, on the publisher's thread. Drops and partitions of the fault layer
apply; added delay is not modelled.

An endpoint is open from construction (like a python-can bus) until :meth:`close`.

For tests it also keeps what it published (:attr:`published`, :attr:`truths`,
:attr:`beacons`), gathered (:attr:`waits`) and followed (:attr:`follows`), runs
:attr:`on_wait` when a gather starts, takes states of robots that are not on the bus
(:meth:`put`), and lets a test write :attr:`peers`, :attr:`estop` and :attr:`network_up`.
With a manual clock (one with a ``sleep(seconds)`` method that advances it) waits are
virtual: a gather that misses a state advances the clock by its timeout instead of blocking.
"""
from __future__ import annotations

import threading
import time
from collections import Counter
from typing import Any, Callable, Collection, Iterable

from agent.identity import Trust
from agent.messages import StateDecoder, StateMessage, TruthMessage, encode_estop, encode_state, encode_truth
from agent.transport.base import PeerLiveness, TransportBase
from agent.transport.faults import FaultConfig, FaultLayer
from agent.transport.keys import alive_key, checked_key_chunk, estop_key, robot_key, truth_key
from agent.transport.observer import OBSERVED_TOPICS, Observation, ObservedTopic


class _Bus:
    """The endpoints on one named bus and the liveliness tokens they hold."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.endpoints: list[InMemoryTransport] = []
        self.tokens: Counter[tuple[str, str]] = Counter()  # (swarm, robot id) -> endpoints holding it


_buses: dict[str, _Bus] = {}
_buses_lock = threading.Lock()


def bus_endpoints(bus: str) -> list["InMemoryTransport"]:
    """The open endpoints on ``bus``, in joining order (empty: no such bus)."""
    with _buses_lock:
        return list(_buses[bus].endpoints) if bus in _buses else []


class InMemoryTransport(TransportBase):
    """One endpoint on an in-process bus, with the surface of the Zenoh transport.

    :param clock: source of receive times, seconds (a manual clock makes waits virtual).
    :param swarm: swarm name; only endpoints of the same swarm hear each other.
    :param robot_id: this robot's id; None for a listener or an observer, which holds no
        token. A listener that is not an observer may still publish states of any robot
        (a test standing in for whichever robot it runs).
    :param bus: name of the in-process bus to join; None: a bus of its own, which nobody
        else can join (a test double alone; nothing is left registered if it is not closed).
    :param faults: drops and partitions of received states (``added_delay_s`` must be 0).
    Other keyword parameters as :class:`~agent.transport.base.TransportBase`.
    """

    def __init__(
        self,
        clock: Callable[[], float] = time.monotonic,
        *,
        swarm: str = "memory",
        robot_id: str | None = None,
        bus: str | None = None,
        faults: FaultConfig = FaultConfig(),
        decoder: StateDecoder | None = None,
        subscribe_truth: bool = False,
        observe: Callable[[Observation], None] | None = None,
        observe_topics: Collection[ObservedTopic] = OBSERVED_TOPICS,
        trust: Trust | None = None,
    ) -> None:
        if faults.added_delay_s > 0.0:
            raise ValueError("the in-memory transport delivers at once: added_delay_s needs the Zenoh transport")
        super().__init__(swarm, robot_id, clock=clock, fault_layer=FaultLayer(faults), decoder=decoder,
                         subscribe_truth=subscribe_truth, observe=observe, observe_topics=observe_topics,
                         trust=trust)
        self.bus = bus
        sleep = getattr(clock, "sleep", None)
        self._sleep: Callable[[float], None] | None = sleep if callable(sleep) else None
        self._followed: frozenset[str] | None = None
        self._bus: _Bus | None = None
        self._closed = False
        self.network_up = True
        """What :meth:`connected` says while open (a test cuts the network with False)."""
        self.published: list[StateMessage] = []
        """Every state published here, oldest first."""
        self.beacons: list[int] = []
        """Ticks of the states also sent as beacons."""
        self.truths: list[TruthMessage] = []
        """Every truth published here."""
        self.waits: list[tuple[int, frozenset[str], float]] = []
        """Every gather: (tick, robots awaited, timeout s)."""
        self.follows: list[tuple[int, frozenset[str] | None]] = []
        """Every :meth:`follow` call: (states published before it, robots followed or None)."""
        self.on_wait: Callable[[int], None] = lambda tick: None
        """Runs when a gather of tick ``tick`` starts (a test plays the neighbours here)."""
        self.open()

    # -------------------------------------------------------------- lifecycle

    def open(self) -> None:
        """Join the bus (done by the constructor): this robot's token appears to the others,
        theirs to us."""
        if self._bus is not None:
            return
        if self._closed:
            raise RuntimeError("transport was closed; make a new one")
        with _buses_lock:
            bus = _Bus("") if self.bus is None else _buses.setdefault(self.bus, _Bus(self.bus))
            bus.endpoints.append(self)
            self._bus = bus
            tokens = [robot for (swarm, robot), count in bus.tokens.items() if swarm == self.swarm and count > 0]
            appeared = self.robot_id is not None and self._take_token(bus, +1)
        for robot in tokens:  # history: tokens older than us
            self._hear_token(robot, True)
        if appeared:
            for endpoint in self._others():
                endpoint._hear_token(self.robot_id, True)
        self.query_estop_latch()

    def query_estop_latch(self) -> None:
        """Ask the other endpoints of the swarm whether they are latched (agent.estop)."""
        if self.is_observer or self.robot_id is None or self._bus is None:
            self._latch_query_done()  # answered at once: nobody to ask
            return
        for endpoint in self._others():
            reply = None if endpoint.is_observer else endpoint._latch_reply()
            if reply is not None:
                self._receive_latch_reply(reply)
        self._latch_query_done()

    def close(self) -> None:
        """Leave the bus; this robot's token vanishes for the others. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        bus, self._bus = self._bus, None
        if bus is None:
            return
        with _buses_lock:
            others = [e for e in bus.endpoints if e is not self and e.swarm == self.swarm]
            bus.endpoints.remove(self)
            vanished = self.robot_id is not None and self._take_token(bus, -1)
            if not bus.endpoints and _buses.get(bus.name) is bus:
                del _buses[bus.name]
        if vanished:
            for endpoint in others:
                endpoint._hear_token(self.robot_id, False)

    def _take_token(self, bus: _Bus, change: int) -> bool:
        """Add or drop our hold on our token's key (bus lock held); True when the key
        appeared or vanished with it."""
        key = (self.swarm, self.robot_id)
        bus.tokens[key] += change
        if bus.tokens[key] <= 0:
            del bus.tokens[key]
            return True
        return change > 0 and bus.tokens[key] == 1

    @property
    def is_open(self) -> bool:
        """On the bus."""
        return self._bus is not None

    def _others(self) -> list["InMemoryTransport"]:
        bus = self._bus
        if bus is None:
            raise RuntimeError("transport is not open")
        with _buses_lock:
            return [e for e in bus.endpoints if e is not self and e.swarm == self.swarm]

    # ---------------------------------------------------------------- the surface

    def publish_state(self, message: StateMessage, beacon: bool = False) -> None:
        """Deliver this robot's state to every endpoint that follows it (and that it sends
        to: :meth:`send_states_to`, observers always; on a beacon tick every one); with
        ``beacon``, a copy to every endpoint."""
        sender = self._sender("state", message.id)
        others = self._others()
        self.published.append(message)
        if beacon:
            self.beacons.append(message.tick)
        payload = self._seal(self._state_key(message.id), encode_state(message))
        sending_to = self.sending_to
        for endpoint in others:
            if beacon or sending_to is None or endpoint.robot_id is None or endpoint.robot_id in sending_to:
                endpoint._hear_state(sender, payload, beacon=False)
            if beacon:
                endpoint._hear_state(sender, payload, beacon=True)

    def publish_truth(self, message: TruthMessage) -> None:
        """Deliver this robot's ground truth to the endpoints that subscribe to truths."""
        sender = self._sender("truth", message.id)
        others = self._others()
        self.truths.append(message)
        payload = self._seal(truth_key(self.swarm, message.id), encode_truth(message))
        for endpoint in others:
            endpoint._hear_truth(sender, payload)

    def publish_estop(self, reset: bool = False, sender: str | None = None) -> None:
        """Latch (or with ``reset`` release) the e-stop here and on every other endpoint."""
        if self.is_observer:
            raise RuntimeError("an observer publishes nothing")
        others = self._others()
        message = self._estop_message(reset, sender)
        self._apply_estop(message)
        payload = self._seal(estop_key(self.swarm), encode_estop(message))
        for endpoint in others:
            endpoint._hear_estop(payload)

    def estop_subscribers_present(self) -> bool:
        """Some other endpoint of the swarm hears the e-stop."""
        return self.is_open and any(not e.is_observer or "estop" in e._observe_topics for e in self._others())

    def follow(self, robot_ids: Iterable[str] | None) -> None:
        """Hear the states of ``robot_ids`` only (None: of every robot); recorded in
        :attr:`follows`."""
        self.follows.append((len(self.published), None if robot_ids is None else frozenset(robot_ids)))
        if robot_ids is None:
            self._followed = None
        else:
            self._followed = frozenset(checked_key_chunk("robot id", r) for r in robot_ids) - {self.robot_id}

    @property
    def followed(self) -> frozenset[str] | None:
        """Robots whose states we hear (None: every robot)."""
        return self._followed

    def connected(self) -> bool:
        """Open and :attr:`network_up`."""
        return self.is_open and self.network_up

    def wait_for_states(
        self, tick: int, robot_ids: Iterable[str], timeout_s: float
    ) -> dict[str, tuple[StateMessage, float]]:
        """Record the gather in :attr:`waits`, run :attr:`on_wait`, then wait as the Zenoh
        transport does; with a manual clock, advance it by ``timeout_s`` if some state of
        ``tick`` is missing instead of blocking."""
        wanted = frozenset(robot_ids)
        self.waits.append((tick, wanted, timeout_s))
        self.on_wait(tick)
        if self._sleep is None:
            return super().wait_for_states(tick, wanted, timeout_s)
        states = self.latest_states()
        if not all(r in states and states[r][0].tick >= tick for r in wanted):
            self._sleep(timeout_s)  # waited in vain until the deadline
        return self.latest_states()

    # ------------------------------------------------------------------ test hooks

    def put(self, robot: str, tick: int, pos: tuple[float, float], links: Iterable[str] = (),
            *, tick_s: float = 0.1) -> None:
        """Hear a state of ``robot`` (not on the bus: a test playing a neighbour), straight
        into the table, unvalidated: seq one more than its last, ``t = tick * tick_s``
        (seconds), standing still; its token counts as present if it was never seen."""
        with self._lock:
            previous = self._states.get(robot)
            message = StateMessage(id=robot, seq=previous[0].seq + 1 if previous else 0, tick=tick, t=tick * tick_s,
                                   pos=pos, heading=0.0, vel=(0.0, 0.0), links=tuple(sorted(links)))
            self._table_state(robot, message)
            self._peers.setdefault(robot, PeerLiveness(robot, True, self._clock(), None))

    @property
    def peers(self) -> dict[str, Any]:
        """The liveliness table itself, robot id -> :class:`PeerLiveness` (a test may write
        entries: anything with ``alive`` and ``vanished_s``)."""
        return self._peers

    @property
    def estop(self) -> bool:
        """The e-stop latch; a test sets it as if an e-stop (or reset) had arrived."""
        return self.estop_latched()

    @estop.setter
    def estop(self, latched: bool) -> None:
        self._apply_estop(self._estop_message(reset=not latched, sender="test"))

    # ------------------------------------------- receive side (the publisher's thread)

    def _sender(self, what: str, robot_id: str) -> str:
        if self.robot_id is None and not self.is_observer:
            return checked_key_chunk("robot id", robot_id)
        self._check_publishable(what, robot_id)
        return robot_id

    def _hear_state(self, sender: str, payload: bytes, beacon: bool) -> None:
        topic = "beacon" if beacon else "state"
        if self.is_observer:
            self._observed(topic, robot_key(self.swarm, sender, topic), payload)
        elif beacon and self.robot_id is None:
            return  # a listener does not subscribe to beacons
        elif (beacon or self._hears_states_of(sender)) and self._admit_state(sender, beacon):
            self._receive_state(sender, payload)

    def _hear_truth(self, sender: str, payload: bytes) -> None:
        if self.is_observer:
            self._observed("truth", robot_key(self.swarm, sender, "truth"), payload)
        elif self._subscribe_truth:
            self._receive_truth(sender, payload)

    def _hear_estop(self, payload: bytes) -> None:
        if self.is_observer:
            self._observed("estop", estop_key(self.swarm), payload)
        else:
            self._receive_estop(payload)

    def _hear_token(self, robot: str, present: bool) -> None:
        if self.is_observer:
            self._observed("alive", alive_key(self.swarm, robot), b"", put=present)
        elif robot != self.robot_id:
            self._receive_token(robot, present)
