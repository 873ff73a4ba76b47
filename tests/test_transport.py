"""The Zenoh transport (agent/transport/zenoh_transport.py) between REAL separate processes.

The pure parts have their own files (tests/test_transport_keys.py, _zenoh_config, _faults,
_base, _memory, _observer). Every Zenoh session lives in a child process (tests/helpers/transport_peer.py, `tether
router`, `tether estop`), on explicit loopback endpoints with multicast scouting off and a
swarm name of its own, so concurrent test runs never hear each other. Timings are printed
(run with -s to see them), never asserted beyond generous liveness bounds. States go out
10 ms apart or slower, never in a burst: with congestion control DROP (how states are
published) Zenoh may drop a burst at the sender, which an agent (one state a tick) never sends.
"""
from __future__ import annotations

import json
import queue
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import msgpack
import pytest

from agent.messages import StateMessage, encode_state
from agent.transport import alive_key, beacon_key, estop_key, state_key, truth_key

HELPER = Path(__file__).parent / "helpers" / "transport_peer.py"
TETHER = [sys.executable, "-m", "agent.cli"]
REPLY_TIMEOUT_S = 20.0


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def new_swarm() -> str:
    return f"test-{uuid.uuid4().hex[:12]}"


class Peer:
    """A transport_peer.py child process; request() sends one JSON command, returns the answer."""

    def __init__(self, swarm: str, robot_id: str | None, *options: str) -> None:
        command = [sys.executable, str(HELPER), "--swarm", swarm, *options]
        if robot_id is not None:
            command += ["--id", robot_id]
        self.robot_id = robot_id
        self.process = subprocess.Popen(
            command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, bufsize=1,
        )
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        ready = self._next()
        assert ready.get("ready"), ready

    def _pump(self) -> None:
        for line in self.process.stdout:
            self._lines.put(line)

    def _next(self, timeout_s: float = REPLY_TIMEOUT_S) -> dict:
        try:
            return json.loads(self._lines.get(timeout=timeout_s))
        except queue.Empty:
            self.kill()
            raise AssertionError(f"peer {self.robot_id} silent; stderr: {self.process.stderr.read()[-2000:]}")

    def send(self, **request) -> None:
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()

    def receive(self) -> dict:
        answer = self._next()
        assert "error" not in answer, answer
        return answer

    def request(self, **request) -> dict:
        self.send(**request)
        return self.receive()

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(timeout=10)

    def close(self) -> None:
        if self.process.poll() is None:
            try:
                self.send(cmd="quit")
                self.process.wait(timeout=10)
            except Exception:
                self.kill()


@pytest.fixture
def peers():
    """Start peers with start(...); all are stopped at the end, failures included."""
    started: list[Peer] = []

    def start(swarm: str, robot_id: str | None, *options: str) -> Peer:
        peer = Peer(swarm, robot_id, *options)
        started.append(peer)
        return peer

    yield start
    for peer in started:
        peer.close()


def listen_on(port: int) -> tuple[str, str]:
    return ("--listen", f"tcp/127.0.0.1:{port}")


def connect_to(port: int) -> tuple[str, str]:
    return ("--connect", f"tcp/127.0.0.1:{port}")


def two_peers(peers, swarm: str, *b_options: str) -> tuple[Peer, Peer, int]:
    """Peer a listening on a fresh port, peer b connected to it, each seeing the other alive."""
    port = free_port()
    a = peers(swarm, "a", *listen_on(port))
    b = peers(swarm, "b", *connect_to(port), *b_options)
    assert b.request(cmd="wait_alive", ids=["a"], timeout_s=10)["ok"]
    assert a.request(cmd="wait_alive", ids=["b"], timeout_s=10)["ok"]
    return a, b, port


# -------------------------------------------------------- across processes

FAILED_OPEN = """
import json, threading
from agent.transport import Transport, TransportConfig
transport = Transport(TransportConfig(listen=("tcp/127.0.0.1:99999",), multicast_scouting=False), "s", "r1")
try:
    transport.open()
    outcome = "opened"
except Exception as error:
    outcome = type(error).__name__
threads = sorted(t.name for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive())
transport.close()
transport.close()
print(json.dumps({"outcome": outcome, "threads": threads, "is_open": transport.is_open}))
"""


