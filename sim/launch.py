"""`tether launch SCENARIO`: one agent process per robot plus a monitor, on this machine.

    tether launch SCENARIO [--json OUT] [--mcap FILE] [--drop P] [--time-scale X] [--swarm NAME] [--plot DIR]
        [--cpu-latency-us US] [--router | --multicast]

:func:`launch` does it (the command, ``sim.commands.run_launch``, reads the options and
prints the summary).

Every agent is a real ``tether agent --scenario FILE --id ID`` process; they meet over Zenoh
on loopback. By default each process listens on its own 127.0.0.1 TCP port and connects to
all the others, with multicast scouting off, so concurrent launches on one host never hear each
other, and the agents send their states to each other as UDP datagrams on the same port
numbers (``--multicast`` uses scouting instead, and states over Zenoh). With ``--router`` the
launcher also starts one ``tether router`` on loopback and every agent and the monitor are its
Zenoh clients (one session each instead of N, as a router per host or the Compose deployment
runs; the datagram states still go straight between the agents). All agents share one ``t0`` (a few seconds
ahead, so discovery completes before tick 0) and one time scale.

The launcher waits until the monitor reports rendezvous (or the scenario's duration in robot
time), then stops every process it started: SIGTERM, then SIGKILL after a grace period;
Ctrl-C and SIGTERM to the launcher do the same.

Mixed backends: a robot whose scenario entry says ``hal = "can-odrive"`` runs its agent on
that backend with the entry's ``hal_options`` (python-can interface, channel, node ids, ...),
and the launcher starts simulated drives for it (``tether drives``, sim/drives.py) before the
agents, unless ``--no-drives`` (real drives, or drives started elsewhere). On
``udp_multicast`` without an explicit ``bus_options.port`` the launcher picks a free port
for that robot's bus, so concurrent launches never hear each other's frames. Hardware
backends run in real time: ``--time-scale`` must then be 1.
"""
from __future__ import annotations

import json
import math
import os
import signal
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agent.cpu_latency import MAX_CPU_LATENCY_US
from agent.errors import RunFailed
from agent.errors import InputError
from agent.transport.zenoh_config import swarm_endpoints
from sim.processes import (
    Child,
    ProcessGroup,
    free_dual_ports,
    free_udp_port,
    last_event,
    read_events,
    start_router,
    tether_command,
    wait_for_banner,
)

def on_hardware(robot: Any) -> bool:
    """The robot's backend drives motors on a bus (trait ``hardware``: real time, no truth
    topic, drives the launcher simulates)."""
    from agent.hal.registry import resolve_backend

    return robot.hal is not None and resolve_backend(robot.hal).hardware


@dataclass
class DrivesPlan:
    """Simulated drives for one can-odrive robot: the `tether drives` arguments and the
    agent's extra ``--hal-option`` arguments (the bus port the launcher chose)."""

    robot: str
    drives_argv: list[str]
    agent_argv: list[str]


def plan_drives(scenario: Any, start_drives: bool) -> list[DrivesPlan]:
    """Drives to start for the scenario's robots on hardware backends (``on_hardware``: the
    ODrive axes of a CAN bus, as ``can-odrive`` drives them), their bus and node ids from
    the backend's options, defaults filled in (InputError for a bus that cannot reach
    another process)."""
    from agent.hal.registry import resolve_backend

    plans = []
    for index, robot in enumerate(scenario.robots):
        if not on_hardware(robot):
            continue
        options = resolve_backend(robot.hal).options_model.model_validate(robot.hal_options)
        interface = str(options.interface)
        channel = str(options.channel)
        bus_options = dict(options.bus_options)
        agent_argv: list[str] = []
        if interface == "udp_multicast" and "port" not in bus_options:
            port = free_udp_port()
            bus_options["port"] = port
            agent_argv += ["--hal-option", f"bus_options.port={port}"]
        if not start_drives:
            if agent_argv:
                raise InputError(f"robots[{index}] ({robot.id}): --no-drives needs an explicit "
                                 "hal_options.bus_options.port on udp_multicast (the drives must know it)")
            plans.append(DrivesPlan(robot.id, [], agent_argv))
            continue
        if interface == "virtual":
            raise InputError(f"robots[{index}] ({robot.id}): python-can's 'virtual' bus does not reach "
                             "another process; use udp_multicast (or socketcan) for launched drives")
        nodes = f"{options.left_node_id},{options.right_node_id}"
        drives_argv = [*tether_command(), "drives", "--interface", interface, "--channel", channel, "--nodes", nodes]
        if options.bitrate is not None:
            drives_argv += ["--bitrate", str(options.bitrate)]
        for key, value in bus_options.items():
            drives_argv += ["--bus-option", f"{key}={value}"]
        plans.append(DrivesPlan(robot.id, drives_argv, agent_argv))
    return plans


