"""`tether` command line: every subcommand and its options, declared here in one place.

    tether sim SCENARIO        centralised simulation of a scenario
    tether launch SCENARIO     one agent process per robot, plus a monitor, on this machine
    tether agent ...           one robot's agent (a robot config, or a robot of a scenario)
    tether router              a Zenoh router
    tether monitor --swarm S   live swarm view, metrics and MCAP recording
    tether estop --swarm S     emergency-stop every robot of a swarm (or --reset)
    tether plot FILE.mcap      figures from a recording
    tether drives ...          simulated ODrive nodes on a python-can bus
    tether bench controllers   benchmark suites

The Zenoh options (``--mode``, ``--connect``, ``--listen``, ``--multicast-scouting``,
``--zenoh-config``, ``--lease``) are declared by one helper, :func:`add_zenoh_arguments`,
and read by one, :func:`transport_config`. Each subcommand runs a function
``run_NAME(args) -> int`` of ``agent.commands`` (agent, router, estop: what a robot needs)
or ``sim.commands`` (sim, launch, plot, drives, bench), or ``sim.monitor.run``. Only the
chosen command's module is imported (after parsing), which keeps `tether --help` fast and
lets a missing optional dependency fail only where it is needed, with a clear message. The
simulator's commands are named here as strings only: agent/ imports nothing from sim/, so
`tether agent` runs on a robot without the simulator's dependencies.
Exit status, the same for every command: 0 success (`sim`, `launch`, `monitor`: the swarm
met with no broken link); 1 the job ran and failed its goal (the swarm did not meet, a link
broke; the result JSON is still written); 2 bad input (one line naming the file, key or
flag); 3 the run itself failed (an agent died unexpectedly, a timeout, a process that did
not start, a dependency not installed: one line naming what to install); 130 interrupted.

A scenario argument is a file, or the name of a scenario shipped with the package
(`tether sim paper9`: ``agent/scenarios/paper9.toml`` of the installed package).
"""
from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, NoReturn, Sequence

from agent.errors import InputError, RunFailed

if TYPE_CHECKING:
    from agent.transport import TransportConfig

EXIT_OK = 0
EXIT_GOAL_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_RUN_FAILED = 3
EXIT_INTERRUPTED = 130
#: top-level module of an optional dependency -> the extra that installs it
EXTRA_OF_MODULE = {"scipy": "sim", "matplotlib": "sim", "rich": "sim", "mcap": "sim", "foxglove": "sim",
                   "psutil": "bench", "zstandard": "sim", "lz4": "sim"}


LOG_LEVELS = ("debug", "info", "warning", "error")
#: where `tether router` listens without --listen or a Zenoh config file
DEFAULT_ROUTER_LISTEN = "tcp/[::]:7447"
#: TransportConfig field -> the flag that sets it (error messages name the flag)
ZENOH_FLAGS = {
    "mode": "--mode",
    "connect": "--connect",
    "listen": "--listen",
    "multicast_scouting": "--multicast-scouting",
    "config_file": "--zenoh-config",
    "lease_s": "--lease",
    "access_control": "--access-control",
    "datagrams": "--datagram-listen/--datagram-peers",
}


# ------------------------------------------------------------------ Zenoh options


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, modes: Sequence[str] = ("peer", "client"),
                        mode_help: str = "Zenoh mode (default peer); client: through the router(s) of --connect",
                        config_flags: Sequence[str] = ("--zenoh-config",),
                        scouting_help: str = "find peers and routers by UDP multicast (default: on)",
                        listen_help: str = "endpoint(s) to listen on (repeatable)") -> None:
    """The Zenoh options of a command, the same for every command.

    ``--connect``/``--listen`` take one or more endpoints and may be repeated:
    ``--connect A B`` and ``--connect A --connect B`` both mean A and B. Every option
    defaults to None (or empty): :func:`transport_config` fills in the command's defaults.
    ``modes`` empty: no ``--mode`` (the router is always a router)."""
    group = parser.add_argument_group("Zenoh network")
    if modes:
        group.add_argument("--mode", choices=list(modes), default=None, help=mode_help)
    group.add_argument("--connect", action="extend", nargs="+", default=[], metavar="ENDPOINT",
                       help="endpoint(s) to connect to, e.g. tcp/10.0.0.1:7447 (repeatable)")
    group.add_argument("--listen", action="extend", nargs="+", default=[], metavar="ENDPOINT",
                       help=listen_help)
    group.add_argument("--multicast-scouting", action=argparse.BooleanOptionalAction, default=None,
                       help=scouting_help)
    group.add_argument(*config_flags, dest="zenoh_config", type=Path, default=None, metavar="FILE.json5",
                       help="Zenoh configuration file to start from (the options above override it)")
    group.add_argument("--lease", type=float, default=None, metavar="SECONDS",
                       help="link lease: a silent node is dropped after this (Zenoh's default 10 s)")
    group.add_argument("--access-control", type=Path, default=None, metavar="ACL.json5",
                       help="the fleet's Zenoh access control (tether keys acl), enforced by this node")


