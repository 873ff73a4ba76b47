"""Datagram states (agent/transport/datagrams.py): frames, the UDP link on real sockets, and
two real Transport processes whose states travel as datagrams (tests/helpers/transport_peer.py)."""
from __future__ import annotations

import socket
import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from agent.messages import StateMessage, encode_state
from agent.transport.datagrams import (
    MAGIC,
    DatagramConfig,
    DatagramLink,
    decode_frame,
    encode_frame,
    parse_address,
)
from test_transport import connect_to, free_port, listen_on, new_swarm, peers  # noqa: F401 - peers: the fixture

names = st.text(st.characters(min_codepoint=33, max_codepoint=126), min_size=1, max_size=255)


# ------------------------------------------------------------------ frames


@given(swarm=names, robot=names, beacon=st.booleans(), payload=st.binary(max_size=2048))
def test_a_frame_round_trips(swarm: str, robot: str, beacon: bool, payload: bytes) -> None:
    frame = decode_frame(encode_frame(swarm, robot, beacon, payload))
    assert frame is not None
    assert (frame.swarm, frame.robot_id, frame.beacon, frame.payload) == (swarm, robot, beacon, payload)


@given(swarm=names, robot=names, beacon=st.booleans(), payload=st.binary(max_size=2048))
def test_a_frame_is_its_header_then_the_payload(swarm: str, robot: str, beacon: bool, payload: bytes) -> None:
    # publish_state makes the header once and appends each peer's envelope to it
    assert encode_frame(swarm, robot, beacon, b"") + payload == encode_frame(swarm, robot, beacon, payload)


@given(st.binary(max_size=600))
def test_decoding_any_bytes_never_raises(data: bytes) -> None:
    frame = decode_frame(data)
    assert frame is None or encode_frame(frame.swarm, frame.robot_id, frame.beacon, frame.payload) == data


def test_what_is_not_a_frame_is_refused() -> None:
    good = encode_frame("s", "r1", False, b"payload")
    assert decode_frame(good) is not None
    assert decode_frame(b"tds2" + good[4:]) is None  # another magic
    assert decode_frame(good[:4] + b"\x04" + good[5:]) is None  # an unknown flag
    assert decode_frame(good[:8]) is None  # cut inside the robot id
    assert decode_frame(MAGIC + bytes((0, 0, 1)) + b"r") is None  # empty swarm
    assert decode_frame(MAGIC + bytes((0, 1)) + b"\xff" + bytes((1,)) + b"r") is None  # not ASCII
    with pytest.raises(ValueError, match="at most 255 bytes"):
        encode_frame("s" * 256, "r1", False, b"")


def test_addresses_are_checked_with_the_allowed_form() -> None:
    assert parse_address("10.0.0.2:7447") == ("10.0.0.2", 7447)
    assert parse_address("[::1]:9") == ("::1", 9)
    assert parse_address("agent-r1:7450") == ("agent-r1", 7450)
    for bad in ("10.0.0.2", "host:99999", "tcp/10.0.0.1:7447", ":7447", "a b:1"):
        with pytest.raises(ValueError, match="datagram address"):
            parse_address(bad)
    with pytest.raises(ValidationError, match="peers lists an address twice"):
        DatagramConfig(listen="127.0.0.1:0", peers=("127.0.0.1:9", "127.0.0.1:9"))
    with pytest.raises(ValidationError, match="HOST:PORT"):
        DatagramConfig(listen="127.0.0.1")


# ------------------------------------------------------------------ the link, real sockets


def open_link(peers: tuple[str, ...] = ()) -> tuple[DatagramLink, list[bytes], threading.Event]:
    received: list[bytes] = []
    arrived = threading.Event()

    def on_datagram(data: bytes, source: tuple) -> None:
        received.append(data)
        arrived.set()

    link = DatagramLink(DatagramConfig(listen="127.0.0.1:0", peers=peers), on_datagram)
    link.open()
    return link, received, arrived