def test_a_transport_that_fails_to_open_leaves_no_thread_and_closes_twice() -> None:
    # Zenoh refuses the port (> 65535) at open: nothing of the transport may keep running
    # (its fault delay-line thread used to start before zenoh.open and outlive the failure).
    result = subprocess.run([sys.executable, "-c", FAILED_OPEN], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.splitlines()[-1]) == {"outcome": "ZError", "threads": [], "is_open": False}


@pytest.mark.integration
def test_an_observer_hears_every_topic_raw_publishes_nothing_and_holds_no_token(peers) -> None:
    swarm = new_swarm()
    port = free_port()
    a = peers(swarm, "a", *listen_on(port))
    observer = peers(swarm, None, *connect_to(port), "--observe")
    b = peers(swarm, "b", *connect_to(port))
    assert b.request(cmd="wait_alive", ids=["a"], timeout_s=10)["ok"]
    tokens = [["alive", alive_key(swarm, robot), True] for robot in ("a", "b")]
    assert observer.request(cmd="observations", wait_for=tokens, timeout_s=10)["ok"]  # a's by history
    time.sleep(0.3)  # the observer's subscriptions reach the publishers
    a.request(cmd="publish", count=3, interval_s=0.01, beacon_every=2)  # beacons with seq 0 and 2
    a.request(cmd="publish_truth", tick=0)
    a.request(cmd="publish_raw", key_id="a", hex=b"\xc1garbage".hex())  # handed over, not judged
    a.request(cmd="publish_estop")
    expected = [["state", state_key(swarm, "a"), True], ["beacon", beacon_key(swarm, "a"), True],
                ["truth", truth_key(swarm, "a"), True], ["estop", estop_key(swarm), True]]
    heard = observer.request(cmd="observations", wait_for=expected, min_counts={"state": 4}, timeout_s=10)
    assert heard["ok"], heard
    observations = heard["observations"]
    states = [o for o in observations if o["topic"] == "state"]
    assert len(states) == 4 and {o["size"] for o in states} >= {len(b"\xc1garbage")}
    assert len([o for o in observations if o["topic"] == "beacon"]) == 2
    # Nothing to publish with, no token: the robots see only each other.
    observer.send(cmd="publish_estop")
    assert "observer publishes nothing" in observer._next().get("error", "")
    assert a.request(cmd="alive")["alive"] == ["b"] and b.request(cmd="alive")["alive"] == ["a"]
    b.kill()
    gone = observer.request(cmd="observations", wait_for=[["alive", alive_key(swarm, "b"), False]], timeout_s=15)
    assert gone["ok"], gone


@pytest.mark.integration
def test_state_pub_sub_latest_only_and_latency(peers) -> None:
    a, b, _ = two_peers(peers, new_swarm())
    # b polls its table while a publishes 200 states at 100 Hz.
    b.send(cmd="collect", id="a", duration_s=2.6)
    time.sleep(0.1)
    published = a.request(cmd="publish", count=200, interval_s=0.01)
    collected = b.receive()
    states = b.request(cmd="states")["states"]
    assert set(states) == {"a"}  # one entry per robot: the latest, not a queue
    assert states["a"]["seq"] == published["last_seq"] == 199
    assert collected["last_seq"] == 199
    stats = b.request(cmd="stats")
    assert stats["accepted"] == stats["received"] >= 190 and not stats["rejections"]
    assert stats["callback_errors"] == 0
    # And the other direction.
    b.request(cmd="publish", count=3, interval_s=0.01)
    assert a.request(cmd="wait_state", id="b", seq=2, timeout_s=5)["ok"]
    latencies_ms = sorted(1000 * x for x in collected["latencies_s"])
    p50 = statistics.median(latencies_ms)
    p99 = latencies_ms[int(0.99 * (len(latencies_ms) - 1))]
    print(f"\npublish-to-receive latency over {len(latencies_ms)} states across processes: "
          f"p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {latencies_ms[-1]:.3f} ms")


