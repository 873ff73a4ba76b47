"""A rogue Zenoh publisher on another robot's state key (hostile-input fault, issue 7).

    python -m sim.lab.rogue --swarm S --victim r5 --connect EP... --listen EP [--seconds 20]

It listens to the real victim's states and, every 20 ms, publishes on
``tether/<S>/robot/<victim>/state`` one of (in turn):

- ``nan``: the victim's latest state with a NaN position, in the victim's envelope with its
  signature left on (the body changed: ``bad_signature``; insecure agents: ``non_finite``);
- ``replay``: a real state of the victim from ~1 s ago, byte for byte (``old_seq``);
- ``teleport``: the latest state moved 20 m, seq + 1, t + 0.1, unsigned (``unsigned``;
  insecure agents: an impossible jump);
- ``future``: the latest state moved 20 m with seq + 10**6 and t + 10**4, as a bare map
  (``unsigned``; insecure agents: ``future_time``);
- ``garbage``: random bytes (``undecodable``).

It holds no key of the fleet (sim/lab/attacker.py has the attacks of issue 12). With
``--datagram-peers HOST:PORT...`` each payload also goes to those agents' UDP ports as a
datagram frame naming the victim (agents with datagram states hear nothing else).

Prints one JSON line with what it sent, by kind, on exit.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import Counter, deque


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--swarm", required=True)
    parser.add_argument("--victim", required=True)
    parser.add_argument("--connect", nargs="+", default=[])
    parser.add_argument("--listen", nargs="+", default=[])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--kinds", default="nan,replay,teleport,future,garbage")
    parser.add_argument("--datagram-peers", nargs="+", default=[], metavar="HOST:PORT")
    args = parser.parse_args(argv)

    import msgpack
    import zenoh

    from agent.transport import state_key
    from sim.lab.attacker import DatagramForger, state_map

    from sim.lab import peer_config

    config = peer_config(args.listen, args.connect)
    key = state_key(args.swarm, args.victim)
    history: deque[tuple[float, bytes]] = deque(maxlen=200)
    sent: Counter[str] = Counter()
    datagrams = DatagramForger(args.swarm, args.datagram_peers)
    session = zenoh.open(config)
    try:
        session.declare_subscriber(key, lambda s: history.append((time.monotonic(), s.payload.to_bytes())),
                                   allowed_origin=zenoh.Locality.REMOTE)
        publisher = session.declare_publisher(key, express=True)
        kinds = args.kinds.split(",")
        end = time.monotonic() + args.seconds
        turn = 0
        while time.monotonic() < end:
            time.sleep(0.02)
            if not history:
                continue
            kind = kinds[turn % len(kinds)]
            turn += 1
            latest, envelope = state_map(history[-1][1])
            if latest is None:
                continue
            signer = envelope[0] if envelope is not None else args.victim
            signature = envelope[2] if envelope is not None else b""

            def enveloped(body: dict, sig: bytes) -> bytes:
                return msgpack.packb([signer, msgpack.packb(body, use_bin_type=True), sig], use_bin_type=True)

            if kind == "nan":
                payload = enveloped({**latest, "pos": [math.nan, latest["pos"][1]]}, signature)
            elif kind == "replay":
                old = [p for t, p in history if t < time.monotonic() - 1.0]
                if not old:
                    continue
                payload = old[-1]
            elif kind == "teleport":
                payload = enveloped({**latest, "seq": latest["seq"] + 1, "t": latest["t"] + 0.1,
                                     "pos": [latest["pos"][0] + 20.0, latest["pos"][1]]}, b"")
            elif kind == "future":
                payload = msgpack.packb({**latest, "seq": latest["seq"] + 10**6, "t": latest["t"] + 1e4,
                                         "pos": [latest["pos"][0] + 20.0, latest["pos"][1]]})
            else:
                payload = os.urandom(48)
            publisher.put(payload)
            sent[kind] += 1
            if datagrams.addresses:
                sent[f"{kind}_datagrams"] += datagrams.send(args.victim, False, payload)
    finally:
        session.close()
    print(json.dumps({"sent": dict(sent)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