def test_a_link_sends_to_every_peer_and_hands_on_what_it_receives() -> None:
    first, first_received, first_arrived = open_link()
    second, second_received, second_arrived = open_link()
    port_1, port_2 = first.local_address[1], second.local_address[1]
    sender = DatagramLink(DatagramConfig(listen="127.0.0.1:0", peers=(f"127.0.0.1:{port_1}", f"localhost:{port_2}")),
                          lambda data, source: None)
    sender.open()
    try:
        sender.send(b"hello")
        assert first_arrived.wait(2.0) and second_arrived.wait(2.0)
        assert first_received == second_received == [b"hello"]
        assert sender.counters()["sent"] == 2 and first.counters()["received"] == 1
    finally:
        for link in (first, second, sender):
            link.close()
            link.close()  # twice is safe


def test_a_state_goes_only_to_the_robots_it_is_sent_to_once_their_addresses_are_learned() -> None:
    first, first_received, first_arrived = open_link()
    second, second_received, second_arrived = open_link()
    port_1, port_2 = first.local_address[1], second.local_address[1]
    sender = DatagramLink(DatagramConfig(listen="127.0.0.1:0", peers=(f"127.0.0.1:{port_1}", f"127.0.0.1:{port_2}")),
                          lambda data, source: None)
    sender.open()
    try:
        sender.learn("r1", ("127.0.0.1", port_1))
        sender.learn("r9", ("127.0.0.1", 1))  # not a configured peer: teaches nothing
        assert sender.robot_at(("127.0.0.1", port_1)) == "r1" and sender.robot_at(("127.0.0.1", 1)) is None
        sender.send(b"only-unknown", frozenset({"r2"}))  # r1 is not wanted; the second peer is unknown: sent
        sender.send(b"to-r1", frozenset({"r1"}))
        assert second_arrived.wait(2.0) and first_arrived.wait(2.0)
        time.sleep(0.1)
        assert first_received == [b"to-r1"] and second_received == [b"only-unknown", b"to-r1"]
        assert sender.counters()["withheld"] == 1 and sender.counters()["sent"] == 3
        sender.learn("r1", ("127.0.0.1", port_2))  # r1 now sends from the other peer's address
        assert sender.robot_at(("127.0.0.1", port_2)) == "r1" and sender.robot_at(("127.0.0.1", port_1)) is None
    finally:
        for link in (first, second, sender):
            link.close()


def test_the_largest_datagram_arrives_whole_and_a_longer_send_is_counted_failed() -> None:
    link, received, arrived = open_link()
    sender = DatagramLink(DatagramConfig(listen="127.0.0.1:0", peers=(f"127.0.0.1:{link.local_address[1]}",)),
                          lambda data, source: None)
    sender.open()
    try:
        sender.send(b"x" * 70_000)  # longer than UDP allows
        assert sender.counters()["send_failed"] == 1
        largest = b"y" * 65_507  # IPv4's largest UDP payload
        sender.send(largest)
        assert arrived.wait(2.0) and received == [largest]
    finally:
        link.close()
        sender.close()


def test_a_peer_name_that_does_not_resolve_is_counted_and_sending_goes_on() -> None:
    target, received, arrived = open_link()
    link = DatagramLink(DatagramConfig(listen="127.0.0.1:0",
                                       peers=("no-such-host.invalid:9", f"127.0.0.1:{target.local_address[1]}")),
                        lambda data, source: None)
    link.open()
    try:
        assert link.counters()["unresolved"] == 1
        link.send(b"x")
        assert arrived.wait(2.0) and received == [b"x"]
    finally:
        link.close()
        target.close()


@pytest.mark.parametrize("listen", ["127.0.0.1:0", "0.0.0.0:0"])
def test_close_wakes_the_receive_thread_at_once(listen: str) -> None:
    link = DatagramLink(DatagramConfig(listen=listen), lambda data, source: None)
    link.open()
    time.sleep(0.05)
    started = time.monotonic()
    link.close()
    assert time.monotonic() - started < 0.5
    assert not [t for t in threading.enumerate() if t.name.startswith("tether-datagrams") and t.is_alive()]
    assert link.counters().get("received", 0) == 0  # the wake-up is not a datagram received


def test_a_taken_listen_address_fails_to_open() -> None:
    link, _, _ = open_link()
    try:
        taken = DatagramLink(DatagramConfig(listen=f"127.0.0.1:{link.local_address[1]}"), lambda data, source: None)
        with pytest.raises(OSError):
            taken.open()
        taken.close()
    finally:
        link.close()


