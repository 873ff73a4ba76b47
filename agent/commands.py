"""The robot-side commands: `tether agent`, `tether router`, `tether estop`.

Their options are declared in ``agent.cli``; each ``run_NAME(args) -> int`` turns the
parsed options into the library's objects and runs them. InputError (exit status 2) for a
bad option or file.

    tether agent --config ROBOT.toml                       a robot (see docs/robot-config.example.toml)
    tether agent --scenario FILE --id ID [options]          one simulated robot of a scenario

An agent logs JSON lines on stderr (one event per line, naming the robot); SIGTERM or SIGINT
stops the wheels, closes the session and exits 0. The router runs until SIGINT or SIGTERM.
``tether estop [--reset] --swarm NAME`` stops every robot of a swarm at once, or releases
them: robots latch the stop until a reset (docs/design.md, Wire format: e-stop). A fresh
Zenoh session only reaches a subscriber after the two have exchanged declarations, so the
message is sent only once some subscriber matches (up to ``--wait`` seconds), then repeated
for ``--repeat-for`` seconds so robots discovered a little later still get it (stop and
reset are idempotent). Exit 0 when some subscriber matched; 1 (after publishing anyway)
when none did.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from agent.cli import DEFAULT_ROUTER_LISTEN, checked_addresses, transport_config, trust_options, zenoh_options
from agent.errors import InputError

if TYPE_CHECKING:
    from agent.config import AgentConfig

# ------------------------------------------------------------------ tether agent


def agent_config_from_args(args: argparse.Namespace) -> "AgentConfig":
    """The agent's config from the command line: a scenario's robot (``--scenario``,
    ``--id``) or a robot config file (``--config``), with the options given on top."""
    from agent.config import agent_config_from_scenario, load_agent_config, parse_agent_config
    from agent.options import with_dotted_options

    zenoh = zenoh_options(args)
    trust = trust_options(args)
    if trust.get("insecure") and len(trust) > 1:
        raise InputError("--insecure with --key or --roster: choose one")
    if args.scenario is not None:
        if not args.id:
            raise InputError("--scenario needs --id ID")
        from agent.scenario import load_scenario

        scenario = load_scenario(args.scenario)
        config = agent_config_from_scenario(
            scenario, args.id, swarm=args.swarm, t0=args.t0,
            time_scale=args.time_scale if args.time_scale is not None else 1.0,
            drop=args.drop, connect=zenoh.pop("connect", ()), listen=zenoh.pop("listen", ()),
            mode=zenoh.pop("mode", "peer"), multicast_scouting=zenoh.pop("multicast_scouting", None),
            start_position=tuple(args.position) if args.position else None, start_heading=args.heading,
            dead_after_s=args.dead_after, transport_options=zenoh, trust=trust, source=str(args.scenario),
        )
    else:
        if args.id or args.position:
            raise InputError("--id and --position go with --scenario; a robot config names its own id")
        config = load_agent_config(args.config)
        updates: dict[str, Any] = {}
        if args.swarm:
            updates["swarm"] = args.swarm
        if args.t0 is not None:
            updates["t0"] = args.t0
        if args.time_scale is not None:
            updates["time_scale"] = args.time_scale
        if args.dead_after is not None:
            updates["dead_after_s"] = args.dead_after
        if args.drop is not None:
            zenoh["faults"] = {**config.transport.faults.model_dump(), "drop_probability": args.drop}
        if zenoh:
            updates["transport"] = {**config.transport.model_dump(), **zenoh}
        if trust:
            updates["trust"] = trust if trust.get("insecure") else {**config.trust.model_dump(), **trust,
                                                                     "insecure": False}
        if updates:
            config = parse_agent_config({**config.model_dump(), **updates}, str(args.config))
    if args.hal_option:
        options = with_dotted_options(config.hal.options, args.hal_option, "--hal-option")
        from agent.hal.registry import check_hal_options  # the backend's options model names the key

        check_hal_options(config.hal.backend, options, source="--hal-option", backend_key="hal.backend",
                          options_key=())
        config = config.model_copy(update={"hal": config.hal.model_copy(update={"options": options})})
    if args.log_level:
        config = config.model_copy(update={"log_level": args.log_level})
    if args.cpu_latency_us is not None:
        config = parse_agent_config({**config.model_dump(), "cpu_latency_us": args.cpu_latency_us}, "--cpu-latency-us")
    return config


def run_agent(args: argparse.Namespace) -> int:
    """`tether agent`: run one robot until SIGTERM/SIGINT (or ``--ticks``)."""
    from agent.logs import configure_logging, log_event
    from agent.robot import run_robot

    config = agent_config_from_args(args)
    logger = configure_logging(config.id, config.log_level)
    runtimes: list[Any] = []

    def on_signal(signum: int, _frame: Any) -> None:
        log_event(logger, logging.INFO, "signal", signal=signal.Signals(signum).name)
        if not runtimes:
            raise KeyboardInterrupt  # still starting: unwinds, closing what is open
        runtimes[0].request_stop()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        with cpu_latency_request(config, logger):
            run_robot(config, logger, max_ticks=args.ticks, on_runtime=runtimes.append)
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


@contextlib.contextmanager
def cpu_latency_request(config: Any, logger: logging.Logger) -> Iterator[None]:
    """Hold the config's ``cpu_latency_us`` PM QoS request (if any) around the run, logging
    ``cpu_latency`` (held) or, once, ``cpu_latency_unavailable`` (the run goes on without)."""
    from agent.cpu_latency import CpuLatencyRequest
    from agent.logs import log_event

    if config.cpu_latency_us is None:
        yield
        return
    with CpuLatencyRequest(config.cpu_latency_us) as request:
        if request.held:
            log_event(logger, logging.INFO, "cpu_latency", latency_us=request.latency_us)
        else:
            log_event(logger, logging.WARNING, "cpu_latency_unavailable", latency_us=request.latency_us,
                      reason=request.error)
        yield


# ------------------------------------------------------------------ tether router


def run_router(args: argparse.Namespace) -> int:
    """`tether router`: a Zenoh router opened from Python, for fleets spanning several
    hosts (agents connect with ``--connect tcp/<router host>:7447``)."""
    config = transport_config(args, mode="router",
                              listen=(DEFAULT_ROUTER_LISTEN,) if args.zenoh_config is None else ())
    import zenoh

    from agent.logs import configure_logging, log_event  # one JSON line per event, as agents
    from agent.transport import build_zenoh_config

    try:
        zenoh_config = build_zenoh_config(config)
    except ValueError as error:
        raise InputError(str(error)) from None
    logger = configure_logging("router", stream=sys.stdout)
    stop = threading.Event()

    def request_stop(signum: int, frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = zenoh.open(zenoh_config)
        except zenoh.ZError as error:
            log_event(logger, logging.ERROR, "open_failed", message=f"cannot open Zenoh router: {error}")
            print(f"tether router: cannot open Zenoh router: {error}", file=sys.stderr)
            return 1
        with session:
            listening = list(config.listen) or ["(from config file)"]
            from agent.version import tether_version

            log_event(logger, logging.INFO, "listening", zid=str(session.zid()), endpoints=listening,
                      message=f"listening on {', '.join(listening)}", version=tether_version())
            # wait() with a timeout keeps the main thread responsive to signals.
            while not stop.wait(0.5):
                pass
        log_event(logger, logging.INFO, "stopped")
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


# ------------------------------------------------------------------ tether estop


def run_estop(args: argparse.Namespace) -> int:
    """`tether estop`: publish an e-stop (or ``--reset``) to every robot of ``--swarm``."""
    from agent.transport import estop_key

    try:
        key = estop_key(args.swarm)
    except ValueError as error:
        raise InputError(f"--swarm: {error}") from None
    for name in ("wait", "repeat_for"):
        value = getattr(args, name)
        if not (0.0 <= value <= 600.0):
            raise InputError(f"--{name.replace('_', '-')}: {value} is not within 0..600 seconds")
    config = transport_config(args)
    trust = estop_trust(args)
    datagram_peers = checked_addresses("--datagram-peers", args.datagram_peers)

    import secrets

    import zenoh

    from agent.messages import EstopMessage, encode_estop
    from agent.transport import build_zenoh_config

    try:
        zenoh_config = build_zenoh_config(config)
    except ValueError as error:
        raise InputError(str(error)) from None
    what = "reset" if args.reset else "e-stop"
    # Signed: the operator's name (a release names who released it); unsigned: where from.
    sender = trust.identity.id if trust.identity is not None else f"tether estop@{socket.gethostname()}"

    def message() -> bytes:
        # A fresh time and nonce each: one repeat accepted, the others refused as replays.
        return trust.seal(key, encode_estop(EstopMessage(reset=args.reset, sender=sender, t=time.time(),
                                                         nonce=secrets.randbits(63))))

    datagrams_sent = 0
    udp = socket.socket(socket.AF_INET6 if any(":" in h for h, _ in datagram_peers) else socket.AF_INET,
                        socket.SOCK_DGRAM) if datagram_peers else None

    def send_datagrams() -> None:
        # Before the session and with every repeat: a datagram needs no handshake, so a stop
        # gets through loss that holds the session's TCP handshakes back (docs/reliability.md).
        nonlocal datagrams_sent
        from agent.transport.datagrams import encode_frame

        frame = encode_frame(args.swarm, "estop", False, message(), estop=True)
        for address in datagram_peers:
            try:
                udp.sendto(frame, address)
                datagrams_sent += 1
            except OSError:
                pass

    if udp is not None:
        send_datagrams()
    try:
        session = zenoh.open(zenoh_config)
    except zenoh.ZError as error:
        print(f"tether estop: cannot open Zenoh session: {error}"
              + (f" ({datagrams_sent} datagrams sent)" if udp is not None else ""), file=sys.stderr)
        return 1
    def datagrams_note() -> str:
        return f"; {datagrams_sent} datagrams to {len(datagram_peers)} robots" if udp is not None else ""

    published = [0]  # messages put on the e-stop key so far
    try:
        matched, matched_after_s = _publish_estop(session, key, args, message, udp, send_datagrams, published)
    except zenoh.ZError as error:  # the session failed mid-run (e.g. heavy loss): say what went out
        print(f"tether estop: Zenoh session failed after {what} was published {published[0]} times: "
              f"{error}{datagrams_note()}", file=sys.stderr)
        return 1
    finally:
        if udp is not None:
            udp.close()
    sent, also = published[0], datagrams_note()
    if not matched:
        print(f"tether estop: {what} published {sent} times on {key}, but no subscriber "
              f"matched within {args.wait:g} s{also}", file=sys.stderr)
        return 1
    print(f"tether estop: {what} sent on {key} ({sent} times; first subscriber matched after "
          f"{matched_after_s * 1000:.0f} ms{also})")
    return 0


def _publish_estop(session: Any, key: str, args: argparse.Namespace, message: Any, udp: Any,
                   send_datagrams: Any, published: list[int]) -> tuple[bool, float]:
    """`tether estop`'s session part: wait up to ``--wait`` for a subscriber (sending the
    datagrams meanwhile), then publish a fresh ``message()`` every 50 ms for ``--repeat-for``
    seconds, counting each in ``published[0]``. Returns (a subscriber matched, after how
    long [s])."""
    import zenoh

    with session:
        publisher = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            reliability=zenoh.Reliability.RELIABLE,
        )
        started_s = time.monotonic()
        deadline_s = started_s + args.wait
        # matching_status is a MatchingStatus object in zenoh-python 1.x (not a bool).
        next_datagrams_s = started_s + 0.05
        while not publisher.matching_status.matching and time.monotonic() < deadline_s:
            time.sleep(0.01)
            if udp is not None and time.monotonic() >= next_datagrams_s:
                send_datagrams()
                next_datagrams_s += 0.05
        matched = publisher.matching_status.matching
        matched_after_s = time.monotonic() - started_s
        repeat_until_s = time.monotonic() + args.repeat_for
        while True:
            publisher.put(message())
            published[0] += 1
            if udp is not None:
                send_datagrams()
            if time.monotonic() >= repeat_until_s:
                break
            time.sleep(0.05)
        # Give the last reliable message time to leave before the session closes.
        time.sleep(0.05)
    return matched, matched_after_s


def estop_trust(args: argparse.Namespace) -> Any:
    """The operator's key for `tether estop` (``--key``, ``--roster``: the key must be an
    operator's of the roster). A stop needs none (it counts from anyone); a ``--reset``
    without a key is refused here (no robot of a secure fleet would take it), unless
    ``--insecure``."""
    from agent.identity import Trust, TrustConfig, load_trust

    if args.insecure:
        if args.key is not None or args.roster is not None:
            raise InputError("--insecure with --key or --roster: choose one")
        return Trust.insecure()
    if args.key is None and args.roster is None and not args.reset:
        return Trust.insecure()  # an unsigned stop: honoured by every robot
    if args.key is None or args.roster is None:
        raise InputError("--reset needs the operator's --key and the fleet --roster (tether keys new), "
                         "or --insecure for an insecure swarm")
    return load_trust(TrustConfig(key=args.key, roster=args.roster), None, source="--key/--roster", role="operator")


# ------------------------------------------------------------------ tether keys


def run_keys(args: argparse.Namespace) -> int:
    """`tether keys new DIR ...` (keys and roster) or `tether keys acl ROSTER --out FILE`."""
    from agent.identity import load_roster, make_fleet

    if args.action == "acl":
        from agent.acl import acl_for_roster, write_acl

        roster = load_roster(args.roster)
        try:
            section = acl_for_roster(roster, args.monitors, args.routers)
        except ValueError as error:
            raise InputError(f"--monitors/--routers: {error}") from None
        write_acl(args.out, section)
        print(f"tether keys: access control for {len(roster.robots)} robots, {len(roster.operators)} operators "
              f"written to {args.out}")
        return 0
    robots = list(args.robots)
    if args.scenario is not None:
        from agent.scenario import load_scenario

        robots += [r for r in load_scenario(args.scenario).ids() if r not in robots]
    if not robots and not args.operators:
        raise InputError("--robots or --scenario: name at least one robot")
    try:
        fleet = make_fleet(args.directory, robots, list(args.operators), keep=not args.force)
    except ValueError as error:
        raise InputError(str(error)) from None
    print(f"tether keys: {len(fleet.keys)} keys and the roster in {fleet.directory} "
          f"(roster {fleet.roster}; give each node its own NAME.key and the roster)")
    return 0