@dataclass
class LaunchSettings:
    """How to launch a scenario (the options of `tether launch`).

    drop: each agent drops each received state with this probability (None: the
        scenario's packet loss). time_scale: robot time runs this many times faster than the
        wall clock. swarm: swarm name (None: the scenario's name plus a unique suffix).
    mcap_path: record every message there; record: record even without a path (into the
        launch's work directory, for figures). multicast: find peers by multicast scouting
        instead of explicit loopback ports. router: one ``tether router`` on loopback, every
        agent and the monitor its Zenoh client (not with multicast). startup_s: wall seconds from launch to tick 0
        (None: from the robot and drive counts). timeout_s: give up after this many wall
        seconds (None: duration / time scale + startup + 30). log_dir: keep each process's
        log there (None: the work directory). start_drives: start simulated drives for
        can-odrive robots. show_progress: a progress bar on the console. foxglove_port: the
        monitor serves the live view on 127.0.0.1:PORT (None: no live view).
        cpu_latency_us: every agent runs with ``--cpu-latency-us`` (agent.cpu_latency; None:
        no request).
    """

    drop: float | None = None
    time_scale: float = 1.0
    swarm: str | None = None
    mcap_path: Path | None = None
    record: bool = False
    multicast: bool = False
    router: bool = False
    startup_s: float | None = None
    timeout_s: float | None = None
    log_dir: Path | None = None
    start_drives: bool = True
    show_progress: bool = True
    foxglove_port: int | None = None
    cpu_latency_us: int | None = None
    insecure: bool = False
    """No keys: nothing signed, nothing verified (default: a fleet roster and a key per robot
    and for the operator, made for the run in ``<work dir>/keys``, agent.identity)."""


@dataclass
class LaunchOutcome:
    """What a launch left: the monitor's result (None if interrupted; its ``wall_time_s``
    is the launch's), the agents' processes (stopped), where the logs and the recording are,
    and why the run itself failed (None: it ran to the monitor's end; else a timeout or an
    agent that exited early, the result being the monitor's up to then)."""

    result: dict[str, Any] | None
    interrupted: bool
    agents: list[Child]
    log_dir: Path
    mcap_path: Path | None
    failure: str | None = None


def check_settings(scenario: Any, settings: LaunchSettings) -> None:
    """InputError for settings the scenario cannot run with (named by their flags)."""
    if settings.router and settings.multicast:
        raise InputError("--router, --multicast: choose one (explicit endpoints through one router, or scouting)")
    if settings.drop is not None and not 0.0 <= settings.drop < 1.0:
        raise InputError(f"--drop: must be in [0, 1), got {settings.drop}")
    if not 0.0 < settings.time_scale <= 100.0:
        raise InputError(f"--time-scale: must be in (0, 100], got {settings.time_scale}")
    if settings.cpu_latency_us is not None and not 0 <= settings.cpu_latency_us <= MAX_CPU_LATENCY_US:
        raise InputError(f"--cpu-latency-us: must be in [0, {MAX_CPU_LATENCY_US}] us, got {settings.cpu_latency_us}")
    hardware = [robot.id for robot in scenario.robots if on_hardware(robot)]
    if hardware and settings.time_scale != 1.0:
        raise InputError(f"--time-scale: robots on hardware backends ({', '.join(hardware)}) run in real time; "
                         f"use 1, got {settings.time_scale:g}")