# ------------------------------------------------------------------ two transports


def udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def datagram_options(udp: dict[str, int], name: str) -> list[str]:
    """The transport peer's flags for robot ``name`` of ``udp`` (robot -> UDP port): listen on
    its port, every other robot's port a datagram peer."""
    options = ["--datagram-listen", f"127.0.0.1:{udp[name]}"]
    for other, other_port in udp.items():
        if other != name:
            options += ["--datagram-peer", f"127.0.0.1:{other_port}"]
    return options


@pytest.mark.integration
def test_states_travel_as_datagrams_and_following_filters_them(peers) -> None:
    swarm = new_swarm()
    port = free_port()
    udp = {name: udp_port() for name in ("l", "near", "far")}

    listener = peers(swarm, "l", *listen_on(port), *datagram_options(udp, "l"))
    near = peers(swarm, "near", *connect_to(port), *datagram_options(udp, "near"))
    far = peers(swarm, "far", *connect_to(port), *datagram_options(udp, "far"))
    assert listener.request(cmd="wait_alive", ids=["near", "far"], timeout_s=10)["ok"]
    assert listener.request(cmd="follow", ids=["near"])["followed"] == ["near"]
    near.request(cmd="publish", count=20, interval_s=0.01, beacon_every=10)
    far.request(cmd="publish", count=20, interval_s=0.01, beacon_every=10)
    assert listener.request(cmd="wait_state", id="near", seq=19, timeout_s=5)["ok"]
    assert listener.request(cmd="wait_state", id="far", seq=10, timeout_s=5)["ok"]
    time.sleep(0.2)
    assert listener.request(cmd="states")["states"]["far"]["seq"] == 10  # its beacon ticks only
    stats = listener.request(cmd="stats")
    # near: 20 states (2 of them on beacon ticks, not copies: one datagram a tick); far: 2
    # beacons decoded, 18 states not followed and not decoded. Nothing from Zenoh samples.
    assert stats["accepted"] == stats["received"] == 22 and not stats["rejections"], stats
    assert stats["datagrams"]["received"] == 40 and stats["datagrams"]["not_followed"] == 18, stats
    assert stats["duplicates"] == 0 and stats["callback_errors"] == 0
    assert near.request(cmd="stats")["datagrams"]["sent"] == 40  # 20 states to each of 2 peers
    # A frame that lies: another swarm, a robot id that is not one, garbage; then one
    # robot's state in a frame naming another (the decoder's id check holds).
    state = StateMessage(id="near", seq=99, tick=99, t=time.monotonic(), pos=(0.0, 0.0), heading=0.0,
                         vel=(0.0, 0.0))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
        for frame in (encode_frame("other", "near", False, encode_state(state)),
                      encode_frame(swarm, "bad/id", False, encode_state(state)), b"\x00garbage",
                      encode_frame(swarm, "near", True, encode_state(state.model_copy(update={"id": "far"})))):
            attacker.sendto(frame, ("127.0.0.1", udp["l"]))
    time.sleep(0.3)
    stats = listener.request(cmd="stats")
    assert stats["datagrams"]["other_swarm"] == 1 and stats["datagrams"]["malformed"] == 2, stats
    assert stats["rejections"] == {"id_mismatch": 1} and stats["callback_errors"] == 0, stats


