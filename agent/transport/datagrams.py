"""States and beacons as UDP datagrams beside the Zenoh session: a lost state stays lost.

Over Zenoh's TCP link between two nodes one lost packet holds back every later state until
it is retransmitted (docs/reliability.md, kernel loss: 30 % loss made the swarm 3.4x slower,
50 % never met). A state is worth nothing late, so tether can carry states and beacons in
datagrams of their own, one per peer and tick, while Zenoh keeps everything that must be
reliable: declarations, liveliness, the e-stop and its latch queries, truths (and the states
the monitor and tools read, which are still published on Zenoh).

A frame is one datagram (no fragmentation beyond the IP layer's)::

    MAGIC (4 bytes, b"tds1") | flags (1 byte; bit 0: beacon, bit 1: e-stop) |
    swarm length (1 byte) | swarm (ASCII) | robot id length (1 byte) | robot id (ASCII) |
    envelope (the bytes Zenoh carries on the robot's state key: signed for that key)

The frame itself is not signed: its envelope is (agent.identity), for the key expression
of the robot id the frame names, so a frame that lies about its sender, swarm or contents
fails verification like a Zenoh sample would. UDP has no TLS: with the TLS deployment the
signatures are what authenticates states (they are not secret).

:class:`DatagramLink` owns one UDP socket: the tick loop sends on it (never blocking: a
full socket buffer drops the datagram), a thread of its own receives. Addresses are
``HOST:PORT`` (``[V6]:PORT``); a peer whose host name does not resolve yet (a container not
yet started) is retried every :data:`RESOLVE_RETRY_S` on a resolver thread.

A node learns which robot sends from which of its peers' addresses (:meth:`DatagramLink.learn`:
the transport calls it for a frame whose state it accepted, signature checked, so a lying
frame teaches nothing) and may then send a state to some robots only
(:meth:`DatagramLink.send` with ``robots``): addresses it has learned no robot of (a robot
not heard yet, the monitor) get every frame.
"""
from __future__ import annotations

import errno
import re
import socket
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Callable

from pydantic import BaseModel, ConfigDict, field_validator

MAGIC = b"tds1"
"""First bytes of every frame (tether datagram state, format 1)."""
BEACON_FLAG = 0x01
ESTOP_FLAG = 0x02
"""The envelope is an e-stop message (stop or release; `tether estop --datagram-peers`): a
receiver hands it to its latch as one heard on the e-stop key (a stop from anyone, a release
only an operator's fresh one). Its robot-id chunk says who sent it, unverified."""
MAX_CHUNK_BYTES = 255
"""Longest swarm name or robot id a frame can carry (bytes)."""
MAX_DATAGRAM_BYTES = 65535
"""Largest UDP payload there is (IPv4 allows 65 507): the receiver reads every datagram whole.
A state's frame is a few hundred bytes; the decoder refuses payloads over
``agent.messages.MAX_PAYLOAD_BYTES`` from their length."""
WAKE_FRAME = b""
"""What :meth:`DatagramLink.close` sends its own socket to wake the receive thread (blocked
in ``recv`` with no timeout: one system call per datagram, not a poll and a read)."""
RESOLVE_RETRY_S = 1.0
"""Period of the retries of peer names that did not resolve [s]."""
SOCKET_BUFFER_BYTES = 1 << 20
"""Receive and send buffer asked of the kernel [bytes] (it may grant less)."""