@pytest.mark.integration
def test_hostile_payloads_across_processes_are_counted(peers) -> None:
    a, b, _ = two_peers(peers, new_swarm())
    good = StateMessage(id="a", seq=0, tick=0, t=0.0, pos=(0.0, 0.0), heading=0.0, vel=(0.0, 0.0))
    hostile = {
        "a": [b"\xc1garbage", msgpack.packb({"v": 9}), encode_state(good.model_copy(update={"id": "z"})),
              msgpack.packb({**good.model_dump(), "t": float("nan")})],
        "c": [encode_state(good)],  # a state of "a" on c's key
    }
    # First a good state both ways of the route: a raw put before a knows of b's subscriber
    # goes nowhere (seen on a loaded machine).
    a.request(cmd="publish", count=1)
    assert b.request(cmd="wait_state", id="a", seq=0, timeout_s=5)["ok"]
    for key_id, payloads in hostile.items():
        for payload in payloads:
            a.request(cmd="publish_raw", key_id=key_id, hex=payload.hex())
    a.request(cmd="publish", count=1)
    assert b.request(cmd="wait_state", id="a", seq=1, timeout_s=5)["ok"]
    stats = b.request(cmd="stats")
    assert stats["rejections"] == {"undecodable": 1, "wrong_version": 1, "id_mismatch": 2, "non_finite": 1}
    assert stats["accepted"] == 2 and stats["callback_errors"] == 0


@pytest.mark.integration
def test_liveliness_discovery_death_on_sigkill_and_rejoin(peers) -> None:
    swarm = new_swarm()
    port = free_port()
    a = peers(swarm, "a", *listen_on(port))
    started_s = time.monotonic()
    b = peers(swarm, "b", *connect_to(port))
    seen = b.request(cmd="wait_alive", ids=["a"], timeout_s=10)
    assert seen["ok"] and seen["alive"] == ["a"]  # history: a's token predates b
    print(f"\ndiscovery: a seen alive {1000 * (seen['peers']['a']['appeared_s'] - started_s):.0f} ms "
          "after b's process started (includes Python start-up)")
    c = peers(swarm, "c", *connect_to(port))
    assert b.request(cmd="wait_alive", ids=["a", "c"], timeout_s=10)["ok"]
    c.request(cmd="publish", count=5, interval_s=0.01)
    assert b.request(cmd="wait_state", id="c", seq=4, timeout_s=5)["ok"]

    killed_s = time.monotonic()
    c.process.send_signal(signal.SIGKILL)
    c.process.wait(timeout=5)
    gone = b.request(cmd="wait_gone", id="c", timeout_s=15)
    assert gone["ok"], gone
    vanished_s = gone["peers"]["c"]["vanished_s"]
    detection_s = vanished_s - killed_s
    print(f"death: SIGKILLed c seen gone by b after {1000 * detection_s:.0f} ms")
    assert detection_s < 5.0
    assert b.request(cmd="alive")["alive"] == ["a"]

    # Restarted with the same id, c rejoins and its seq, from 0 again, is accepted.
    c2 = peers(swarm, "c", *connect_to(port))
    assert b.request(cmd="wait_alive", ids=["c"], timeout_s=10)["ok"]
    c2.request(cmd="publish", count=2, interval_s=0.01)
    # (exact: the dead c's seq-4 state may still be the latest until c2's arrive)
    assert b.request(cmd="wait_state", id="c", seq=1, exact=True, timeout_s=5)["ok"]
    assert b.request(cmd="states")["states"]["c"]["seq"] == 1
    assert "old_seq" not in b.request(cmd="stats")["rejections"]


@pytest.mark.integration
def test_frozen_peer_is_declared_gone_after_the_lease(peers) -> None:
    # SIGSTOP keeps the socket open: only the lease (here 1 s) can tell, as for a cut link.
    swarm = new_swarm()
    port = free_port()
    a = peers(swarm, "a", *listen_on(port), "--lease", "1")
    b = peers(swarm, "b", *connect_to(port), "--lease", "1")
    assert a.request(cmd="wait_alive", ids=["b"], timeout_s=10)["ok"]
    stopped_s = time.monotonic()
    b.process.send_signal(signal.SIGSTOP)
    try:
        gone = a.request(cmd="wait_gone", id="b", timeout_s=15)
    finally:
        b.process.send_signal(signal.SIGCONT)
    assert gone["ok"], gone
    detection_s = gone["peers"]["b"]["vanished_s"] - stopped_s
    print(f"\nfrozen peer (SIGSTOP) seen gone after {1000 * detection_s:.0f} ms with a 1 s lease")
    assert detection_s < 5.0


