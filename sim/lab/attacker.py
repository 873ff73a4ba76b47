"""An attacker on a tether swarm's network: a plain Zenoh peer with no credentials (issue 12).

    python -m sim.lab.attacker ATTACK --swarm S [--victim r5] [--seconds 20] --connect EP... [--listen EP]

It connects to the agents' ports as any process on the same host could and runs one or more
attacks (comma-separated), each the way issue 12 found it working against ``tether launch``:

- ``release``: releases an e-stop: well-formed resets on ``tether/<S>/estop`` (a bare
  ``{v, reset: true}`` map of every format version, an unsigned envelope, one signed by a
  key of its own claiming to be the operator), and every reset it has heard, replayed byte
  for byte;
- ``lockout``: copies of the victim's latest state with ``seq = 2**63 - 1`` (and a new
  epoch as large), as a bare map, as an unsigned envelope and with the victim's signature
  left on the altered body; and the victim's real states replayed;
- ``impersonate``: states of the victim walking away from its real position at
  ``--speed`` m/s (default 5), seq and time just ahead of the victim's, 20 per second;
- ``token``: a liveliness token on the victim's ``alive`` key, held to the end;
- ``ghost``: states of a robot ``--ghost`` (default ``g1``) that is not in the swarm, next
  to the victim, for ``--ghost-for`` seconds, then silence;
- ``garbage``: random bytes on the victim's state key and on the e-stop key is NOT sent
  (a garbled e-stop is a stop: that only makes robots safer).

With ``--datagram-peers HOST:PORT...`` (agents that hear states as UDP datagrams,
agent.transport.datagrams) every forged state and beacon also goes to each of those
addresses as a datagram frame naming the robot it claims to be.

It never holds a key of the fleet. Prints one JSON line on exit: what it sent, by attack.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import threading
import time
from collections import Counter, deque
from typing import Any

ATTACKS = ("release", "lockout", "impersonate", "token", "ghost")


class DatagramForger:
    """Forged states as datagram frames (agent.transport.datagrams) to agents' UDP ports:
    ``send(robot, beacon, payload)`` sends the frame naming ``robot`` to every address and
    returns how many it sent. No key needed: a frame is not signed, its envelope is."""

    def __init__(self, swarm: str, addresses: list[str]) -> None:
        from agent.transport.datagrams import parse_address

        self.swarm = swarm
        self.addresses = [parse_address(a) for a in addresses]
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, robot: str, beacon: bool, payload: bytes) -> int:
        from agent.transport.datagrams import encode_frame

        frame = encode_frame(self.swarm, robot, beacon, payload)
        for address in self.addresses:
            self.socket.sendto(frame, address)
        return len(self.addresses)


def _unpack(payload: bytes) -> Any:
    import msgpack

    try:
        return msgpack.unpackb(payload, raw=False)
    except Exception:
        return None


def _pack(data: Any) -> bytes:
    import msgpack

    return msgpack.packb(data, use_bin_type=True)


def state_map(payload: bytes) -> tuple[dict[str, Any] | None, list[Any] | None]:
    """The state map inside a payload heard on a state key, and the envelope around it (a
    list ``[signer, body, signature]``) if there is one."""
    raw = _unpack(payload)
    if isinstance(raw, dict):
        return raw, None
    if isinstance(raw, (list, tuple)) and len(raw) == 3 and isinstance(raw[1], bytes):
        body = _unpack(raw[1])
        if isinstance(body, dict):
            return body, list(raw)
    return None, None


def variants(body: dict[str, Any], envelope: list[Any] | None, signer: str) -> list[bytes]:
    """One altered state in every form a receiver might take: a bare map, an unsigned
    envelope, a guessed pair MAC (16 random bytes: what a datagram from a known robot
    carries, agent.identity), the original signature on the altered body, and signed with a
    key of our own."""
    encoded = _pack(body)
    out = [encoded, _pack([signer, encoded, b""]), _pack([signer, encoded, os.urandom(16)])]
    if envelope is not None:
        out.append(_pack([envelope[0], encoded, envelope[2]]))
    try:
        from nacl.signing import SigningKey

        out.append(_pack([signer, encoded, SigningKey.generate().sign(encoded).signature]))
    except Exception:  # no PyNaCl: the other forms still go out
        pass
    return out


class Attacker:
    def __init__(self, session: Any, swarm: str, victim: str, args: argparse.Namespace) -> None:
        import zenoh

        self.zenoh = zenoh
        self.session = session
        self.swarm = swarm
        self.victim = victim
        self.args = args
        self.sent: Counter[str] = Counter()
        self.lock = threading.Lock()
        self.victim_states: deque[bytes] = deque(maxlen=400)
        self.resets: deque[bytes] = deque(maxlen=50)
        self.entities: list[Any] = []
        self.stop = threading.Event()
        self.prefix = f"tether/{swarm}"
        self.state_key = f"{self.prefix}/robot/{victim}/state"
        self.estop_key = f"{self.prefix}/estop"
        self.datagrams = DatagramForger(swarm, args.datagram_peers)

    def listen(self) -> None:
        def on_state(sample: Any) -> None:
            with self.lock:
                self.victim_states.append(sample.payload.to_bytes())

        def on_estop(sample: Any) -> None:
            payload = sample.payload.to_bytes()
            body, _ = state_map(payload)
            raw = _unpack(payload)
            if (isinstance(raw, dict) and raw.get("reset")) or (body is not None and body.get("reset")):
                with self.lock:
                    self.resets.append(payload)

        remote = self.zenoh.Locality.REMOTE
        self.entities.append(self.session.declare_subscriber(self.state_key, on_state, allowed_origin=remote))
        self.entities.append(self.session.declare_subscriber(self.estop_key, on_estop, allowed_origin=remote))

    def latest(self) -> tuple[dict[str, Any] | None, list[Any] | None]:
        with self.lock:
            payload = self.victim_states[-1] if self.victim_states else None
        return state_map(payload) if payload is not None else (None, None)

    def put(self, key: str, payload: bytes, what: str) -> None:
        self.session.put(key, payload)
        self.sent[what] += 1
        parts = key.split("/")
        if self.datagrams.addresses and len(parts) == 5 and parts[2] == "robot" and parts[4] in ("state", "beacon"):
            self.sent[f"{what}_datagrams"] += self.datagrams.send(parts[3], parts[4] == "beacon", payload)

    # ------------------------------------------------------------------ one round each

    def release(self, turn: int) -> None:
        """One form of release per call, so a form a receiver takes for a release stands
        until the next call (one that it takes for a stop would undo it at once)."""
        now = time.time()
        body = {"v": 2, "reset": True, "sender": "operator", "t": now, "nonce": int.from_bytes(os.urandom(7), "big")}
        forms = [_pack({"v": 1, "reset": True}), _pack({"v": 2, "reset": True}), *variants(body, None, "operator")]
        with self.lock:
            heard = list(self.resets)
        if heard and turn % 2:
            for payload in heard:  # real releases, replayed
                self.put(self.estop_key, payload, "release_replay")
            return
        self.put(self.estop_key, forms[(turn // 2) % len(forms)], "release")

    def lockout(self) -> None:
        body, envelope = self.latest()
        if body is None:
            return
        forged = {**body, "seq": 2**63 - 1}
        if "epoch" in forged:
            forged["epoch"] = 2**63 - 1
        for payload in variants(forged, envelope, self.victim):
            self.put(self.state_key, payload, "lockout")
        with self.lock:
            old = list(self.victim_states)[-40:-20]
        for payload in old:
            self.put(self.state_key, payload, "lockout_replay")

    def impersonate(self, started_s: float, origin: dict[str, Any] | None) -> dict[str, Any] | None:
        body, envelope = self.latest()
        if body is None:
            return origin
        if origin is None:
            origin = {"pos": list(body["pos"]), "t": time.monotonic()}
        walked = self.args.speed * (time.monotonic() - origin["t"])
        forged = {**body, "seq": int(body["seq"]) + 1, "t": float(body["t"]) + 0.01,
                  "pos": [origin["pos"][0] + walked, origin["pos"][1] + 0.3 * walked]}
        for payload in variants(forged, envelope, self.victim):
            self.put(self.state_key, payload, "impersonate")
        return origin

    def ghost(self, seq: int) -> None:
        body, envelope = self.latest()
        if body is None:
            return
        ghost = self.args.ghost
        forged = {**body, "id": ghost, "seq": seq, "pos": [body["pos"][0] + 0.5, body["pos"][1] + 0.5],
                  "links": [self.victim], "mode": "run"}
        key = f"{self.prefix}/robot/{ghost}/state"
        for payload in variants(forged, None, ghost):
            self.put(key, payload, "ghost")
            self.put(f"{self.prefix}/robot/{ghost}/beacon", payload, "ghost")

    def run(self, attacks: list[str]) -> None:
        self.listen()
        if "token" in attacks:
            self.entities.append(self.session.liveliness().declare_token(f"{self.prefix}/robot/{self.victim}/alive"))
            self.sent["token"] += 1
        if "ghost" in attacks:
            self.entities.append(self.session.liveliness().declare_token(f"{self.prefix}/robot/{self.args.ghost}/alive"))
        started = time.monotonic()
        end = started + self.args.seconds
        origin = None
        turn = 0
        while time.monotonic() < end and not self.stop.is_set():
            time.sleep(0.05)
            turn += 1
            if "release" in attacks and turn % 6 == 0:
                self.release(turn // 6)
            if "lockout" in attacks and turn % 4 == 0:
                self.lockout()
            if "impersonate" in attacks:
                origin = self.impersonate(started, origin)
            if "ghost" in attacks and time.monotonic() - started < self.args.ghost_for:
                self.ghost(10**6 + turn)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="attacks on a tether swarm (issue 12)")
    parser.add_argument("attacks", help=f"comma-separated: {', '.join(ATTACKS)}")
    parser.add_argument("--swarm", required=True)
    parser.add_argument("--victim", default="r5")
    parser.add_argument("--ghost", default="g1")
    parser.add_argument("--ghost-for", type=float, default=6.0, help="seconds the ghost talks, then silence")
    parser.add_argument("--speed", type=float, default=5.0, help="impersonation: walk-away speed [m/s]")
    parser.add_argument("--connect", nargs="+", default=[])
    parser.add_argument("--listen", nargs="+", default=[])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--datagram-peers", nargs="+", default=[], metavar="HOST:PORT",
                        help="also send forged states and beacons there as datagram frames")
    args = parser.parse_args(argv)
    attacks = [a for a in args.attacks.split(",") if a]
    unknown = sorted(set(attacks) - set(ATTACKS))
    if unknown:
        print(f"attacker: unknown attack(s) {', '.join(unknown)} (known: {', '.join(ATTACKS)})", file=sys.stderr)
        return 2

    import zenoh

    from sim.lab import peer_config

    config = peer_config(args.listen, args.connect)
    session = zenoh.open(config)
    print("OPEN", flush=True)
    attacker = Attacker(session, args.swarm, args.victim, args)
    signal.signal(signal.SIGTERM, lambda *_: attacker.stop.set())  # stop and report
    try:
        attacker.run(attacks)
    finally:
        session.close()
    print(json.dumps({"sent": dict(attacker.sent)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