def launch(scenario: Any, scenario_path: Path, settings: LaunchSettings, console: Any = None) -> LaunchOutcome:
    """Run ``scenario`` (validated, read from ``scenario_path``) as one agent process per
    robot plus a monitor (and simulated drives), wait for the monitor's result, stop every
    process. ``console``: a ``rich.console.Console`` for progress and messages (stderr)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    check_settings(scenario, settings)
    console = console or Console(stderr=True)
    swarm = settings.swarm or f"{scenario.name}-{os.getpid()}-{int(time.time()) % 100000}"
    ids = scenario.ids()
    drives = {plan.robot: plan for plan in plan_drives(scenario, start_drives=settings.start_drives)}
    mcap_path = settings.mcap_path
    workdir = Path(tempfile.mkdtemp(prefix="tether-launch-"))
    if settings.record and mcap_path is None:
        mcap_path = workdir / f"{scenario.name}.mcap"
    log_dir = settings.log_dir or workdir
    log_dir.mkdir(parents=True, exist_ok=True)
    result_path = workdir / "result.json"
    launched_drives = sum(1 for plan in drives.values() if plan.drives_argv)
    startup_s = settings.startup_s if settings.startup_s is not None else 3.0 + 0.35 * len(ids) + 2.0 * launched_drives
    t0 = math.ceil(time.time() + startup_s)
    duration_wall_s = scenario.sim.duration / settings.time_scale
    timeout_s = settings.timeout_s if settings.timeout_s is not None else duration_wall_s + startup_s + 30.0

    # One TCP link per pair for Zenoh (a killed agent's socket closes at once) and, on the
    # same port number, a UDP socket per agent for datagram states: a lost state stays lost
    # instead of holding back the next ones (docs/design.md, Wire format). The last port is the
    # monitor's (Zenoh only: it reads the states published there), or with --router the
    # router's (every agent and the monitor its client).
    ports = free_dual_ports(len(ids) + 1)
    endpoints = [swarm_endpoints("127.0.0.1", port)[0] for port in ports]
    router_endpoint = endpoints[len(ids)] if settings.router else None
    common = ["--swarm", swarm, "--t0", str(t0)]
    fleet = None if settings.insecure else make_run_fleet(workdir / "keys", ids)
    # How to stop the run's robots from another shell: through their Zenoh endpoints and, so a
    # stop gets through loss, straight to their datagram addresses.
    stop_command = (f"tether estop --swarm {swarm} --connect {router_endpoint or endpoints[0]} --datagram-peers "
                    + " ".join(f"127.0.0.1:{port}" for port in ports[:len(ids)]))
    if fleet is not None and settings.show_progress:
        console.print(f"tether launch: keys for this run in {fleet.directory}; stop: {stop_command}; release: "
                      f"the same with --reset --key {fleet.key('operator')} --roster {fleet.roster}",
                      soft_wrap=True, highlight=False)
    elif fleet is None:
        console.print("[red]tether launch: --insecure: nothing signed, nothing verified[/]")
        if settings.show_progress:
            console.print(f"tether launch: stop: {stop_command}; release: the same with --reset",
                          soft_wrap=True, highlight=False)

    def trust(robot: str | None) -> list[str]:
        """A robot's key and the roster (the monitor: the roster only), or --insecure."""
        if fleet is None:
            return ["--insecure"]
        return [*(["--key", str(fleet.key(robot))] if robot is not None else []), "--roster", str(fleet.roster)]

    def network(index: int) -> list[str]:
        if settings.multicast:
            return []
        if router_endpoint is not None:
            zenoh = ["--mode", "client", "--connect", router_endpoint]
        else:
            others = [endpoint for i, endpoint in enumerate(endpoints) if i != index]
            zenoh = ["--listen", endpoints[index], "--connect", *others]
        if index == len(ids):  # the monitor
            return zenoh
        peers = [f"127.0.0.1:{port}" for i, port in enumerate(ports[:len(ids)]) if i != index]
        return [*zenoh, "--datagram-listen", f"127.0.0.1:{ports[index]}", *(["--datagram-peers", *peers] if peers else [])]

    group = ProcessGroup()
    agents: list[Child] = []
    interrupted = False
    failure: str | None = None

    def on_sigterm(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    monitor = None
    started = time.time()
    monitor_log = log_dir / "monitor.log"
    try:
        if router_endpoint is not None:  # first: the others connect to it
            start_router(group, router_endpoint, log_dir / "router.log")
        monitor_argv = [*tether_command(), "monitor", *common, "--scenario", str(scenario_path),
                        "--json", str(result_path), "--until-converged", "--duration", str(scenario.sim.duration),
                        "--quiet", *network(len(ids)), *trust(None)]
        if mcap_path is not None:
            monitor_argv += ["--mcap", str(mcap_path)]
        if settings.foxglove_port is not None:
            monitor_argv += ["--foxglove", str(settings.foxglove_port)]
        monitor = group.start("monitor", monitor_argv, monitor_log)
        for plan in drives.values():
            if plan.drives_argv:
                child = group.start(f"{plan.robot}-drives", plan.drives_argv, log_dir / f"{plan.robot}-drives.log")
                if not wait_for_banner(child, "tether drives: nodes", 15.0):
                    raise RunFailed(f"simulated drives for {plan.robot} did not start (log {child.log_path})")
        for index, robot in enumerate(ids):
            argv = [*tether_command(), "agent", "--scenario", str(scenario_path), "--id", robot, *common,
                    "--time-scale", str(settings.time_scale), *network(index), *trust(robot)]
            if robot in drives:
                argv += drives[robot].agent_argv
            if settings.drop is not None:
                argv += ["--drop", str(settings.drop)]
            if settings.cpu_latency_us is not None:
                argv += ["--cpu-latency-us", str(settings.cpu_latency_us)]
            agents.append(group.start(robot, argv, log_dir / f"{robot}.log"))
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                      TextColumn("{task.fields[status]}"), TimeElapsedColumn(),
                      console=console, disable=not settings.show_progress, transient=True) as progress:
            task = progress.add_task(f"{scenario.name}: {len(ids)} agents, swarm {swarm}",
                                     total=scenario.sim.duration, status="starting")
            offset = 0
            announced = settings.foxglove_port is None
            while monitor.process.poll() is None:
                if time.time() - started > timeout_s:
                    failure = f"timed out after {timeout_s:.0f} s"
                    console.print(f"[red]tether launch: {failure}[/]")
                    break
                crashed = [c.name for c in group.children if c is not monitor and c.process.poll() is not None]
                if crashed:
                    failure = f"{', '.join(crashed)} exited early; logs in {log_dir}"
                    console.print(f"[red]tether launch: {failure}[/]")
                    break
                if not announced:
                    ready = next((e for e in read_events(monitor_log) if e.get("event") == "foxglove_ready"), None)
                    if ready is not None:
                        announced = True
                        console.print(f"tether launch: Foxglove live view on {ready['url']} "
                                      "(Foxglove: Open connection, Foxglove WebSocket)")
                event, offset = last_event(monitor_log, "progress", offset)
                if event is not None:
                    progress.update(task, completed=min(event["time_s"], scenario.sim.duration),
                                    status=f"t={event['time_s']:.1f} s spread={event['spread_m']:.3f} m "
                                           f"broken={event['links_broken']}")
                elif time.time() < t0:
                    progress.update(task, status=f"tick 0 in {t0 - time.time():.1f} s")
                time.sleep(0.2)
    except KeyboardInterrupt:
        interrupted = True
        console.print("tether launch: interrupted, stopping every process")
    finally:
        # The monitor first (it writes the result on SIGTERM), then the agents (and the router).
        if monitor is not None:
            group.stop(monitor, grace_s=10.0)
        group.stop_all()
        signal.signal(signal.SIGTERM, previous)
    if interrupted:
        return LaunchOutcome(None, True, agents, log_dir, mcap_path)
    if not result_path.is_file():
        tail = monitor_log.read_text(errors="replace").splitlines()[-3:] if monitor_log.is_file() else []
        raise RunFailed(f"no result from the monitor ({failure or 'it exited'}; logs in {log_dir}): "
                        + " | ".join(tail))
    result = json.loads(result_path.read_text())
    result["wall_time_s"] = round(time.time() - started, 3)
    monitor_status = monitor.process.returncode if monitor is not None else None
    if failure is None and monitor_status == 3:
        failure = f"the monitor reports a failed run (logs in {log_dir})"
    return LaunchOutcome(result, False, agents, log_dir, mcap_path, failure)