def run_estop(swarm: str, port: int, *options: str) -> tuple[subprocess.CompletedProcess, float]:
    started_s = time.monotonic()
    result = subprocess.run(
        [*TETHER, "estop", "--swarm", swarm, *connect_to(port), "--no-multicast-scouting", *options],
        capture_output=True, text=True, timeout=30,
    )
    return result, time.monotonic() - started_s


@pytest.mark.integration
def test_estop_latches_across_processes_until_reset(peers) -> None:
    swarm = new_swarm()
    a, b, port = two_peers(peers, swarm)
    assert a.request(cmd="estop")["latched"] is False
    result, took_s = run_estop(swarm, port)
    assert result.returncode == 0, result.stderr
    for peer in (a, b):  # b is reached too, though the CLI only connected to a
        status = peer.request(cmd="wait_estop", latched=True, timeout_s=5)
        assert status["ok"], (peer.robot_id, status)
    print(f"\ntether estop: {took_s * 1000:.0f} ms wall time ({result.stdout.strip()})")
    time.sleep(0.3)
    assert all(p.request(cmd="estop")["latched"] for p in (a, b))  # latched, stays latched
    result, _ = run_estop(swarm, port, "--reset", "--insecure")  # these peers hold no roster
    assert result.returncode == 0, result.stderr
    for peer in (a, b):
        assert peer.request(cmd="wait_estop", latched=False, timeout_s=5)["ok"]
    # Nobody listening on another swarm: reported, non-zero.
    result, _ = run_estop(new_swarm(), port, "--wait", "0.3", "--repeat-for", "0")
    assert result.returncode == 1 and "no subscriber" in result.stderr


@pytest.mark.integration
def test_injected_drop_rate_is_close_to_configured(peers) -> None:
    a, b, _ = two_peers(peers, new_swarm(), "--drop", "0.3", "--seed", "11")
    a.request(cmd="publish", count=600, interval_s=0.001)
    a.request(cmd="publish", count=1)  # a marker well after the rest
    time.sleep(0.5)
    stats = b.request(cmd="stats")
    heard = stats["received"] + stats["injected"].get("drop", 0)
    drop_rate = stats["injected"].get("drop", 0) / heard
    print(f"\ninjected drop rate {drop_rate:.3f} over {heard} samples (configured 0.30)")
    assert heard >= 590
    assert abs(drop_rate - 0.3) < 0.08  # > 4 binomial standard deviations
    assert stats["accepted"] == stats["received"] and not stats["rejections"]


@pytest.mark.integration
def test_partition_deaf_to_one_peer(peers) -> None:
    swarm = new_swarm()
    port = free_port()
    a = peers(swarm, "a", *listen_on(port))
    c = peers(swarm, "c", *connect_to(port))
    b = peers(swarm, "b", *connect_to(port), "--deaf-to", "a")
    assert b.request(cmd="wait_alive", ids=["a", "c"], timeout_s=10)["ok"]
    assert c.request(cmd="wait_alive", ids=["a", "b"], timeout_s=10)["ok"]
    a.request(cmd="publish", count=20, interval_s=0.01)
    c.request(cmd="publish", count=20, interval_s=0.01)
    assert b.request(cmd="wait_state", id="c", seq=19, timeout_s=5)["ok"]
    assert c.request(cmd="wait_state", id="a", seq=19, timeout_s=5)["ok"]  # c hears a
    time.sleep(0.2)
    assert set(b.request(cmd="states")["states"]) == {"c"}
    stats = b.request(cmd="stats")
    assert stats["injected"].get("partition", 0) >= 15
    assert "a" in b.request(cmd="alive")["alive"]  # deaf to its states, a stays alive: stale, not dead


