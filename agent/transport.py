"""Zenoh transport of one agent: state pub/sub, liveliness discovery, e-stop (DESIGN.md 5).

One :class:`Transport` owns one ``zenoh.Session``::

    config = TransportConfig(connect=["tcp/10.0.0.1:7447"], mode="client")
    with Transport(config, swarm="paper9", robot_id="r1") as transport:
        transport.publish_state(state)
        table = transport.latest_states()      # {robot id: (StateMessage, receive time s)}
        alive = transport.alive_peers()         # {robot id, ...}
        if transport.estop_latched(): ...

What arrives is kept as a small table, never as a queue: the latest accepted state per
robot, the liveliness of every peer, and the e-stop latch. Zenoh calls our callbacks on its
own threads; they only decode, validate and write the table under a lock (a few
microseconds), never call back into Zenoh and never block. Receive times come from an
injected clock (default ``time.monotonic``, seconds).

Between Zenoh and the table sits a :class:`FaultLayer` (drop probability, added delay,
partitions, seeded) so tests and ``tether launch --drop P`` can degrade the network on
purpose. It acts on state samples only: e-stop, liveliness and truth always pass, so a
partitioned (``deaf_to``) peer goes stale, not dead; kernel-level faults (netns tests) are
what exercise the liveliness lease.

Always close a transport (``with``, or ``close()`` in a ``finally``): zenoh-python 1.10
hangs interpreter exit when a session with callback subscribers is left open (measured;
an ``atexit`` hook does not help).
"""
from __future__ import annotations

import json
import random
import re
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from agent.messages import (
    ROBOT_ID_PATTERN,
    EstopMessage,
    StateDecoder,
    StateMessage,
    TruthMessage,
    decode_estop,
    decode_truth,
    encode_estop,
    encode_state,
    encode_truth,
)

KEY_PREFIX = "tether"

# ------------------------------------------------------------------ key expressions

_ID_REGEX = re.compile(ROBOT_ID_PATTERN)


def _checked_name(kind: str, value: str) -> str:
    if not isinstance(value, str) or not _ID_REGEX.match(value):
        raise ValueError(
            f"{kind} {value!r} is not a valid key chunk (1-64 of A-Z a-z 0-9 _ . -, "
            "starting with a letter or digit)"
        )
    return value


def state_key(swarm: str, robot_id: str) -> str:
    """``tether/<swarm>/robot/<robot_id>/state``: one state message per tick."""
    return f"{KEY_PREFIX}/{_checked_name('swarm', swarm)}/robot/{_checked_name('robot id', robot_id)}/state"


def alive_key(swarm: str, robot_id: str) -> str:
    """``tether/<swarm>/robot/<robot_id>/alive``: the robot's liveliness token."""
    return f"{KEY_PREFIX}/{_checked_name('swarm', swarm)}/robot/{_checked_name('robot id', robot_id)}/alive"


def truth_key(swarm: str, robot_id: str) -> str:
    """``tether/<swarm>/robot/<robot_id>/truth``: ground truth of a simulated robot."""
    return f"{KEY_PREFIX}/{_checked_name('swarm', swarm)}/robot/{_checked_name('robot id', robot_id)}/truth"


def estop_key(swarm: str) -> str:
    """``tether/<swarm>/estop``: e-stop (latched) and reset of the whole swarm."""
    return f"{KEY_PREFIX}/{_checked_name('swarm', swarm)}/estop"


def beacon_key(swarm: str, robot_id: str) -> str:
    """``tether/<swarm>/robot/<id>/beacon``: a copy of every ``beacon_every_ticks``-th state,
    heard by every robot of the swarm (how a robot learns where far robots are while it
    follows only those within reach on their state keys)."""
    return f"{KEY_PREFIX}/{_checked_name('swarm', swarm)}/robot/{_checked_name('robot id', robot_id)}/beacon"


def all_robots_key(swarm: str, topic: Literal["state", "alive", "truth", "beacon"]) -> str:
    """``tether/<swarm>/robot/*/<topic>``: every robot's key of one topic."""
    return f"{KEY_PREFIX}/{_checked_name('swarm', swarm)}/robot/*/{topic}"


