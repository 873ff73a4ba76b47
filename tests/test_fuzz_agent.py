"""Thousands of malformed and hostile payloads at a running agent's state keys, over real
Zenoh, and as datagram frames at its UDP port (agent.transport.datagrams): the agent (a real
`tether agent` process, verifying signatures against the roster) keeps its tick rate and
counts every one: unsigned, forged and unknown senders before their body is read, bad bodies
signed with a real robot's key behind the signature check, and datagrams that are no frame,
another swarm's or claim to be its own.
"""
from __future__ import annotations

import math
import os
import random
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import msgpack
import pytest

from agent.identity import SigningIdentity, load_key, make_fleet, seal
from agent.messages import MAX_PAYLOAD_BYTES, REJECTION_REASONS, StateMessage
from agent.transport.keys import state_key
from agent.transport.datagrams import encode_frame
from sim.processes import free_dual_ports, read_events

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]


def state(robot: str, seq: int, pos=(1.0, 1.0), t: float = 0.0, **fields) -> dict:
    """A state map as the wire carries it, with ``fields`` overriding (possibly badly)."""
    data = StateMessage(id=robot, seq=seq, tick=seq, t=0.0, pos=(1.0, 1.0), heading=0.0, vel=(0.0, 0.0)).model_dump()
    data.update(pos=list(pos), t=t, vel=list(data["vel"]), links=list(data["links"]))
    data.update(fields)
    return data


def hostile_payloads(rng: random.Random, count_per_kind: int, swarm: str, keys: dict[str, SigningIdentity]
                     ) -> list[tuple[str, bytes, str]]:
    """(sender key id, payload, expected outcome) for every kind of bad input: forged and
    unsigned envelopes, senders not in the roster, and bad bodies signed with a real robot's
    key (a compromised robot: what the decoder checks behind the signature); plus valid
    states from p2 so replays and jumps have something to be compared with."""
    items: list[tuple[str, bytes, str]] = []
    pack = lambda data: msgpack.packb(data, use_bin_type=True)  # noqa: E731

    def signed(robot: str, data: dict | bytes, by: str | None = None) -> bytes:
        body = data if isinstance(data, bytes) else pack(data)
        return seal(keys[by or robot], by or robot, state_key(swarm, robot), body)

    stranger = SigningIdentity.generate("p4", "robot")  # a key the roster does not list
    now = time.time()  # states are stamped now (robot time = wall time here): not expired, not from the future
    seq = 0
    previous = None
    for n in range(count_per_kind):
        # a valid state of "p2", then the same bytes again (a repeat: not delivered, not a
        # rejection), a replay of the one before (old_seq) and an impossible jump
        seq += 10
        valid = signed("p2", state("p2", seq, t=now + seq * 1e-4))
        items.append(("p2", valid, "accepted"))
        items.append(("p2", valid, "repeat"))
        if previous is not None:
            items.append(("p2", previous, "old_seq"))
        previous = valid
        items.append(("p2", signed("p2", state("p2", seq + 1, pos=(1e6, 0.0), t=now + seq * 1e-4 + 1e-5)),
                      "impossible_jump"))
        items.append(("p2", signed("p2", state("p1", seq + 2, t=now + seq * 1e-4 + 1e-5)), "id_mismatch"))  # claims the agent
        items.append(("p3", bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 64))), "random"))
        items.append(("p3", signed("p3", state("p3", n))[: rng.randint(1, 20)], "undecodable"))  # truncated
        items.append(("p3", pack([1, 2, 3]), "undecodable"))
        items.append(("p3", pack(state("p3", n)), "unsigned"))  # a bare map: no envelope
        items.append(("p3", seal(None, "p3", state_key(swarm, "p3"), pack(state("p3", n))), "unsigned"))
        items.append(("p3", signed("p3", state("p3", n), by="p2"), "id_mismatch"))  # p2 signing on p3's key
        items.append(("p3", pack(["p3", pack(state("p3", n)), keys["p2"].sign(state_key(swarm, "p3"),
                                                                               pack(state("p3", n)))]), "bad_signature"))
        items.append(("p3", pack(["p3", pack(state("p3", n + 1)), keys["p3"].sign(state_key(swarm, "p3"),
                                                                                         pack(state("p3", n)))]),
                      "bad_signature"))  # p3's signature of another body
        items.append(("p4", seal(stranger, "p4", state_key(swarm, "p4"), pack(state("p4", n))), "unknown_sender"))
        items.append(("p3", signed("p3", state("p3", n, v=3)), "wrong_version"))
        items.append(("p3", signed("p3", state("p3", n, pos=(math.nan, 0.0))), "non_finite"))
        items.append(("p3", signed("p3", state("p3", n, t=math.inf)), "non_finite"))
        items.append(("p3", signed("p3", state("p3", n, mode="fly")), "schema"))
        items.append(("p3", signed("p3", {**state("p3", n), "extra": 1}), "schema"))
        items.append(("p3", signed("p3", state("p3", n, links=["../*"])), "schema"))
        items.append(("p3", signed("p3", {**state("p3", n), "seq": -1}), "schema"))
        items.append(("p3", b"\x00" * (MAX_PAYLOAD_BYTES + 1), "oversize"))
        items.append(("p3", signed("p3", pack({"v": 2, "links": ["x"] * 5000})), "undecodable"))  # over the array limit
        items.append(("p3", b"\xdd\xff\xff\xff\xff", "undecodable"))  # array header claiming 4G items
    return items