@pytest.mark.integration
def test_following_some_robots_hears_only_their_states_and_every_beacon(peers) -> None:
    swarm = new_swarm()
    port = free_port()
    listener = peers(swarm, "l", *listen_on(port))
    near = peers(swarm, "near", *connect_to(port))
    far = peers(swarm, "far", *connect_to(port))
    assert listener.request(cmd="wait_alive", ids=["near", "far"], timeout_s=10)["ok"]
    assert listener.request(cmd="follow", ids=["near"])["followed"] == ["near"]
    time.sleep(0.3)  # the subscription reaches the publishers
    near.request(cmd="publish", count=20, interval_s=0.01, beacon_every=10)
    far.request(cmd="publish", count=20, interval_s=0.01, beacon_every=10)
    assert listener.request(cmd="wait_state", id="near", seq=19, timeout_s=5)["ok"]
    assert listener.request(cmd="wait_state", id="far", seq=10, timeout_s=5)["ok"]
    time.sleep(0.2)
    states = listener.request(cmd="states")["states"]
    assert states["far"]["seq"] == 10  # only its beacons (seq 0 and 10) reach us
    stats = listener.request(cmd="stats")
    # near: 20 states + 2 beacon copies (ignored as duplicates); far: 2 beacons
    assert stats["accepted"] == 22 and stats["duplicates"] == 2 and not stats["rejections"], stats
    # Back to everyone: far's states arrive again.
    assert listener.request(cmd="follow", ids=None)["followed"] is None
    time.sleep(0.3)
    far.request(cmd="publish", count=5, interval_s=0.01)
    assert listener.request(cmd="wait_state", id="far", seq=24, timeout_s=5)["ok"]


def publish_until_heard(sender: "Peer", sender_id: str, receiver: "Peer", rounds: int = 5) -> dict:
    """Publish bursts of 10 states at a robot's pace until ``receiver`` holds the last one.
    A token can reach a peer before the subscriber declared with it does, so a first burst
    may find no route yet (seen once in CI through a router: the receiver never held the
    burst's last state); robots publish every tick, and so does this."""
    heard: dict = {}
    for _ in range(rounds):
        last = sender.request(cmd="publish", count=10, interval_s=0.01)["last_seq"]
        heard = receiver.request(cmd="wait_state", id=sender_id, seq=last, timeout_s=1.0)
        if heard["ok"]:
            break
    return heard


@pytest.mark.integration
def test_router_with_two_clients() -> None:
    swarm = new_swarm()
    port = free_port()
    router = subprocess.Popen(
        [*TETHER, "router", *listen_on(port), "--no-multicast-scouting"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    clients: list[Peer] = []
    try:
        banner = router.stdout.readline()
        assert "listening on" in banner, (banner, router.stderr.read() if router.poll() is not None else "")
        clients = [Peer(swarm, rid, "--mode", "client", *connect_to(port)) for rid in ("a", "b")]
        a, b = clients
        assert a.request(cmd="wait_alive", ids=["b"], timeout_s=10)["ok"]
        assert b.request(cmd="wait_alive", ids=["a"], timeout_s=10)["ok"]
        for sender, sender_id, receiver in ((a, "a", b), (b, "b", a)):
            heard = publish_until_heard(sender, sender_id, receiver)
            assert heard["ok"], (sender_id, heard)
        b.kill()
        assert a.request(cmd="wait_gone", id="b", timeout_s=15)["ok"]
    finally:
        for client in clients:
            client.close()
        router.send_signal(signal.SIGTERM)
        try:
            assert router.wait(timeout=10) == 0, router.stderr.read()
        finally:
            if router.poll() is None:
                router.kill()


def test_router_rejects_bad_arguments() -> None:
    result = subprocess.run([*TETHER, "router", "--listen", "nonsense"], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "endpoint" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    result = subprocess.run([*TETHER, "router", "--config", "/nonexistent.json5"], capture_output=True, text=True,
                            timeout=30)
    assert result.returncode == 2 and "/nonexistent.json5" in result.stderr
    result = subprocess.run([*TETHER, "estop", "--swarm", "a/b"], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "--swarm" in result.stderr