def robot_id_from_key(key: str, swarm: str, topic: str) -> str | None:
    """The robot id in ``tether/<swarm>/robot/<id>/<topic>``, or None if ``key`` is not of
    that form (or the id is not a valid robot id)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != KEY_PREFIX or parts[1] != swarm or parts[2] != "robot":
        return None
    if parts[4] != topic or not _ID_REGEX.match(parts[3]):
        return None
    return parts[3]


# --------------------------------------------------------------------- configuration


class TlsConfig(BaseModel):
    """TLS files handed to Zenoh as ``transport/link/tls/*`` (use ``tls/host:port``
    endpoints). Paths must exist when the session is opened."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    root_ca_certificate: Path | None = None
    """CA certificate that signed the other side's certificate (PEM)."""
    listen_certificate: Path | None = None
    """This node's certificate when it listens (PEM)."""
    listen_private_key: Path | None = None
    """Private key of ``listen_certificate`` (PEM)."""
    connect_certificate: Path | None = None
    """This node's certificate when it connects, for mutual TLS (PEM)."""
    connect_private_key: Path | None = None
    """Private key of ``connect_certificate`` (PEM)."""
    enable_mtls: bool | None = None
    """Require certificates from both sides."""
    verify_name_on_connect: bool | None = None
    """Check the server certificate's name against the endpoint's host name."""


class FaultConfig(BaseModel):
    """Deliberate degradation of received state messages (tests, ``tether launch --drop``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    drop_probability: float = Field(default=0.0, ge=0.0, le=1.0)
    """Probability that one received state sample is dropped, independently per sample."""
    added_delay_s: float = Field(default=0.0, ge=0.0, le=60.0)
    """Extra delay before a received state sample reaches the table, seconds."""
    deaf_to: frozenset[str] = frozenset()
    """Robot ids whose states this agent never hears (a one-way partition)."""
    seed: int | None = None
    """Seed of the drop decisions (None: from the OS)."""


ENDPOINT_PATTERN = r"^[a-z0-9]+/\S+$"


class TransportConfig(BaseModel):
    """How to join the Zenoh network. Defaults: peer mode with multicast scouting (one
    host, a Compose network); fleets use explicit endpoints and a router."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = "peer"
    """Zenoh node kind."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to, e.g. ``tcp/10.0.0.1:7447`` or ``tls/router.local:7447``."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on (empty: Zenoh's default for the mode)."""
    multicast_scouting: bool = True
    """Find peers and routers by UDP multicast."""
    tls: TlsConfig | None = None
    """TLS files, passed through to Zenoh."""
    lease_s: float | None = Field(default=None, gt=0.0, le=3600.0)
    """Link lease, seconds: a silent peer is declared gone after this (Zenoh default 10 s).
    A killed process whose socket closes is detected at once, without waiting."""
    config_file: Path | None = None
    """A Zenoh JSON5 configuration file to start from; the fields above override it."""
    overrides: dict[str, Any] = Field(default_factory=dict)
    """Extra Zenoh settings, key path -> JSON value, e.g. ``{"transport/unicast/lowlatency": true}``."""
    faults: FaultConfig = FaultConfig()
    """Deliberate degradation of received states (off by default)."""

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints_look_like_endpoints(cls, endpoints: tuple[str, ...]) -> tuple[str, ...]:
        pattern = re.compile(ENDPOINT_PATTERN)
        for endpoint in endpoints:
            if not pattern.match(endpoint):
                raise ValueError(f"endpoint {endpoint!r} is not of the form PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
        return endpoints


def build_zenoh_config(config: TransportConfig) -> zenoh.Config:
    """Translate a :class:`TransportConfig` into a ``zenoh.Config``.

    Raises ValueError naming the file or setting if the base file or a TLS file is missing
    or Zenoh refuses a value.
    """
    if config.config_file is not None:
        if not config.config_file.is_file():
            raise ValueError(f"Zenoh config file {config.config_file} does not exist")
        try:
            zenoh_config = zenoh.Config.from_file(str(config.config_file))
        except Exception as error:
            raise ValueError(f"Zenoh config file {config.config_file}: {error}") from error
    else:
        zenoh_config = zenoh.Config()

    def insert(key: str, value: Any) -> None:
        try:
            zenoh_config.insert_json5(key, json.dumps(value))
        except Exception as error:
            raise ValueError(f"Zenoh setting {key} = {value!r}: {error}") from error

    insert("mode", config.mode)
    if config.connect:
        insert("connect/endpoints", list(config.connect))
    if config.listen:
        insert("listen/endpoints", list(config.listen))
    insert("scouting/multicast/enabled", config.multicast_scouting)
    if config.lease_s is not None:
        insert("transport/link/tx/lease", int(round(config.lease_s * 1000)))
    if config.tls is not None:
        for name, value in config.tls.model_dump().items():
            if value is None:
                continue
            if isinstance(value, Path):
                if not value.is_file():
                    raise ValueError(f"TLS {name} file {value} does not exist")
                value = str(value)
            insert(f"transport/link/tls/{name}", value)
    for key, value in config.overrides.items():
        insert(key, value)
    return zenoh_config


# ----------------------------------------------------------------------- fault layer


class FaultLayer:
    """Decides, per received state sample, whether it is dropped and how long it is held.

    Thread-safe; :meth:`reconfigure` changes the faults of a running transport. Subclass
    and override :meth:`decide` for other fault patterns (e.g. bursts).
    """

    def __init__(self, config: FaultConfig = FaultConfig()) -> None:
        self._lock = threading.Lock()
        self._config = config
        self._random = random.Random(config.seed)

    @property
    def config(self) -> FaultConfig:
        """The faults in force."""
        return self._config

    @property
    def added_delay_s(self) -> float:
        """Delay added to every delivered state sample, seconds."""
        return self._config.added_delay_s

    def reconfigure(self, config: FaultConfig) -> None:
        """Replace the faults in force (the random stream is re-seeded if a seed is given)."""
        with self._lock:
            self._config = config
            if config.seed is not None:
                self._random = random.Random(config.seed)

    def decide(self, sender_id: str) -> str | None:
        """None to deliver a state sample from ``sender_id``, or the reason it is dropped:
        ``"partition"`` (sender in ``deaf_to``) or ``"drop"`` (random loss)."""
        with self._lock:
            if sender_id in self._config.deaf_to:
                return "partition"
            probability = self._config.drop_probability
            if probability > 0.0 and self._random.random() < probability:
                return "drop"
        return None


class _DelayLine:
    """Holds items for a fixed delay on one worker thread, bounded (oldest dropped)."""

    def __init__(self, deliver: Callable[[str, bytes], None], capacity: int = 4096) -> None:
        self._deliver = deliver
        self._items: deque[tuple[float, str, bytes]] = deque()
        self._capacity = capacity
        self._condition = threading.Condition()
        self._stopped = False
        self.overflowed = 0
        self._thread = threading.Thread(target=self._run, name="tether-fault-delay", daemon=True)
        self._thread.start()

    def push(self, delay_s: float, sender_id: str, payload: bytes) -> None:
        with self._condition:
            if len(self._items) >= self._capacity:
                self._items.popleft()
                self.overflowed += 1
            self._items.append((time.monotonic() + delay_s, sender_id, payload))
            self._condition.notify()

    def _run(self) -> None:
        while True:
            with self._condition:
                while not self._stopped and not self._items:
                    self._condition.wait()
                if self._stopped:
                    return
                due_s, sender_id, payload = self._items[0]
                wait_s = due_s - time.monotonic()
                if wait_s > 0:
                    self._condition.wait(wait_s)
                    continue
                self._items.popleft()
            self._deliver(sender_id, payload)

    def stop(self) -> None:
        with self._condition:
            self._stopped = True
            self._condition.notify_all()
        self._thread.join(timeout=2.0)


# --------------------------------------------------------------------- snapshots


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
    """Who sent the message that last changed it."""
    messages: int
    """E-stop and reset messages received (or published by this transport)."""


@dataclass(frozen=True)
class TransportStatistics:
    """Counters of what was heard on the state topic since the transport opened."""

    states_received: int
    """State samples that reached the decoder (after the fault layer)."""
    states_accepted: int
    """Of those, accepted into the table."""
    rejections: Counter[str]
    """Rejected by validation, by reason (see ``agent.messages.REJECTION_REASONS``)."""
    injected_drops: Counter[str]
    """Dropped on purpose by the fault layer: ``drop``, ``partition``, ``delay_overflow``."""
    callback_errors: int
    """Unexpected exceptions caught in Zenoh callbacks (a bug if not 0)."""
    duplicates: int
    """Beacons of robots whose states we hear anyway: ignored, not decoded (a beacon can come
    after the robot's next state, and would be taken for a replay, ``old_seq``)."""


# ----------------------------------------------------------------------- transport


class Transport:
    """One agent's (or observer's) Zenoh session and what it has heard. A context manager.

    :param config: how to join the network.
    :param swarm: swarm name, the second chunk of every key.
    :param robot_id: this robot's id; None for an observer (monitor, tools), which declares
        no liveliness token and cannot publish states.
    :param clock: source of receive times, seconds (default ``time.monotonic``).
    :param fault_layer: replaces the one built from ``config.faults`` (tests).
    :param decoder: replaces the default :class:`StateDecoder` (e.g. another speed cap).
    :param subscribe_truth: also keep the latest truth message per robot (monitor).
    """

    def __init__(
        self,
        config: TransportConfig,
        swarm: str,
        robot_id: str | None,
        *,
        clock: Callable[[], float] = time.monotonic,
        fault_layer: FaultLayer | None = None,
        decoder: StateDecoder | None = None,
        subscribe_truth: bool = False,
    ) -> None:
        self.config = config
        self.swarm = _checked_name("swarm", swarm)
        self.robot_id = None if robot_id is None else _checked_name("robot id", robot_id)
        self.fault_layer = fault_layer if fault_layer is not None else FaultLayer(config.faults)
        self._clock = clock
        self._decoder = decoder if decoder is not None else StateDecoder()
        self._subscribe_truth = subscribe_truth

        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._states: dict[str, tuple[StateMessage, float]] = {}
        self._duplicates = 0
        self._awaited: set[str] = set()  # robots a gather waits for (wait_for_states)
        self._awaited_tick = 0
        self._truths: dict[str, tuple[TruthMessage, float]] = {}
        self._peers: dict[str, PeerLiveness] = {}
        self._estop = EstopStatus(latched=False, changed_s=None, sender="", messages=0)
        self._states_received = 0
        self._truth_rejections: Counter[str] = Counter()
        self._injected: Counter[str] = Counter()
        self._callback_errors = 0

        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._state_publisher: Any = None
        self._beacon_publisher: Any = None
        self._truth_publisher: Any = None
        # Whose states we subscribe to: the wildcard subscriber (every robot), or one
        # subscriber per followed robot (see follow()).
        self._all_states_subscriber: Any = None
        self._state_subscribers: dict[str, Any] = {}
        # Key expressions of the state and beacon subscribers not undeclared: a sample the
        # Zenoh thread queued for a subscriber just before it went is dropped, not delivered
        # twice (its replacement may deliver the same state: taken for a replay, old_seq).
        self._live_subscriptions: set[str] = set()
        self._estop_publisher: Any = None
        self._delay_line: _DelayLine | None = None
        self._closed = False

    # -------------------------------------------------------------- lifecycle

    def __enter__(self) -> "Transport":
        self.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def open(self) -> None:
        """Open the session and declare subscribers, publishers and the token.

        Raises ValueError for a bad configuration and ``zenoh.ZError`` if Zenoh cannot
        open (e.g. a listen port in use)."""
        if self._session is not None:
            return
        zenoh_config = build_zenoh_config(self.config)
        self._delay_line = _DelayLine(self._deliver_state)
        session = zenoh.open(zenoh_config)
        self._session = session
        try:
            self._declare(session)
        except BaseException:
            self.close()
            raise

    def _declare(self, session: zenoh.Session) -> None:
        liveliness = session.liveliness()
        # Subscribers first, so nothing published right after open() is missed locally.
        self._all_states_subscriber = self._declare_state_subscriber(session, all_robots_key(self.swarm, "state"))
        if self.robot_id is not None:
            self._entities.append(self._declare_state_subscriber(session, all_robots_key(self.swarm, "beacon")))
        self._entities.append(
            liveliness.declare_subscriber(
                all_robots_key(self.swarm, "alive"), self._on_liveliness_sample, history=True
            )
        )
        self._entities.append(
            session.declare_subscriber(estop_key(self.swarm), self._on_estop_sample,
                                       allowed_origin=zenoh.Locality.REMOTE)
        )
        if self._subscribe_truth:
            self._entities.append(
                session.declare_subscriber(all_robots_key(self.swarm, "truth"), self._on_truth_sample)
            )
        # E-stop: reliable and never dropped under congestion; reaches remote robots only
        # (publish_estop sets our own latch directly).
        self._estop_publisher = session.declare_publisher(
            estop_key(self.swarm),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            reliability=zenoh.Reliability.RELIABLE,
            allowed_destination=zenoh.Locality.REMOTE,
        )
        self._entities.append(self._estop_publisher)
        if self.robot_id is not None:
            # States: a late state is worthless, so drop rather than block the tick loop;
            # express skips batching (lower latency).
            self._state_publisher = session.declare_publisher(
                state_key(self.swarm, self.robot_id),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                express=True,
            )
            self._beacon_publisher = session.declare_publisher(
                beacon_key(self.swarm, self.robot_id),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                express=True,
            )
            self._truth_publisher = session.declare_publisher(
                truth_key(self.swarm, self.robot_id),
                congestion_control=zenoh.CongestionControl.DROP,
                express=True,
            )
            self._entities += [self._state_publisher, self._beacon_publisher, self._truth_publisher]
            # The token last: once peers see us alive, our subscribers already exist.
            self._entities.append(liveliness.declare_token(alive_key(self.swarm, self.robot_id)))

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
        if session is None or self._closed:
            return
        wanted = None if robot_ids is None else {_checked_name("robot id", r) for r in robot_ids} - {self.robot_id}
        if wanted == self.followed:
            return
        if wanted is None:
            for subscriber in self._state_subscribers.values():
                self._undeclare_state_subscriber(subscriber)
            self._state_subscribers.clear()
            self._all_states_subscriber = self._declare_state_subscriber(session, all_robots_key(self.swarm, "state"))
        else:
            if self._all_states_subscriber is not None:
                self._undeclare_state_subscriber(self._all_states_subscriber)
                self._all_states_subscriber = None
            for robot in sorted(set(self._state_subscribers) - wanted):
                self._undeclare_state_subscriber(self._state_subscribers.pop(robot))
            for robot in sorted(wanted - set(self._state_subscribers)):
                self._state_subscribers[robot] = self._declare_state_subscriber(session, state_key(self.swarm, robot))

    @property
    def followed(self) -> frozenset[str] | None:
        """Robots whose states we subscribe to (None: every robot)."""
        return None if self._all_states_subscriber is not None else frozenset(self._state_subscribers)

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

    # ------------------------------------------------------------- publishing

    def publish_state(self, message: StateMessage, beacon: bool = False) -> None:
        """Publish this robot's state (never blocks on congestion: drops instead); with
        ``beacon``, the same bytes on the beacon key too (every robot hears those)."""
        if self._state_publisher is None:
            raise RuntimeError("transport is not open or has no robot id")
        if message.id != self.robot_id:
            raise ValueError(f"state of {message.id!r} published by robot {self.robot_id!r}")
        payload = encode_state(message)
        self._state_publisher.put(payload)
        if beacon:
            self._beacon_publisher.put(payload)

    def publish_truth(self, message: TruthMessage) -> None:
        """Publish this robot's ground-truth pose (simulated backends only)."""
        if self._truth_publisher is None:
            raise RuntimeError("transport is not open or has no robot id")
        if message.id != self.robot_id:
            raise ValueError(f"truth of {message.id!r} published by robot {self.robot_id!r}")
        self._truth_publisher.put(encode_truth(message))

    def publish_estop(self, reset: bool = False, sender: str | None = None) -> None:
        """Stop every robot of the swarm (latched), or release the latch with ``reset``.

        Latches (or releases) this transport's own e-stop at once, then publishes once,
        reliably. Remote robots that are still being discovered may miss a single message:
        callers that must reach everyone repeat it (``tether estop`` does)."""
        if self._estop_publisher is None:
            raise RuntimeError("transport is not open")
        message = EstopMessage(reset=reset, sender=sender or f"robot {self.robot_id}", t=time.time())
        self._apply_estop(message)
        self._estop_publisher.put(encode_estop(message))

    def estop_subscribers_present(self) -> bool:
        """Some other node subscribes to this swarm's e-stop key."""
        if self._estop_publisher is None:
            return False
        return bool(self._estop_publisher.matching_status.matching)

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
        For the gather step of a tick (DESIGN.md section 2)."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._changed:
            # The receive callback strikes arrivals off this set and wakes us once, when it
            # is empty (not once per message: at 25 robots that was 24 wake-ups a tick).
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
            return {p.robot_id for p in self._peers.values() if p.alive and p.robot_id != self.robot_id}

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

    def peer_liveness(self) -> dict[str, PeerLiveness]:
        """Liveliness of every other robot ever seen, alive or gone."""
        with self._lock:
            return {r: p for r, p in self._peers.items() if r != self.robot_id}

    def estop_latched(self) -> bool:
        """An e-stop was received (or published here) and not reset since."""
        with self._lock:
            return self._estop.latched

    def estop_status(self) -> EstopStatus:
        """The e-stop latch with when and by whom it last changed."""
        with self._lock:
            return self._estop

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
                injected_drops=Counter(self._injected)
                + Counter({"delay_overflow": self._delay_line.overflowed if self._delay_line else 0}),
                callback_errors=self._callback_errors,
                duplicates=self._duplicates,
            )

    # ------------------------------------------- Zenoh callbacks (Zenoh threads)
    # Rules: no Zenoh calls, no blocking, no exception escapes.

    def _on_state_sample(self, sample: zenoh.Sample, subscription: str) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT or subscription not in self._live_subscriptions:
                return  # a sample queued for a subscriber that is gone
            key = str(sample.key_expr)
            beacon = key.endswith("/beacon")
            sender_id = robot_id_from_key(key, self.swarm, "beacon" if beacon else "state")
            if sender_id is None:
                return  # cannot happen for our key expressions; ignore
            if beacon and (self._all_states_subscriber is not None or sender_id in self._state_subscribers):
                # We hear this robot's states: its beacon is a copy (and, on its own callback
                # thread, may even come after the next state).
                with self._lock:
                    self._duplicates += 1
                return
            verdict = self.fault_layer.decide(sender_id)
            if verdict is not None:
                with self._lock:
                    self._injected[verdict] += 1
                return
            # Oversize payloads are rejected by the decoder from their length alone, but
            # copying them first is a waste: give it an oversize stand-in instead.
            payload_zbytes = sample.payload
            if len(payload_zbytes) > self._decoder.max_payload_bytes:
                payload = b"\x00" * (self._decoder.max_payload_bytes + 1)
            else:
                payload = payload_zbytes.to_bytes()
            delay_s = self.fault_layer.added_delay_s
            if delay_s > 0.0 and self._delay_line is not None:
                self._delay_line.push(delay_s, sender_id, payload)
            else:
                self._deliver_state(sender_id, payload)
        except Exception:
            self._count_callback_error()

    def _deliver_state(self, sender_id: str, payload: bytes) -> None:
        try:
            with self._lock:
                self._states_received += 1
                message = self._decoder.decode(sender_id, payload)
                if message is not None:
                    self._states[sender_id] = (message, self._clock())
                    if sender_id in self._awaited and message.tick >= self._awaited_tick:
                        self._awaited.discard(sender_id)
                        if not self._awaited:
                            self._changed.notify_all()
        except Exception:
            self._count_callback_error()

    def _on_liveliness_sample(self, sample: zenoh.Sample) -> None:
        try:
            robot_id = robot_id_from_key(str(sample.key_expr), self.swarm, "alive")
            if robot_id is None:
                return
            now_s = self._clock()
            with self._lock:
                previous = self._peers.get(robot_id)
                # Zenoh aggregates tokens per key: one PUT when the first token of a key
                # appears, one DELETE when the last goes (a restarted robot's new token
                # keeps it alive even if the old one's lease has not run out yet).
                if sample.kind == zenoh.SampleKind.PUT:
                    self._peers[robot_id] = PeerLiveness(robot_id, True, now_s, None)
                else:
                    appeared_s = previous.appeared_s if previous is not None else now_s
                    self._peers[robot_id] = PeerLiveness(robot_id, False, appeared_s, now_s)
                # A restarted process counts seq from 0 again.
                self._decoder.forget(robot_id)
                self._changed.notify_all()
        except Exception:
            self._count_callback_error()

    def _on_estop_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            payload = sample.payload
            # Fail-safe: an oversized or garbled message on the e-stop key still stops.
            data = payload.to_bytes() if len(payload) <= 64 * 1024 else b""
            self._apply_estop(decode_estop(data))
        except Exception:
            self._count_callback_error()

    def _apply_estop(self, message: EstopMessage) -> None:
        with self._lock:
            latched = not message.reset
            if latched != self._estop.latched or self._estop.changed_s is None:
                self._estop = EstopStatus(latched, self._clock(), message.sender, self._estop.messages + 1)
            else:  # a repeat: keep when and by whom the latch changed
                self._estop = EstopStatus(
                    latched, self._estop.changed_s, self._estop.sender, self._estop.messages + 1
                )
            self._changed.notify_all()

    def _on_truth_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            robot_id = robot_id_from_key(str(sample.key_expr), self.swarm, "truth")
            if robot_id is None:
                return
            payload = sample.payload
            if len(payload) > 64 * 1024:
                return
            message, reason = decode_truth(robot_id, payload.to_bytes())
            with self._lock:
                if message is None:
                    self._truth_rejections[reason] += 1
                else:
                    self._truths[robot_id] = (message, self._clock())
        except Exception:
            self._count_callback_error()

    def _count_callback_error(self) -> None:
        with self._lock:
            self._callback_errors += 1