ADDRESS_PATTERN = re.compile(r"^(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<host>[A-Za-z0-9_.\-]+)):(?P<port>\d{1,5})$")


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``[V6]:PORT`` as (host, port). ValueError naming the text and the
    allowed form (port in [0, 65535])."""
    match = ADDRESS_PATTERN.match(text)
    if match is None:
        raise ValueError(f"datagram address {text!r} is not of the form HOST:PORT or [IPV6]:PORT")
    port = int(match["port"])
    if not 0 <= port <= 65535:
        raise ValueError(f"datagram address {text!r}: port must be in [0, 65535], got {port}")
    return (match["v6"] or match["host"]), port


class DatagramConfig(BaseModel):
    """Where a node receives datagram states and where it sends its own (the
    ``[transport.datagrams]`` table of a robot config; ``tether agent --datagram-listen
    --datagram-peers``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    listen: str
    """``HOST:PORT`` this node's UDP socket binds to, e.g. ``0.0.0.0:7447`` (the number may
    be the node's Zenoh TCP port: UDP and TCP ports are separate)."""
    peers: tuple[str, ...] = ()
    """Every other node's ``HOST:PORT`` (robots and the monitor): each gets every state."""

    @field_validator("listen")
    @classmethod
    def _listen_is_an_address(cls, listen: str) -> str:
        parse_address(listen)
        return listen

    @field_validator("peers")
    @classmethod
    def _peers_are_addresses(cls, peers: tuple[str, ...]) -> tuple[str, ...]:
        for peer in peers:
            parse_address(peer)
        if len(set(peers)) != len(peers):
            raise ValueError("peers lists an address twice")
        return peers


@dataclass(frozen=True)
class Frame:
    """One received datagram state: whose (``swarm``, ``robot_id``), a beacon or not, and
    the envelope (still to be verified and decoded)."""

    swarm: str
    robot_id: str
    beacon: bool
    payload: bytes
    estop: bool = False


def encode_frame(swarm: str, robot_id: str, beacon: bool, payload: bytes, estop: bool = False) -> bytes:
    """The datagram carrying ``payload`` (an envelope) for ``robot_id`` of ``swarm`` (with
    ``estop``: an e-stop message, ``robot_id`` naming its sender). The payload's bytes end
    the frame as they are: ``encode_frame(..., b"") + payload`` is the same frame."""
    swarm_bytes, robot_bytes = swarm.encode("ascii"), robot_id.encode("ascii")
    if len(swarm_bytes) > MAX_CHUNK_BYTES or len(robot_bytes) > MAX_CHUNK_BYTES:
        raise ValueError(f"swarm and robot id must be at most {MAX_CHUNK_BYTES} bytes")
    flags = (BEACON_FLAG if beacon else 0) | (ESTOP_FLAG if estop else 0)
    return b"".join((MAGIC, bytes((flags, len(swarm_bytes))), swarm_bytes,
                     bytes((len(robot_bytes),)), robot_bytes, payload))


def decode_frame(data: bytes | memoryview) -> Frame | None:
    """The frame in ``data``, or None if it is not one (wrong magic, unknown flags, a length
    past the end, names that are not ASCII). Never raises on any input."""
    data = bytes(data)
    header = len(MAGIC)
    if len(data) < header + 3 or not data.startswith(MAGIC):
        return None
    flags, swarm_length = data[header], data[header + 1]
    if flags & ~(BEACON_FLAG | ESTOP_FLAG):
        return None
    swarm_end = header + 2 + swarm_length
    if swarm_end >= len(data):
        return None
    robot_length = data[swarm_end]
    robot_end = swarm_end + 1 + robot_length
    if robot_end > len(data) or swarm_length == 0 or robot_length == 0:
        return None
    try:
        swarm = data[header + 2:swarm_end].decode("ascii")
        robot_id = data[swarm_end + 1:robot_end].decode("ascii")
    except UnicodeDecodeError:
        return None
    return Frame(swarm, robot_id, bool(flags & BEACON_FLAG), data[robot_end:], bool(flags & ESTOP_FLAG))


def _resolve(host: str, port: int) -> tuple | None:
    """The socket address of ``host:port`` for a UDP socket (IPv4 preferred), None if the
    name does not resolve (yet)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError, OSError):
        return None
    infos.sort(key=lambda info: info[0] != socket.AF_INET)
    return infos[0][4] if infos else None


class DatagramLink:
    """One node's UDP socket for datagram states: :meth:`send` from the tick loop, every
    received datagram handed to ``on_datagram(data, source)`` (bytes, the sender's socket
    address) on the receive thread.

    Counters (:meth:`counters`): ``sent``, ``send_failed`` (buffer full, no route, too
    long), ``withheld`` (peers a state was not sent to: :meth:`send` with ``robots``),
    ``personal`` (frames made for their one receiver: pair MACs; sent or failed),
    ``received``, ``unresolved`` (peers whose name has not resolved yet).
    ``on_datagram`` must not raise and must not block."""

    def __init__(self, config: DatagramConfig, on_datagram: Callable[[bytes, tuple], None]) -> None:
        self.config = config
        self._on_datagram = on_datagram
        self._socket: socket.socket | None = None
        self._addresses: tuple = ()
        self._robot_at: dict[tuple, str] = {}  # peer address (host, port) -> the robot heard from it
        self._unresolved: list[tuple[str, int]] = []
        self._counters: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._threads: list[threading.Thread] = []

    def open(self) -> None:
        """Bind the socket (OSError if the address is taken or not local) and start the
        receive thread (and the resolver, if some peer name does not resolve yet)."""
        host, port = parse_address(self.config.listen)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                sock.setsockopt(socket.SOL_SOCKET, option, SOCKET_BUFFER_BYTES)
            sock.bind((host, port))
        except BaseException:
            sock.close()
            raise
        self._socket = sock
        resolved = []
        for peer in self.config.peers:
            peer_host, peer_port = parse_address(peer)
            address = _resolve(peer_host, peer_port)
            if address is None:
                self._unresolved.append((peer_host, peer_port))
            else:
                resolved.append(address)
        self._addresses = tuple(resolved)
        self._start(self._receive_loop, "tether-datagrams-rx")
        if self._unresolved:
            self._start(self._resolve_loop, "tether-datagrams-resolve")

    def _start(self, target: Callable[[], None], name: str) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    @property
    def local_address(self) -> tuple:
        """The bound socket address (the port the OS chose for port 0)."""
        if self._socket is None:
            raise RuntimeError("datagram link is not open")
        return self._socket.getsockname()

    def learn(self, robot_id: str, source: tuple) -> None:
        """``robot_id`` sends from ``source`` (a frame of its was accepted). Only a configured
        peer's address is learned (a frame from elsewhere redirects nothing); an address
        heard from another robot before is taken over."""
        address = tuple(source[:2])
        if self._robot_at.get(address) == robot_id:
            return
        with self._lock:
            if any(tuple(a[:2]) == address for a in self._addresses):
                self._robot_at = {a: r for a, r in self._robot_at.items() if r != robot_id} | {address: robot_id}

    def robot_at(self, address: tuple) -> str | None:
        """The robot learned at peer ``address`` (host, port), if any."""
        return self._robot_at.get(tuple(address[:2]))

    def send(self, frame: bytes | Callable[[], bytes], robots: frozenset[str] | None = None,
             personal: Callable[[str], bytes | None] | None = None) -> None:
        """Send ``frame`` to every resolved peer (with ``robots``: only to the peers learned
        to be one of them, and to those no robot was learned of), never blocking (a
        datagram the kernel cannot take now is dropped and counted ``send_failed``).

        With ``personal``, a peer learned to be robot r gets ``personal(r)`` instead (a frame
        for r alone; None: ``frame`` after all), sent first; ``frame`` may then be a function
        making it, called only if some peer needs it (after the personal ones)."""
        sock = self._socket
        if sock is None:
            return
        withheld = personal_sent = 0
        robot_at = self._robot_at
        outgoing: list[tuple[bytes, tuple]] = []  # made first, then sent back to back
        shared_to = []
        for address in self._addresses:
            robot = robot_at.get(address[:2])
            if robot is not None and robots is not None and robot not in robots:
                withheld += 1
                continue
            data = personal(robot) if personal is not None and robot is not None else None
            if data is None:
                shared_to.append(address)
            else:
                outgoing.append((data, address))
                personal_sent += 1
        if shared_to:
            data = frame() if callable(frame) else frame
            outgoing += [(data, address) for address in shared_to]
        sent = failed = 0
        for data, address in outgoing:
            try:
                sock.sendto(data, socket.MSG_DONTWAIT, address)
                sent += 1
            except OSError:
                failed += 1
        with self._lock:
            self._counters["sent"] += sent
            self._counters["send_failed"] += failed
            self._counters["withheld"] += withheld
            self._counters["personal"] += personal_sent

    def counters(self) -> Counter[str]:
        """What was sent and received so far (a copy; zero counts left out)."""
        with self._lock:
            counters = +self._counters
            if self._unresolved:
                counters["unresolved"] = len(self._unresolved)
            return counters

    def _receive_loop(self) -> None:
        sock = self._socket
        buffer = bytearray(MAX_DATAGRAM_BYTES)
        view = memoryview(buffer)
        while not self._stopped.is_set():
            try:
                length, source = sock.recvfrom_into(buffer)
            except OSError as error:
                if self._stopped.is_set() or error.errno in (errno.EBADF, errno.ENOTSOCK):
                    return
                continue  # e.g. ECONNREFUSED reported for an earlier send: keep receiving
            if self._stopped.is_set():
                return
            with self._lock:
                self._counters["received"] += 1
            self._on_datagram(bytes(view[:length]), source)

    def _resolve_loop(self) -> None:
        while self._unresolved and not self._stopped.wait(RESOLVE_RETRY_S):
            still = []
            for host, port in self._unresolved:
                address = _resolve(host, port)
                if address is None:
                    still.append((host, port))
                else:
                    with self._lock:
                        self._addresses = (*self._addresses, address)
            with self._lock:
                self._unresolved = still

    def close(self) -> None:
        """Stop the threads (the receive thread is woken by an empty datagram to its own
        socket) and close the socket. Safe to call twice."""
        self._stopped.set()
        sock = self._socket
        if sock is not None and self._threads:
            host, port = sock.getsockname()[:2]
            wake_host = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)
            try:
                sock.sendto(WAKE_FRAME, (wake_host, port))
            except OSError:
                pass
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()
        if sock is not None:
            sock.close()
            self._socket = None