@pytest.mark.integration
def test_a_robot_withholds_states_from_robots_it_does_not_send_to_but_never_its_beacons(peers) -> None:
    swarm = new_swarm()
    port = free_port()
    udp = {name: udp_port() for name in ("l", "near", "far")}

    listener = peers(swarm, "l", *listen_on(port), *datagram_options(udp, "l"))
    near = peers(swarm, "near", *connect_to(port), *datagram_options(udp, "near"))
    far = peers(swarm, "far", *connect_to(port), *datagram_options(udp, "far"))
    assert listener.request(cmd="wait_alive", ids=["near", "far"], timeout_s=10)["ok"]
    near.request(cmd="publish", count=1)  # l accepts it: now l knows near's address
    assert listener.request(cmd="wait_state", id="near", seq=0, timeout_s=5)["ok"]
    assert listener.request(cmd="send_to", ids=[])["sending_to"] == []
    listener.request(cmd="publish", count=10, interval_s=0.01, beacon_every=5)
    assert far.request(cmd="wait_state", id="l", seq=9, timeout_s=5)["ok"]  # far was never heard: gets all
    time.sleep(0.2)
    assert near.request(cmd="stats")["datagrams"]["received"] == 2  # l's beacons (seq 0 and 5) only
    assert near.request(cmd="states")["states"]["l"]["seq"] == 5
    assert far.request(cmd="stats")["datagrams"]["received"] == 11  # l's 10 and near's one
    assert listener.request(cmd="stats")["datagrams"]["withheld"] == 8
    assert listener.request(cmd="send_to", ids=["near"])["sending_to"] == ["near"]
    listener.request(cmd="publish", count=3, interval_s=0.01)
    assert near.request(cmd="wait_state", id="l", seq=12, timeout_s=5)["ok"]


@pytest.mark.integration
def test_signed_robots_send_each_other_pair_macs_once_they_know_each_other(peers, tmp_path) -> None:
    from agent.identity import make_fleet

    fleet = make_fleet(tmp_path / "keys", ["r1", "r2", "r3"], ["operator"])
    swarm = new_swarm()
    port = free_port()
    udp = {name: udp_port() for name in ("r1", "r2", "r3")}

    def options(name: str) -> list[str]:
        return [*datagram_options(udp, name), "--key", str(fleet.key(name)), "--roster", str(fleet.roster)]

    r1 = peers(swarm, "r1", *listen_on(port), *options("r1"))
    r2 = peers(swarm, "r2", *connect_to(port), *options("r2"))
    r3 = peers(swarm, "r3", *connect_to(port), *options("r3"))
    assert r1.request(cmd="wait_alive", ids=["r2", "r3"], timeout_s=10)["ok"]
    r2.request(cmd="publish", count=1)  # signed (r2 knows no one yet); r1 and r3 learn r2's address
    assert r1.request(cmd="wait_state", id="r2", seq=0, timeout_s=5)["ok"]
    r1.request(cmd="publish", count=5, interval_s=0.01)  # to r2 with a pair MAC, signed to r3 (unknown)
    assert r2.request(cmd="wait_state", id="r1", seq=4, timeout_s=5)["ok"]
    assert r3.request(cmd="wait_state", id="r1", seq=4, timeout_s=5)["ok"]
    sent = r1.request(cmd="stats")["datagrams"]
    assert sent["sent"] == 10 and sent["personal"] == 5, sent
    for receiver in (r2, r3):
        stats = receiver.request(cmd="stats")
        assert stats["accepted"] >= 5 and not stats["rejections"], stats
    # r3 has heard both: each gets its own pair MAC from r3
    r3.request(cmd="publish", count=1)
    assert r2.request(cmd="wait_state", id="r3", seq=0, timeout_s=5)["ok"]
    assert r1.request(cmd="wait_state", id="r3", seq=0, timeout_s=5)["ok"]
    assert r3.request(cmd="stats")["datagrams"]["personal"] == 2
    assert not r1.request(cmd="stats")["rejections"] and not r2.request(cmd="stats")["rejections"]


@pytest.mark.integration
def test_a_transport_whose_datagram_address_is_taken_fails_to_open_cleanly() -> None:
    import subprocess
    import sys

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        taken = holder.getsockname()[1]
        script = (
            "import json\nfrom agent.transport import Transport, TransportConfig\n"
            "from agent.transport.datagrams import DatagramConfig\n"
            f"config = TransportConfig(listen=('tcp/127.0.0.1:{free_port()}',), multicast_scouting=False,"
            f" datagrams=DatagramConfig(listen='127.0.0.1:{taken}'))\n"
            "transport = Transport(config, 's', 'r1')\n"
            "try:\n    transport.open()\n    print('opened')\n"
            "except OSError as error:\n    print('OSError', error.errno)\n"
            "transport.close()\n")
        result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.stdout.startswith("OSError"), (result.stdout, result.stderr[-1000:])


