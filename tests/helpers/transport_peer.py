"""A Transport in its own process, driven by JSON lines on stdin, answering on stdout.

Used by tests/test_transport.py so that every Zenoh session lives in a separate, real
process (a session must never be opened before a fork). Times are ``time.monotonic()``
seconds, which is one system-wide clock on Linux, so a test can compare them across
processes.

    python tests/helpers/transport_peer.py --swarm S --id r1 --listen tcp/127.0.0.1:7447
    python tests/helpers/transport_peer.py --swarm S --observe --connect tcp/127.0.0.1:7447

Prints ``{"ready": true}`` once open, then one JSON answer per command line, e.g.
``{"cmd": "publish", "count": 10, "interval_s": 0.01}`` or ``{"cmd": "states"}``. With
``--observe`` the transport is an observer; ``{"cmd": "observations"}`` lists what it heard.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from agent.messages import StateMessage, TruthMessage
from agent.transport import FaultConfig, Observation, Transport, TransportConfig, state_key
from agent.transport.datagrams import DatagramConfig


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--swarm", required=True)
    parser.add_argument("--id", default=None, help="robot id; omit for an observer")
    parser.add_argument("--mode", default="peer", choices=["peer", "client", "router"])
    parser.add_argument("--listen", action="append", default=[])
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--multicast", action="store_true", help="multicast scouting on")
    parser.add_argument("--drop", type=float, default=0.0)
    parser.add_argument("--delay", type=float, default=0.0)
    parser.add_argument("--deaf-to", action="append", default=[])
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--lease", type=float, default=None, help="link lease, seconds")
    parser.add_argument("--observe", action="store_true", help="observer mode (no --id)")
    parser.add_argument("--datagram-listen", default=None, help="HOST:PORT: states as datagrams")
    parser.add_argument("--datagram-peer", action="append", default=[], help="HOST:PORT (repeatable)")
    parser.add_argument("--key", default=None, help="key file: sign and verify (with --roster)")
    parser.add_argument("--roster", default=None, help="roster file (secure: every state verified)")
    return parser.parse_args()


def say(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def peers_json(transport: Transport) -> dict:
    return {
        robot_id: {"alive": p.alive, "appeared_s": p.appeared_s, "vanished_s": p.vanished_s}
        for robot_id, p in transport.peer_liveness().items()
    }


def wait_until(predicate, timeout_s: float, poll_s: float = 0.002) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


def observations_json(observed: list[Observation]) -> list[dict]:
    return [{"topic": o.topic, "key": o.key, "size": len(o.payload), "put": o.put} for o in list(observed)]


EPOCH = int(time.time() * 1e6)
"""This process's session (agent.messages.StateMessage.epoch): a restarted peer has a larger one."""