def zenoh_options(args: argparse.Namespace) -> dict[str, Any]:
    """The ``TransportConfig`` fields set on the command line (only those given)."""
    given: dict[str, Any] = {}
    if getattr(args, "mode", None) is not None:
        given["mode"] = args.mode
    if args.connect:
        given["connect"] = tuple(args.connect)
    if args.listen:
        given["listen"] = tuple(args.listen)
    if args.multicast_scouting is not None:
        given["multicast_scouting"] = args.multicast_scouting
    if args.zenoh_config is not None:
        given["config_file"] = args.zenoh_config
    if args.lease is not None:
        given["lease_s"] = args.lease
    if getattr(args, "access_control", None) is not None:
        given["access_control"] = args.access_control
    if hasattr(args, "datagram_listen") and args.datagram_peers and not args.datagram_listen:
        raise InputError("--datagram-peers needs --datagram-listen HOST:PORT")
    if getattr(args, "datagram_listen", None):
        checked_addresses("--datagram-listen", [args.datagram_listen])
        checked_addresses("--datagram-peers", args.datagram_peers)
        given["datagrams"] = {"listen": args.datagram_listen, "peers": tuple(args.datagram_peers)}
    return given


def checked_addresses(flag: str, addresses: Sequence[str]) -> list[tuple[str, int]]:
    """``addresses`` (``HOST:PORT``) as (host, port) pairs; InputError naming ``flag`` and the
    allowed form for a bad one."""
    from agent.transport.datagrams import parse_address

    try:
        return [parse_address(address) for address in addresses]
    except ValueError as error:
        raise InputError(f"{flag}: {error}") from None


def transport_config(args: argparse.Namespace, **defaults: Any) -> "TransportConfig":
    """The command's ``TransportConfig``: ``defaults`` (fields), overridden by the Zenoh
    options given. InputError naming the flag for a bad value."""
    from pydantic import ValidationError

    from agent.errors import describe_validation_error
    from agent.transport import TransportConfig

    try:
        return TransportConfig.model_validate({**defaults, **zenoh_options(args)})
    except ValidationError as error:
        raise InputError(describe_validation_error(None, error, ZENOH_FLAGS)) from None


# ------------------------------------------------------------------ subcommands


def packaged_scenarios() -> dict[str, Path]:
    """The scenarios shipped with the package (``agent/scenarios/*.toml``), name -> file."""
    from importlib import resources

    folder = resources.files("agent") / "scenarios"
    if not folder.is_dir():
        return {}
    return {Path(entry.name).stem: Path(str(entry)) for entry in folder.iterdir() if entry.name.endswith(".toml")}


def scenario_path(text: str) -> Path:
    """A scenario argument: an existing file, else the name of a packaged scenario
    (``paper9`` or ``paper9.toml``), else the path as given (loading it then reports the
    missing file, exit status 2)."""
    path = Path(text)
    if path.exists() or path.parent != Path("."):
        return path
    packaged = packaged_scenarios().get(path.stem if path.suffix == ".toml" else path.name)
    if packaged is not None:
        return packaged
    if path.suffix != ".toml":
        names = ", ".join(sorted(packaged_scenarios())) or "none"
        raise argparse.ArgumentTypeError(f"{text!r} is neither a file nor a packaged scenario (packaged: {names})")
    return path