@pytest.mark.integration
@pytest.mark.parametrize("path", ["zenoh", "datagrams"])
def test_the_fault_layer_delays_beacons_as_it_delays_states(peers, path) -> None:
    # The receiver follows "near" only: "far" reaches it by beacons alone. With a 0.25 s
    # added delay both arrive at least that late, on either path.
    swarm = new_swarm()
    port = free_port()
    udp = {name: udp_port() for name in ("l", "near", "far")}

    def options(name: str) -> list[str]:
        return [] if path == "zenoh" else datagram_options(udp, name)

    delay_s = 0.25
    listener = peers(swarm, "l", *listen_on(port), "--delay", str(delay_s), *options("l"))
    near = peers(swarm, "near", *connect_to(port), *options("near"))
    far = peers(swarm, "far", *connect_to(port), *options("far"))
    assert listener.request(cmd="wait_alive", ids=["near", "far"], timeout_s=10)["ok"]
    assert listener.request(cmd="follow", ids=["near"])["followed"] == ["near"]
    time.sleep(0.3)  # the subscription reaches the publishers (Zenoh)
    near.request(cmd="publish", count=10, interval_s=0.01, beacon_every=5)
    far.request(cmd="publish", count=10, interval_s=0.01, beacon_every=5)
    assert listener.request(cmd="wait_state", id="near", seq=9, timeout_s=5)["ok"]
    assert listener.request(cmd="wait_state", id="far", seq=5, timeout_s=5)["ok"]
    states = listener.request(cmd="states")["states"]
    assert states["far"]["seq"] == 5  # far's last beacon, not a state
    for robot in ("near", "far"):
        late_s = states[robot]["received_s"] - states[robot]["t"]
        assert delay_s <= late_s < delay_s + 1.0, (robot, late_s)
    stats = listener.request(cmd="stats")
    assert stats["accepted"] == 12 and stats["callback_errors"] == 0, stats  # 10 of near, far's 2 beacons


@pytest.mark.integration
def test_an_estop_sent_as_datagrams_latches_a_robot_no_zenoh_session_reaches(peers) -> None:
    # The robot's Zenoh session reaches nobody (it listens on a port `tether estop` does not
    # connect to): only the datagrams can stop it. A stop counts from anyone; the frame is
    # counted, and the tool says no subscriber matched (exit 1: delivery unconfirmed).
    import subprocess
    import sys

    swarm = new_swarm()
    robot_udp = udp_port()
    robot = peers(swarm, "r1", *listen_on(free_port()), "--datagram-listen", f"127.0.0.1:{robot_udp}")
    assert not robot.request(cmd="estop")["latched"]
    done = subprocess.run([sys.executable, "-m", "agent.cli", "estop", "--swarm", swarm, "--insecure",
                           "--no-multicast-scouting", "--connect", f"tcp/127.0.0.1:{free_port()}", "--wait", "0.5",
                           "--datagram-peers", f"127.0.0.1:{robot_udp}"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 1 and "no subscriber matched" in done.stderr and "datagrams to 1 robots" in done.stderr, done
    assert robot.request(cmd="wait_estop", latched=True, timeout_s=5)["ok"]
    stats = robot.request(cmd="stats")
    assert stats["datagrams"].get("estop", 0) >= 2 and stats["callback_errors"] == 0, stats
    # A frame of another swarm's e-stop stops nothing here.
    other = peers(new_swarm(), "r2", *listen_on(free_port()), "--datagram-listen", f"127.0.0.1:{udp_port()}")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        sender.sendto(encode_frame(swarm, "estop", False, b"\x00", estop=True), ("127.0.0.1", robot_udp))
    assert not other.request(cmd="estop")["latched"]


def test_estop_frames_round_trip_and_bad_peers_are_named() -> None:
    frame = decode_frame(encode_frame("s", "estop", False, b"body", estop=True))
    assert frame is not None and frame.estop and not frame.beacon and frame.payload == b"body"
    assert not decode_frame(encode_frame("s", "r1", True, b"x")).estop
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "agent.cli", "estop", "--swarm", "s", "--insecure",
                           "--datagram-peers", "nowhere"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr.startswith("tether estop: --datagram-peers: datagram address 'nowhere'"), done