def handle(transport: Transport, request: dict, next_seq: list[int], observed: list[Observation]) -> dict:
    cmd = request["cmd"]
    if cmd == "publish":
        count = int(request.get("count", 1))
        interval_s = float(request.get("interval_s", 0.0))
        for k in range(count):
            seq = next_seq[0]
            next_seq[0] += 1
            transport.publish_state(
                StateMessage(
                    id=transport.robot_id, epoch=EPOCH, seq=seq, tick=int(request.get("tick", seq)),
                    t=time.monotonic(), pos=tuple(request.get("pos", (0.0, 0.0))),  # standing: any rate is physical
                    heading=0.0, vel=(0.0, 0.0), links=tuple(request.get("links", ())),
                    mode=request.get("mode", "run"),
                ),
                beacon=bool(request.get("beacon_every")) and seq % int(request["beacon_every"]) == 0,
            )
            if interval_s and k + 1 < count:
                time.sleep(interval_s)
        return {"published": count, "last_seq": next_seq[0] - 1}
    if cmd == "publish_truth":
        transport.publish_truth(TruthMessage(id=transport.robot_id, t=time.monotonic(), pos=(0.0, 0.0), heading=0.0,
                                             tick=int(request.get("tick", 0))))
        return {"published_truth": True}
    if cmd == "publish_estop":
        transport.publish_estop(reset=bool(request.get("reset", False)), sender="transport_peer")
        return {"published_estop": True}
    if cmd == "observations":
        # Wait until every [topic, key, put] in "wait_for" was observed and every topic of
        # "min_counts" was heard at least that often (states and the e-stop travel on
        # different paths, so one arriving says nothing of the other), then list them all.
        wanted = [tuple(item) for item in request.get("wait_for", [])]
        min_counts = dict(request.get("min_counts", {}))

        def heard_all() -> bool:
            seen = list(observed)
            heard = {(o.topic, o.key, o.put) for o in seen}
            counts = {topic: sum(o.topic == topic for o in seen) for topic in min_counts}
            return all(item in heard for item in wanted) and all(counts[t] >= n for t, n in min_counts.items())

        ok = wait_until(heard_all, float(request.get("timeout_s", 10)))
        return {"ok": ok, "observations": observations_json(observed)}
    if cmd == "follow":
        transport.follow(request["ids"])  # a list, or None for every robot
        return {"followed": None if transport.followed is None else sorted(transport.followed)}
    if cmd == "send_to":
        transport.send_states_to(request["ids"])  # a list, or None for every node
        return {"sending_to": None if transport.sending_to is None else sorted(transport.sending_to)}
    if cmd == "publish_raw":
        # Bytes straight onto some robot's state key, bypassing the encoder.
        transport.session.put(state_key(transport.swarm, request["key_id"]), bytes.fromhex(request["hex"]))
        return {"published_raw": True}
    if cmd == "states":
        return {
            "states": {
                robot_id: {"seq": m.seq, "tick": m.tick, "t": m.t, "pos": list(m.pos), "received_s": r}
                for robot_id, (m, r) in transport.latest_states().items()
            }
        }
    if cmd == "collect":
        # Poll the table for duration_s, recording receive - send time of each new state.
        sender = request["id"]
        latencies_s: list[float] = []
        last_seq = -1
        deadline = time.monotonic() + float(request["duration_s"])
        while time.monotonic() < deadline:
            entry = transport.latest_states().get(sender)
            if entry is not None and entry[0].seq != last_seq:
                last_seq = entry[0].seq
                latencies_s.append(entry[1] - entry[0].t)
            time.sleep(0.0005)
        return {"latencies_s": latencies_s, "last_seq": last_seq}
    if cmd == "stats":
        stats = transport.statistics()
        return {
            "received": stats.states_received, "accepted": stats.states_accepted,
            "rejections": dict(stats.rejections), "injected": dict(stats.injected_drops),
            "callback_errors": stats.callback_errors, "duplicates": stats.duplicates,
            "datagrams": dict(stats.datagrams),
        }
    if cmd == "alive":
        return {"alive": sorted(transport.alive_peers()), "peers": peers_json(transport)}
    if cmd == "wait_alive":
        ids = set(request["ids"])
        ok = wait_until(lambda: ids <= transport.alive_peers(), float(request.get("timeout_s", 10)))
        return {"ok": ok, "alive": sorted(transport.alive_peers()), "peers": peers_json(transport)}
    if cmd == "wait_gone":
        gone = request["id"]
        ok = wait_until(lambda: gone not in transport.alive_peers(), float(request.get("timeout_s", 10)))
        return {"ok": ok, "peers": peers_json(transport)}
    if cmd == "wait_state":
        sender, seq = request["id"], int(request["seq"])
        exact = bool(request.get("exact", False))  # a restarted sender counts from 0 again

        def arrived() -> bool:
            latest = transport.latest_states().get(sender)
            return latest is not None and (latest[0].seq == seq if exact else latest[0].seq >= seq)

        ok = wait_until(arrived, float(request.get("timeout_s", 10)))
        latest = transport.latest_states().get(sender)
        stats = transport.statistics()
        return {"ok": ok, "latest_seq": None if latest is None else latest[0].seq,
                "received": stats.states_received, "rejections": dict(stats.rejections)}
    if cmd == "estop":
        status = transport.estop_status()
        return {"latched": status.latched, "changed_s": status.changed_s, "sender": status.sender,
                "messages": status.messages}
    if cmd == "wait_estop":
        want = bool(request["latched"])
        ok = wait_until(lambda: transport.estop_latched() == want, float(request.get("timeout_s", 10)))
        status = transport.estop_status()
        return {"ok": ok, "latched": status.latched, "changed_s": status.changed_s}
    raise ValueError(f"unknown command {cmd!r}")


def main() -> int:
    args = parse_args()
    config = TransportConfig(
        mode=args.mode,
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        multicast_scouting=args.multicast,
        lease_s=args.lease,
        faults=FaultConfig(drop_probability=args.drop, added_delay_s=args.delay,
                           deaf_to=frozenset(args.deaf_to), seed=args.seed),
        datagrams=None if args.datagram_listen is None else DatagramConfig(listen=args.datagram_listen,
                                                                           peers=tuple(args.datagram_peer)),
    )
    observed: list[Observation] = []  # list.append is atomic: safe from Zenoh's threads
    observe = observed.append if args.observe else None
    trust = None
    if args.roster is not None:
        from agent.identity import Trust, load_key, load_roster

        trust = Trust(None if args.key is None else load_key(args.key), load_roster(args.roster))
    with Transport(config, swarm=args.swarm, robot_id=args.id, observe=observe, trust=trust) as transport:
        say({"ready": True, "zid": str(transport.session.zid())})
        next_seq = [0]
        for line in sys.stdin:
            if not line.strip():
                continue
            request = json.loads(line)
            if request["cmd"] == "quit":
                say({"bye": True})
                break
            try:
                say(handle(transport, request, next_seq, observed))
            except Exception as error:  # report, keep serving
                say({"error": f"{type(error).__name__}: {error}"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