def make_run_fleet(directory: Path, robot_ids: list[str]) -> Any:
    """Keys for one run: a key per robot and one operator (``operator``), and the roster
    (``agent.identity.make_fleet``); `tether estop --reset --key DIR/operator.key --roster
    DIR/roster.toml` releases the run's robots."""
    from agent.identity import make_fleet

    return make_fleet(directory, list(robot_ids), ["operator"], keep=False)


#: share of the agents' ticks skipped (the loop woke a whole tick late) above which a launch
#: says the machine did not keep up
SKIPPED_TICKS_WARNING = 0.01


def agent_summaries(agents: list[Child], time_scale: float = 1.0) -> list[str]:
    """One line per agent that broke a link or declared a neighbour dead (its ``stopped``
    log event), and one for the whole launch when more than :data:`SKIPPED_TICKS_WARNING` of
    the agents' ticks were skipped: the machine did not keep up at ``time_scale``. A skipped
    tick, and the gathers that miss with it, leave robots deciding from older states, so such
    a run is slower than ``tether sim``'s. (Gathers also miss when states are lost, by the
    scenario's loss or ``--drop``: they alone say nothing of the machine.)"""
    lines = []
    ticks = missed = skipped = 0
    for child in agents:
        stopped = next((e for e in reversed(read_events(child.log_path)) if e.get("event") == "stopped"), None)
        if stopped is None:
            continue
        if stopped.get("links_broken") or stopped.get("dead_declared"):
            lines.append(f"agent {child.name}: links broken {stopped['links_broken']}, dead declared {stopped['dead_declared']}")
        ticks += stopped.get("ticks", 0) + stopped.get("skipped_ticks", 0)
        skipped += stopped.get("skipped_ticks", 0)
        missed += stopped.get("gather_misses", 0)
    if ticks and skipped / ticks > SKIPPED_TICKS_WARNING:
        lines.append(f"tether launch: this machine did not keep up at --time-scale {time_scale:g}: "
                     f"{100.0 * skipped / ticks:.1f} % of the agents' ticks were skipped and "
                     f"{100.0 * missed / ticks:.0f} % missed a neighbour's state, so the robots decided from older "
                     "states (slower than tether sim); a lower --time-scale gives each tick more time")
    return lines