def _scenario_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", type=scenario_path,
                        help="scenario TOML file, or the name of a packaged scenario, e.g. paper9 "
                             "(docs/design.md, Scenario schema)")


def foxglove_port(text: str) -> int:
    """``--foxglove PORT``: a TCP port, 0 (any free port) to 65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a TCP port number, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535, got {port}")
    return port


def _foxglove_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--foxglove", type=foxglove_port, metavar="PORT",
                        help="serve the live scene, events and raw channels over the Foxglove WebSocket "
                             "protocol on ws://127.0.0.1:PORT (0: any free port; needs tether[sim])")


def _sim(parser: argparse.ArgumentParser) -> None:
    _scenario_argument(parser)
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the result metrics as JSON")
    parser.add_argument("--plot", type=Path, metavar="DIR", help="write trajectory and velocity figures (PNG)")
    parser.add_argument("--mcap", type=Path, metavar="FILE",
                        help="record the run to MCAP: the channels and messages tether launch records")
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no summary")


def _launch(parser: argparse.ArgumentParser) -> None:
    _scenario_argument(parser)
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the result metrics as JSON")
    parser.add_argument("--mcap", type=Path, metavar="FILE", help="record every message to MCAP")
    parser.add_argument("--drop", type=float, metavar="P", help="each agent drops each received state with probability P")
    parser.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                        help="robot time runs X times faster than the wall clock (default 1)")
    parser.add_argument("--swarm", help="swarm name (default: the scenario's name plus a unique suffix)")
    parser.add_argument("--plot", type=Path, metavar="DIR",
                        help="write trajectory and velocity figures (needs --mcap or records one)")
    parser.add_argument("--multicast", action="store_true", help="find peers by multicast scouting instead of explicit ports")
    parser.add_argument("--router", action="store_true",
                        help="start one tether router on loopback; every agent and the monitor its Zenoh client (one "
                             "session each instead of a full mesh; datagram states still go agent to agent)")
    parser.add_argument("--startup", type=float, metavar="S", help="wall seconds from launch to tick 0 (default: from the robot count)")
    parser.add_argument("--timeout", type=float, metavar="S",
                        help="give up after S wall seconds (default: duration / time scale + startup + 30)")
    parser.add_argument("--log-dir", type=Path, metavar="DIR", help="keep each process's JSON log in DIR")
    parser.add_argument("--cpu-latency-us", type=int, metavar="US",
                        help="every agent holds a CPU wake-up latency request of US microseconds (Linux PM QoS; "
                             "0: idle CPUs poll instead of halting; default: none)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    parser.add_argument("--no-drives", action="store_true",
                        help="do not start simulated drives for can-odrive robots (real or external drives)")
    parser.add_argument("--insecure", action="store_true",
                        help="no keys for the run: nothing signed, nothing verified (default: a roster and keys "
                             "made for the run, in its work directory)")
    _foxglove_argument(parser)


def _agent(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", type=Path, metavar="ROBOT.toml", help="robot config file")
    source.add_argument("--scenario", type=scenario_path, metavar="FILE",
                        help="scenario file or packaged scenario name (simulation)")
    parser.add_argument("--id", help="robot id in the scenario (with --scenario)")
    parser.add_argument("--swarm", help="swarm name (default: the scenario's or config's)")
    parser.add_argument("--t0", type=float, metavar="EPOCH_S",
                        help="wall time of tick 0, epoch seconds (default 0: ticks aligned to the epoch)")
    parser.add_argument("--time-scale", type=float, default=None, metavar="X",
                        help="simulated time runs X times faster than the wall clock")
    parser.add_argument("--drop", type=float, default=None, metavar="P",
                        help="drop each received state with probability P (fault layer)")
    parser.add_argument("--position", type=float, nargs=2, metavar=("X", "Y"),
                        help="start position [m] instead of the scenario's (a simulated robot resumed)")
    parser.add_argument("--heading", type=float, metavar="RAD", help="start heading [rad]")
    parser.add_argument("--hal-option", action="append", default=[], metavar="KEY=VALUE",
                        help="set a HAL backend option, dotted keys for tables, e.g. "
                             "bus_options.port=43200 (repeatable)")
    parser.add_argument("--dead-after", type=float, metavar="S", help="declare a silent, gone neighbour dead after S s")
    parser.add_argument("--ticks", type=int, metavar="N", help="stop after N ticks (tests, benchmarks)")
    parser.add_argument("--log-level", choices=LOG_LEVELS, help="log level")
    parser.add_argument("--cpu-latency-us", type=int, metavar="US",
                        help="hold a CPU wake-up latency request of US microseconds while running (Linux PM QoS, "
                             "/dev/cpu_dma_latency; 0: idle CPUs poll; default: the config's, or none)")
    add_trust_arguments(parser, key_help="this robot's signing key (default: the config's [trust] key)")
    add_zenoh_arguments(
        parser, mode_help="Zenoh mode (default: the config's, or peer); client: through the router(s) of --connect",
        scouting_help="find peers by UDP multicast (default: the config's; for --scenario, on unless "
                      "--connect or --listen is given)")
    group = parser.add_argument_group("datagram states (docs/design.md, Wire format)")
    group.add_argument("--datagram-listen", metavar="HOST:PORT",
                       help="receive states and beacons as UDP datagrams here instead of over Zenoh "
                            "(default: the config's [transport.datagrams], else Zenoh)")
    group.add_argument("--datagram-peers", nargs="+", default=[], metavar="HOST:PORT",
                       help="every other node's datagram address (robots and monitor), with --datagram-listen")


def add_trust_arguments(parser: argparse.ArgumentParser, *, key_help: str, signs: bool = True) -> None:
    """The identity options (docs/design.md, Trust): the node's key, the fleet roster, or
    ``--insecure`` (sign nothing, believe everything: experiments only)."""
    group = parser.add_argument_group("identity (tether keys)")
    if signs:
        group.add_argument("--key", type=Path, metavar="FILE.key", help=key_help)
    group.add_argument("--roster", type=Path, metavar="ROSTER.toml", help="the fleet roster (public keys)")
    group.add_argument("--insecure", action="store_true",
                       help="sign nothing and believe every message: anyone on the network can speak for any robot")


def trust_options(args: argparse.Namespace) -> dict[str, Any]:
    """The ``[trust]`` fields given on the command line (only those given)."""
    given: dict[str, Any] = {}
    for name in ("key", "roster"):
        if getattr(args, name, None) is not None:
            given[name] = getattr(args, name)
    if getattr(args, "insecure", False):
        given["insecure"] = True
    return given


def _keys(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    new = actions.add_parser("new", help="keys for robots and operators, and the fleet roster",
                             description="Write DIR/NAME.key (0600) per robot and operator and DIR/roster.toml. "
                                         "Existing key files are kept (rerun to add robots).")
    new.add_argument("directory", type=Path, metavar="DIR")
    new.add_argument("--robots", nargs="+", default=[], metavar="ID", help="robot ids")
    new.add_argument("--scenario", type=scenario_path, metavar="FILE", help="the robots of a scenario")
    new.add_argument("--operators", nargs="+", default=["operator"], metavar="NAME",
                     help="operators who may release an e-stop (default: operator)")
    new.add_argument("--force", action="store_true", help="make every key anew")
    acl = actions.add_parser("acl", help="Zenoh access control (by certificate common name) from a roster",
                             description="Write the access_control section every node's Zenoh config loads "
                                         "([transport] access_control): robot X may put only tether/*/robot/X/**, "
                                         "operators the e-stop, monitors only read; names = certificate CNs.")
    acl.add_argument("roster", type=Path, metavar="ROSTER.toml")
    acl.add_argument("--out", type=Path, required=True, metavar="FILE.json5")
    acl.add_argument("--routers", nargs="*", default=["router"], metavar="CN", help="routers (relay anything)")
    acl.add_argument("--monitors", nargs="*", default=["monitor"], metavar="CN", help="monitors (read only)")


def _router(parser: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(parser, modes=(), config_flags=("--config", "--zenoh-config"),
                        scouting_help="answer and send UDP multicast scouting (default: on)",
                        listen_help=f"endpoint(s) to listen on, repeatable (default {DEFAULT_ROUTER_LISTEN}, "
                                    "none with a Zenoh config file)")


def _monitor(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--swarm", required=True, help="swarm name")
    parser.add_argument("--scenario", type=scenario_path, metavar="FILE",
                        help="scenario file or packaged scenario name (needed for metrics)")
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the result metrics as JSON on exit")
    parser.add_argument("--mcap", type=Path, metavar="FILE", help="record every message to MCAP")
    parser.add_argument("--until-converged", action="store_true", help="exit once the swarm has converged")
    parser.add_argument("--duration", type=float, metavar="S", help="exit after S seconds of robot time")
    parser.add_argument("--t0", type=float, metavar="EPOCH_S", help="tick-0 time of the agents (metric times from it)")
    parser.add_argument("--dead-after", type=float, default=2.0, metavar="S",
                        help="report a robot dead when it was silent S s (default 2)")
    add_trust_arguments(parser, key_help="", signs=False)
    parser.add_argument("--quiet", action="store_true", help="no live view (JSON events only)")
    _foxglove_argument(parser)
    add_zenoh_arguments(
        parser, mode_help="Zenoh mode (default peer); client: of a router given by --connect (reconnects when it restarts)",
        scouting_help="find peers by UDP multicast (default: on unless --connect or --listen is given)")


def _estop(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--reset", action="store_true", help="release the e-stop latch instead")
    parser.add_argument("--swarm", required=True, help="swarm name (the scenario's name)")
    parser.add_argument("--wait", type=float, default=3.0, metavar="SECONDS",
                        help="longest wait for a matching subscriber (default 3)")
    parser.add_argument("--repeat-for", type=float, default=0.5, metavar="SECONDS",
                        help="keep repeating the message this long (default 0.5)")
    parser.add_argument("--datagram-peers", nargs="+", default=[], metavar="HOST:PORT",
                        help="also send it as UDP datagrams to these robots' datagram addresses, first and "
                             "with every repeat (no session to open: reaches robots through heavy loss)")
    add_trust_arguments(parser, key_help="the operator's signing key: a --reset counts only signed by an "
                                         "operator of the roster (a stop counts from anyone)")
    add_zenoh_arguments(parser)


def _plot(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording of `tether monitor --mcap`")
    parser.add_argument("--out", type=Path, default=Path("."), metavar="DIR", help="directory for the PNG files")
    parser.add_argument("--scenario", type=scenario_path, metavar="FILE",
                        help="scenario file or packaged name (obstacles, comm range) for the figures")


def _drives(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", required=True,
                        help="python-can interface: virtual, udp_multicast, socketcan, ...")
    parser.add_argument("--channel", required=True,
                        help="channel, e.g. can0, or a multicast group like 239.74.163.2")
    parser.add_argument("--nodes", default="0,1", help="comma-separated node ids (0..63)")
    parser.add_argument("--heartbeat-ms", type=float, default=100.0, help="heartbeat period [ms] (default 100)")
    parser.add_argument("--encoder-ms", type=float, default=10.0, help="encoder estimates period [ms] (default 10)")
    parser.add_argument("--bitrate", type=int, default=None, help="bit rate [bit/s]")
    parser.add_argument("--bus-option", action="append", default=[], metavar="KEY=VALUE",
                        help="extra can.Bus option, e.g. port=43113 (repeatable)")


def _bench(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("suite", choices=["controllers"], help="benchmark suite")
    parser.add_argument("--scenes", type=int, default=64, help="number of scenes (default 64, at least 6 fixed ones)")
    parser.add_argument("--traps", type=int, default=20, metavar="N",
                        help="trap scenes per family (obstacle on a link, ring round an obstacle, behind a "
                             "wall, dense packs of bodies; default 20, 0: none)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random scenes")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--laws", default=None, help="comma-separated laws (default: all)")
    parser.add_argument("--only", default=None, metavar="NAMES",
                        help="comma-separated scene names (e.g. random01,pack03): run only those of the suite; "
                             "prints only, as --no-write")
    parser.add_argument("--guard", choices=["off", "on", "both"], default="both",
                        help="guard settings to run (default both); other than both: prints only, as --no-write")
    parser.add_argument("--out", type=Path, default=None,
                        help="markdown file to update (default: docs/benchmarks.md in a source checkout, "
                             "else ./benchmarks.md)")
    parser.add_argument("--figure", type=Path, default=None,
                        help="figure to write (default: docs/figures/bench-controllers.png in a source "
                             "checkout, else ./figures/bench-controllers.png)")
    parser.add_argument("--json", type=Path, default=None, help="also write every run's result here")
    parser.add_argument("--no-write", action="store_true", help="print only; do not touch --out or --figure")


#: name -> (command function as "module:function", one-line help, options)
SUBCOMMANDS: dict[str, tuple[str, str, Callable[[argparse.ArgumentParser], None]]] = {
    "sim": ("sim.commands:run_sim", "centralised simulation of a scenario", _sim),
    "launch": ("sim.commands:run_launch", "one agent process per robot, plus monitor, on this machine", _launch),
    "agent": ("agent.commands:run_agent", "run one robot's agent", _agent),
    "router": ("agent.commands:run_router", "run a Zenoh router", _router),
    "monitor": ("sim.monitor:run", "live swarm view, metrics and MCAP recording", _monitor),
    "estop": ("agent.commands:run_estop", "emergency-stop every robot of a swarm (or --reset)", _estop),
    "keys": ("agent.commands:run_keys", "signing keys, fleet roster and Zenoh ACL (docs/design.md, Trust)", _keys),
    "plot": ("sim.commands:run_plot", "draw trajectory and velocity figures from an MCAP recording", _plot),
    "drives": ("sim.commands:run_drives", "simulated ODrive nodes on a python-can bus", _drives),
    "bench": ("sim.commands:run_bench", "benchmark suites (controllers)", _bench),
}


class _VersionAction(argparse.Action):
    """``--version``: print :func:`agent.version.version_line` and exit 0."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest=dest, default=argparse.SUPPRESS, nargs=0, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_args: Any) -> None:
        from agent.version import version_line

        print(version_line())
        parser.exit(EXIT_OK)


class OneLineArgumentParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit 2), naming the command and
    pointing at its ``--help``, instead of argparse's usage block and error line. Subcommand
    parsers are made of the same class."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The whole command line (imports nothing beyond argparse)."""
    parser = OneLineArgumentParser(prog="tether", description="tether: connectivity-preserving rendezvous for robot swarms")
    parser.add_argument("--version", action=_VersionAction,
                        help="print tether's version (and zenoh's, Python's, the platform) and exit")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (_target, help_text, add_options) in SUBCOMMANDS.items():
        add_options(subparsers.add_parser(name, help=help_text, description=help_text))
    return parser


def missing_extra(error: ImportError) -> str | None:
    """The one line for a command whose optional dependency is not installed (None: the
    missing module is not an optional dependency, a real bug)."""
    name = (getattr(error, "name", None) or "").partition(".")[0]
    extra = EXTRA_OF_MODULE.get(name)
    if extra is None:
        return None
    return f"needs {name}, which is not installed: pip install 'tether[{extra}]'"


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    target = SUBCOMMANDS[args.command][0]
    module_name, _, function_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
        return int(getattr(module, function_name)(args) or 0)
    except InputError as error:
        print(f"tether {args.command}: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunFailed as error:
        print(f"tether {args.command}: {error}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except KeyboardInterrupt:
        print(f"tether {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except ImportError as error:
        line = missing_extra(error)
        if line is None:
            return _crashed(args.command, error)
        print(f"tether {args.command}: {line}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except Exception as error:  # a bug: the traceback, then one line; never status 1 (the goal's)
        return _crashed(args.command, error)


def _crashed(command: str, error: BaseException) -> int:
    import traceback

    traceback.print_exception(error, file=sys.stderr)
    print(f"tether {command}: failed: {type(error).__name__}: {error}", file=sys.stderr)
    return EXIT_RUN_FAILED


if __name__ == "__main__":
    raise SystemExit(main())