def send_datagrams(port: int, swarm: str, items: list[tuple[str, bytes, str]]) -> Counter[str]:
    """Each payload in a frame naming its sender, at ``port``, then frames that are not the
    swarm's: garbage, another swarm's, ones claiming to be the agent itself. Paced (a burst
    larger than the socket's buffer would be lost in the kernel, uncounted). Returns what
    the agent should count under ``datagrams``."""
    import socket

    rng = random.Random(5)
    extra = ([b"\x00" + bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 40))) for _ in range(100)]
             + [encode_frame("not-" + swarm, "p2", False, payload) for _, payload, _ in items[:50]]
             + [encode_frame(swarm, "p1", False, payload) for _, payload, _ in items[:50]])
    frames = [encode_frame(swarm, robot, False, payload) for robot, payload, _ in items] + extra
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        for index, frame in enumerate(frames):
            sender.sendto(frame, ("127.0.0.1", port))
            if index % 20 == 19:
                time.sleep(0.002)
    return Counter(received=len(frames), malformed=100, other_swarm=50, own=50)


@pytest.mark.parametrize("path", ["zenoh", "datagrams"])
def test_hostile_payloads_are_all_counted_and_the_tick_rate_holds(tmp_path, path):
    import zenoh

    from agent.transport import TransportConfig, Transport, build_zenoh_config, state_key

    swarm = f"fuzz-{os.getpid()}-{int(time.time())}"
    fleet = make_fleet(tmp_path / "keys", ["p1", "p2", "p3"])  # the agent p1 verifies against this roster
    keys = {robot: load_key(fleet.key(robot)) for robot in ("p2", "p3")}
    agent_port, fuzzer_port = free_dual_ports(2)  # the agent's UDP port has its TCP port's number
    ticks = 80  # 8 s at 10 Hz
    t0 = math.ceil(time.time() + 3.0)
    log = tmp_path / "p1.log"
    agent = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "agent", "--scenario", str(ROOT / "scenarios/paper3.toml"), "--id", "p1",
         "--swarm", swarm, "--t0", str(t0), "--ticks", str(ticks), "--listen", f"tcp/127.0.0.1:{agent_port}",
         "--connect", f"tcp/127.0.0.1:{fuzzer_port}", "--key", str(fleet.key("p1")), "--roster", str(fleet.roster),
         *(["--datagram-listen", f"127.0.0.1:{agent_port}"] if path == "datagrams" else [])],
        cwd=ROOT, stdout=log.open("wb"), stderr=subprocess.STDOUT, process_group=0,
    )
    rng = random.Random(4)
    items = hostile_payloads(rng, 200, swarm, keys)
    if path == "datagrams":  # no UDP datagram holds more than 65 507 bytes: oversize cannot be sent
        items = [item for item in items if item[2] != "oversize"]
    expected = Counter(outcome for _, _, outcome in items)
    expected_datagrams: Counter[str] = Counter()
    try:
        config = TransportConfig(listen=(f"tcp/127.0.0.1:{fuzzer_port}",), connect=(f"tcp/127.0.0.1:{agent_port}",),
                                 multicast_scouting=False)
        with Transport(config, swarm, None) as observer:
            deadline = time.monotonic() + 30
            while "p1" not in observer.alive_peers():
                assert time.monotonic() < deadline, "agent never came up"
                time.sleep(0.05)
            while time.time() < t0 + 1.0:  # blast while the loop runs
                time.sleep(0.05)
            started = time.monotonic()
            if path == "datagrams":
                expected_datagrams = send_datagrams(agent_port, swarm, items)
            else:
                session = observer.session
                publishers = {
                    robot: session.declare_publisher(state_key(swarm, robot),
                                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                                     reliability=zenoh.Reliability.RELIABLE)
                    for robot in ("p2", "p3", "p4")
                }
                for robot, payload, _ in items:
                    publishers[robot].put(payload)
            blast_s = time.monotonic() - started
            print(f"sent {len(items)} payloads in {blast_s:.2f} s")
            assert agent.wait(ticks * 0.1 + 30) == 0
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
    stopped = [e for e in read_events(log) if e.get("event") == "stopped"][-1]
    rejected = Counter(stopped["rejected"])
    assert set(rejected) <= set(REJECTION_REASONS)
    # Every payload reached the decoder and was either accepted or counted under a reason.
    assert stopped["states_received"] == len(items)
    assert stopped["states_accepted"] + sum(rejected.values()) + stopped["duplicates"] == len(items)
    assert stopped["duplicates"] == expected["repeat"]
    assert stopped["states_accepted"] == expected["accepted"]
    for reason in ("old_seq", "impossible_jump", "wrong_version", "non_finite", "schema", "id_mismatch", "oversize",
                   "bad_signature", "unknown_sender"):
        assert rejected[reason] == expected[reason], reason
    # Random bytes are undecodable, or (rarely) a bare msgpack map: unsigned.
    assert (rejected["undecodable"] + rejected["unsigned"] - expected["unsigned"]
            == expected["undecodable"] + expected["random"])
    assert stopped["callback_errors"] == 0
    if path == "datagrams":  # and every datagram that was no state of this swarm's peers was counted
        datagrams = stopped["datagrams"]
        for counter in ("received", "malformed", "other_swarm", "own"):
            assert datagrams.get(counter, 0) == expected_datagrams[counter], (counter, datagrams)
    # The loop kept its rate: every tick ran, none skipped, starts on time (generous bound).
    assert stopped["ticks"] == ticks
    assert stopped["skipped_ticks"] == 0
    assert stopped["jitter_p99_ms"] < 50.0
    assert stopped["decide_errors"] == 0
