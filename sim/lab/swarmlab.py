"""Run a swarm of real ``tether agent`` processes plus a ``tether monitor`` for the fault
tests and ``bench/reliability.py``: on loopback, or each process in its own network namespace
(:class:`sim.lab.netns.NetnsLab`) where the kernel drops packets.

    with SwarmRun(tmp_path, SCENARIO, time_scale=2) as run:     # loopback
        run.start()
        row = run.summary(run.wait_result(timeout_s=60))

Every process gets explicit endpoints (listen on its own, connect to every other), so
concurrent runs never hear each other: Zenoh over TCP and the agents' states as UDP datagrams
on the same port numbers (``links="tcp+datagrams"``, as `tether launch`), TCP alone
(``"tcp"``), or TCP plus QUIC (``"tcp+quic"``, agent.transport.zenoh_config.swarm_endpoints). The processes are the launcher's
:class:`sim.processes.ProcessGroup` (own process group each, one log file each, SIGTERM then
SIGKILL). Metrics are the monitor's (ground truth, docs/design.md, Result metrics) plus what
every agent logged (``link_broken`` events, ``stopped`` counters).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
import tomllib
from pathlib import Path
from typing import Any, Callable, Sequence

from sim.lab import REPO_ROOT
from agent.transport.zenoh_config import swarm_endpoints
from sim.processes import Child, ProcessGroup, free_dual_ports, free_ports, free_udp_port, read_events, tether_command, wait_for_banner

LINKS = ("tcp+datagrams", "tcp", "tcp+quic")
"""The links a run's nodes open per pair (:attr:`SwarmRun.links`)."""

TETHER = tether_command()
"""How every process of a run starts: ``tether SUBCOMMAND`` with this interpreter."""


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple, set, frozenset)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in value.items() if v is not None) + "}"
    raise TypeError(f"no TOML for {value!r}")


def to_toml(data: dict[str, Any], table: str = "") -> str:
    """A robot config as TOML (scalars first, then tables; None values left out)."""
    lines, tables, arrays = [], [], []
    for key, value in data.items():
        if value is None:
            continue
        if isinstance(value, dict) and value and all(isinstance(k, str) for k in value):
            tables.append((key, value))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for item in value:
                arrays.append(f"\n[[{table + json.dumps(key)}]]\n" + to_toml(item, table + json.dumps(key) + ".").strip())
        else:
            lines.append(f"{json.dumps(key)} = {_toml_value(value)}")
    for key, value in tables:
        name = table + json.dumps(key)
        lines.append(f"\n[{name}]\n" + to_toml(value, name + ".").strip())
    return "\n".join(lines + arrays) + "\n"


def _deep_update(data: dict[str, Any], updates: dict[str, Any]) -> dict[str, Any]:
    for key, value in updates.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            _deep_update(data[key], value)
        else:
            data[key] = value
    return data


def wait_for(condition: Callable[[], Any], timeout_s: float, what: str, detail: Callable[[], str] | None = None,
             poll_s: float = 0.1) -> Any:
    """``condition()``'s first truthy value, polled every ``poll_s`` seconds; AssertionError
    naming ``what`` (and ``detail()``, e.g. a log, read then) after ``timeout_s`` seconds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}" + (f": {detail()}" if detail else ""))


class SwarmRun:
    """Monitor + one agent process per robot of a scenario.

    :param lab: a :class:`sim.lab.netns.NetnsLab` with one node per robot id plus ``"mon"``
        (and ``"test"`` if the test needs its own Zenoh node); None for loopback.

    Paths are made absolute: the children run in the caller's working directory.
    """

    def __init__(self, workdir: Path, scenario: Path, time_scale: float = 1.0, lab: Any = None,
                 startup_s: float | None = None, dead_after_s: float | None = None,
                 duration_s: float | None = None, agent_args: dict[str, Sequence[str]] | None = None,
                 extra_nodes: Sequence[str] = (), mcap: Path | None = None,
                 monitor_args: Sequence[str] = (), config_overrides: dict[str, Any] | None = None,
                 t0_offset_s: dict[str, float] | None = None, router: str | None = None,
                 insecure: bool = False, links: str = "tcp+datagrams") -> None:
        from agent.scenario import load_scenario

        if links not in LINKS:
            raise ValueError(f"links must be one of {', '.join(LINKS)}, got {links!r}")
        self.links = links
        """``tcp+datagrams``: one TCP link per pair for Zenoh, states and beacons as UDP
        datagrams between the agents (as `tether launch`); ``tcp``: everything on TCP;
        ``tcp+quic``: also a QUIC link whose datagrams carry states and beacons
        (agent.transport.zenoh_config.swarm_endpoints)."""

        self.workdir = Path(workdir).resolve()
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.scenario_path = Path(scenario).resolve()
        self.scenario = load_scenario(self.scenario_path)
        self.ids = list(self.scenario.ids())
        self.time_scale = time_scale
        self.lab = lab
        self.swarm = f"rel-{os.getpid()}-{int(time.time() * 1000) % 10**8}"
        self.startup_s = startup_s if startup_s is not None else 3.0 + 0.4 * len(self.ids)
        self.t0: float | None = None
        self.dead_after_s = dead_after_s
        self.duration_s = duration_s if duration_s is not None else self.scenario.sim.duration
        self.agent_args = agent_args or {}
        self.mcap = Path(mcap).resolve() if mcap is not None else None
        """The monitor records every message here (None: no recording)."""
        self.monitor_args = list(monitor_args)
        self.config_overrides = config_overrides
        """Robot-config settings the scenario path cannot set (e.g. ``{"startup_ticks": 300,
        "transport": {"mode": "client"}}``): each agent then runs from a generated robot
        config file (``tether agent --config``) instead of ``--scenario --id``."""
        self.t0_offset_s = dict(t0_offset_s or {})
        """Per robot: its tick 0 is this much later (its clock lags the swarm's by that much)."""
        self.router = router
        """A router endpoint: every agent and the monitor are Zenoh clients of it alone, so
        all traffic goes through the router."""
        if router is not None:
            self.config_overrides = _deep_update(dict(config_overrides or {}), {
                "transport": {"mode": "client", "listen": [], "connect": [router], "multicast_scouting": False}})
        names = [*self.ids, "mon", *extra_nodes]
        # One TCP link per pair, or also QUIC whose datagrams carry states and beacons
        # (agent.transport.zenoh_config.swarm_endpoints).
        if lab is None:
            pairs = {n: swarm_endpoints("127.0.0.1", p) for n, p in zip(names, free_dual_ports(len(names)))}
        else:
            pairs = {n: swarm_endpoints(lab.address(n), 7447) for n in names}
        self.endpoints = {n: pair[0] for n, pair in pairs.items()}
        """Each node's TCP endpoint: enough for a tool (observer, e-stop, attacker) to join."""
        self.best_effort_endpoints = {n: pair[1] for n, pair in pairs.items()} if links == "tcp+quic" else {}
        """Each node's QUIC endpoint, whose datagrams carry states and beacons (``tcp+quic``)."""
        self.datagram_addresses = ({r: pairs[r][0].split("/", 1)[1] for r in self.ids}
                                   if links == "tcp+datagrams" else {})
        """Each robot's ``HOST:PORT`` for datagram states (``tcp+datagrams``): its TCP
        endpoint's number, on UDP."""
        self.fleet = None
        """Keys of the run (agent.identity.make_fleet: one per robot, ``operator``, the
        roster) in ``workdir/keys``, as `tether launch` makes them; None with ``insecure``."""
        if not insecure:
            from agent.identity import make_fleet

            self.fleet = make_fleet(self.workdir / "keys", self.ids, ["operator"], keep=False)
        self.group = ProcessGroup()
        self.children: dict[str, Child] = {}
        """Every process started, by log name (a restarted agent has its own, e.g. ``r5-restarted``)."""
        self.logs: dict[str, Path] = {}
        self.result_path = self.workdir / "result.json"
        self.started_wall: float | None = None

    # ------------------------------------------------------------------ processes

    def trust_args(self, robot: str | None) -> list[str]:
        """``--key``/``--roster`` of ``robot`` (None: the roster only), or ``--insecure``."""
        if self.fleet is None:
            return ["--insecure"]
        return [*(["--key", str(self.fleet.key(robot))] if robot is not None else []), "--roster", str(self.fleet.roster)]

    def operator_args(self) -> list[str]:
        """What `tether estop` needs to release this run's robots (the operator's key)."""
        return self.trust_args("operator") if self.fleet is not None else ["--insecure"]

    def network(self, name: str, connect_to: Sequence[str] | None = None) -> list[str]:
        if self.router is not None:
            return ["--connect", self.router]
        def own(node: str) -> list[str]:
            return [self.endpoints[node], *([self.best_effort_endpoints[node]] if self.best_effort_endpoints else [])]

        others = [e for n in self.endpoints if n != name and (connect_to is None or n in connect_to) for e in own(n)]
        return ["--listen", *own(name), "--connect", *others]

    def datagram_args(self, robot: str) -> list[str]:
        """``--datagram-listen``/``--datagram-peers`` of ``robot`` (empty without datagrams)."""
        if robot not in self.datagram_addresses:
            return []
        peers = self.datagram_peers(robot)
        return ["--datagram-listen", self.datagram_addresses[robot], *(["--datagram-peers", *peers] if peers else [])]

    def datagram_peers(self, robot: str) -> list[str]:
        """The datagram addresses of every robot but ``robot``."""
        return [a for r, a in self.datagram_addresses.items() if r != robot]

    def _prefix(self, node: str) -> list[str]:
        return [] if self.lab is None else self.lab.exec_prefix(node)

    @property
    def processes(self) -> dict[str, subprocess.Popen]:
        """The started processes by log name."""
        return {name: child.process for name, child in self.children.items()}

    def _start(self, name: str, node: str, argv: list[str]) -> subprocess.Popen:
        log = self.workdir / f"{name}.log"
        self.logs[name] = log
        child = self.group.start(name, [*self._prefix(node), *argv], log)
        self.children[name] = child
        return child.process

    def start(self) -> None:
        self.t0 = math.ceil(time.time() + self.startup_s)
        self.started_wall = time.time()
        monitor = [*TETHER, "monitor", "--swarm", self.swarm, "--scenario", str(self.scenario_path),
                   "--t0", str(self.t0), "--json", str(self.result_path), "--until-converged",
                   "--duration", str(self.duration_s), "--quiet", *self.network("mon", [*self.ids, "mon"]),
                   *self.trust_args(None)]
        if self.dead_after_s is not None:
            monitor += ["--dead-after", str(self.dead_after_s)]
        if self.mcap is not None:
            monitor += ["--mcap", str(self.mcap)]
        if self.router is not None:
            monitor += ["--mode", "client"]
        monitor += self.monitor_args
        self._start("monitor", "mon", monitor)
        for robot in self.ids:
            self.start_agent(robot)

    def robot_config(self, robot: str, position: Sequence[float] | None = None,
                     connect: Sequence[str] | None = None) -> Path:
        """Write robot ``robot``'s config file (scenario + :attr:`config_overrides`)."""
        from agent.config import agent_config_from_scenario

        network = self.network(robot)
        split = network.index("--connect")
        config = agent_config_from_scenario(
            self.scenario, robot, swarm=self.swarm, t0=self.t0, time_scale=self.time_scale,
            listen=tuple(network[1 if "--listen" in network else 0:split]), connect=tuple(connect if connect is not None else network[split + 1:]),
            start_position=tuple(position) if position is not None else None, dead_after_s=self.dead_after_s)
        data = config.model_dump(mode="json")
        if robot in self.datagram_addresses:
            data["transport"]["datagrams"] = {"listen": self.datagram_addresses[robot],
                                              "peers": self.datagram_peers(robot)}
        data = _deep_update(data, json.loads(json.dumps(self.config_overrides or {})))
        data["trust"] = ({"insecure": True} if self.fleet is None else
                         {"key": str(self.fleet.key(robot)), "roster": str(self.fleet.roster)})
        path = self.workdir / f"{robot}.toml"
        path.write_text(to_toml(data))
        return path

    def start_agent(self, robot: str, *extra: str, log_name: str | None = None,
                    position: Sequence[float] | None = None) -> subprocess.Popen:
        if self.config_overrides is not None:
            argv = [*TETHER, "agent", "--config", str(self.robot_config(robot, position)),
                    *self.agent_args.get(robot, ()), *self.agent_args.get("*", ()), *extra]
            return self._start(log_name or robot, robot, argv)
        if position is not None:
            # Fixed-point: argparse takes "-1.2e-05" for an option, "-0.000012" for a number.
            extra = ("--position", f"{position[0]:.6f}", f"{position[1]:.6f}", *extra)
        argv = [*TETHER, "agent", "--scenario", str(self.scenario_path), "--id", robot,
                "--swarm", self.swarm, "--t0", str(self.t0 + self.t0_offset_s.get(robot, 0.0)),
                "--time-scale", str(self.time_scale), *self.trust_args(robot),
                *self.network(robot), *self.datagram_args(robot),
                *self.agent_args.get(robot, ()), *self.agent_args.get("*", ()), *extra]
        if self.dead_after_s is not None:
            argv += ["--dead-after", str(self.dead_after_s)]
        return self._start(log_name or robot, robot, argv)

    def start_router(self, name: str = "router") -> subprocess.Popen:
        """A ``tether router`` on :attr:`router` (the run's router endpoint), open once it logs
        ``listening``; its log is ``name``.log."""
        assert self.router is not None, "SwarmRun(router=ENDPOINT) runs every node as a client of it"
        process = self._start(name, "router", [*TETHER, "router", "--listen", self.router, "--no-multicast-scouting"])
        wait_for(lambda: any(e.get("event") == "listening" for e in self.events(name)) or process.poll() is not None,
                 20, f"{name} to open")
        assert process.poll() is None, self.logs[name].read_text()
        return process

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        process = self.processes[name]
        process.send_signal(sig)
        if sig in (signal.SIGKILL, signal.SIGTERM):
            process.wait(10)

    def stop_all(self, grace_s: float = 15.0) -> dict[str, int | None]:
        """Stop every process: stopped ones (SIGSTOP) are continued, the monitor goes first (it
        writes its result on SIGTERM), then the rest (SIGTERM, SIGKILL after ``grace_s``).
        Returns each one's exit code by log name."""
        for child in self.children.values():
            if child.process.poll() is None:
                try:
                    os.kill(child.process.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
        if "monitor" in self.children:
            self.group.stop(self.children["monitor"], grace_s)
        self.group.stop_all(grace_s)
        return {name: child.process.returncode for name, child in self.children.items()}

    def __enter__(self) -> "SwarmRun":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop_all()

    # ------------------------------------------------------------------- reading

    def events(self, name: str, event: str | None = None) -> list[dict[str, Any]]:
        found = read_events(self.logs[name]) if name in self.logs else []
        return [e for e in found if event is None or e.get("event") == event]

    def robot_time_s(self) -> float:
        """Robot time since tick 0 now, seconds."""
        return (time.time() - (self.t0 or time.time())) * self.time_scale

    def wait_robot_time(self, seconds: float, timeout_s: float = 120.0) -> None:
        wait_for(lambda: self.robot_time_s() >= seconds, timeout_s, f"robot time {seconds} s")

    def wait_result(self, timeout_s: float) -> dict[str, Any]:
        """Wait for the monitor's result (written when converged or at the duration)."""
        wait_for(lambda: self.result_path.is_file() or self.processes["monitor"].poll() is not None,
                 timeout_s, "the monitor's result")
        wait_for(lambda: self.result_path.is_file(), 20, "the monitor's result file")
        time.sleep(0.2)
        return json.loads(self.result_path.read_text())

    def agent_breaks(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """The agents' own ``link_broken`` events, split into ``(established, one_sided)``.

        An agent drops a link when it sees the neighbour at d >= r. The link was established
        (docs/design.md, Guard: link handshake) only if the neighbour listed this robot too at that moment;
        otherwise it was a one-sided candidate the neighbour never confirmed (e.g. a start-up
        gather that never heard this robot): not guaranteed, and not a broken link in the
        sense of docs/design.md, Result metrics. Which side listed whom comes from each agent's ``link_added`` /
        ``link_broken`` / ``neighbour_dead`` events, ordered by their timestamps (one host).
        """
        robots = [n for n in self.logs if n != "monitor"]
        by_robot = {n: self.events(n) for n in robots}

        def robot_of(name: str) -> str:
            return name.split("-", 1)[0]  # "r5-restarted" logs robot r5

        history: dict[str, list[tuple[float, str, bool]]] = {}
        for name, events in by_robot.items():
            rows = history.setdefault(robot_of(name), [])
            for e in events:
                kind = e.get("event")
                if kind == "link_added":
                    rows.append((e["ts"], e["neighbour"], True))
                elif kind in ("link_broken", "neighbour_dead"):
                    rows.append((e["ts"], e["neighbour"], False))
            if events and events[0].get("event") == "hal_open":  # a (re)started process lists nothing
                rows.append((events[0]["ts"], "*", False))

        def lists(robot: str, other: str, at_s: float) -> bool:
            listed = False
            for ts, neighbour, added in sorted(history.get(robot, [])):
                if ts >= at_s:
                    break
                if neighbour == other or neighbour == "*":
                    listed = added and neighbour == other
            return listed

        established, one_sided = [], []
        for name, events in by_robot.items():
            for e in events:
                if e.get("event") != "link_broken":
                    continue
                entry = {"robot": robot_of(name), **{k: e.get(k) for k in ("tick", "neighbour", "distance_m")}}
                (established if lists(e["neighbour"], robot_of(name), e["ts"]) else one_sided).append(entry)
        return established, one_sided

    def summary(self, result: dict[str, Any]) -> dict[str, Any]:
        """One table row: monitor metrics plus what the agents logged."""
        established, one_sided = self.agent_breaks()
        stops = {n: (self.events(n, "stopped") or [{}])[-1] for n in self.logs if n != "monitor"}
        clearance = result.get("min_obstacle_clearance_m")
        gap = result.get("min_robot_gap_m")
        return {
            # Established links only (docs/design.md, Result metrics): the monitor's truth-based count, or the
            # agents' own breaks of links both sides listed, whichever is larger.
            "links_broken": max(int(result.get("links_broken") or 0), len(established)),
            "agent_breaks_established": established,
            "one_sided_drops": one_sided,
            "dead_declared": sum(int(s.get("dead_declared") or 0) for s in stops.values()),
            "obstacle_hits": int(clearance is not None and clearance < 0.0),
            "collisions": int(gap is not None and gap < 0.0),
            "converged": bool(result.get("converged")),
            "rendezvous_time_s": result.get("rendezvous_time_s"),
            "connected_throughout": result.get("connected_throughout"),
            "min_obstacle_clearance_m": clearance,
            "min_robot_gap_m": gap,
            "rejected": {n: s.get("rejected") for n, s in stops.items() if s.get("rejected")},
        }


# ---------------------------------------------------------------------- fault runs
# One sequence each, shared by the fault tests and bench/reliability.py's rows.

ROUTER_EVENTS = ("isolated", "reconnected", "neighbour_dead")


def router_restart_run(workdir: Path, scenario: Path, *, kill_at_robot_s: float, down_s: float,
                       duration_s: float, result_timeout_s: float, **run_args: Any) -> dict[str, Any]:
    """Every agent and the monitor are Zenoh clients of one ``tether router`` (loopback). Once
    the monitor hears every robot, the router is SIGKILLed at robot time ``kill_at_robot_s``
    (the robots moving) and started again on the same endpoint ``down_s`` wall seconds
    later. Ends at the monitor's result;
    every process is stopped before the summary (the agents' ``stopped`` counters count).

    Returns :meth:`SwarmRun.summary` plus ``router_killed_robot_s`` (robot time of the
    kill) and ``router_events`` (per robot, its ``isolated`` / ``reconnected`` /
    ``neighbour_dead`` events in log order)."""
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    with SwarmRun(workdir, scenario, duration_s=duration_s, router=endpoint, **run_args) as run:
        router = run.start_router("router")
        run.start()
        # Every client through the router first (a monitor still starting under load would
        # otherwise meet no router at all and exit).
        wait_for(lambda: {e.get("id") for e in run.events("monitor", "robot_alive")} >= set(run.ids)
                 or run.processes["monitor"].poll() is not None, 60, "the monitor hearing every robot")
        run.wait_robot_time(kill_at_robot_s, 60)
        router.kill()
        router.wait(10)
        killed_robot_s = run.robot_time_s()
        time.sleep(down_s)
        run.start_router("router-restarted")
        result = run.wait_result(result_timeout_s)
        run.stop_all()
        row = run.summary(result)
        row["router_killed_robot_s"] = round(killed_robot_s, 3)
        row["router_events"] = {r: [e["event"] for e in run.events(r) if e.get("event") in ROUTER_EVENTS]
                                for r in run.ids}
    return row


CAN_SCENARIO = REPO_ROOT / "scenarios" / "paper3-p3dx-can.toml"
"""p1 on can-odrive (two ODrive axes, nodes 0 and 1, on a udp_multicast bus), p2 and p3 on sim-p3dx."""
DRIVE_FAULTS = {"heartbeat_stop": signal.SIGUSR1, "axis_error": signal.SIGUSR2,
                "encoder_stop": signal.SIGRTMIN, "encoder_corrupt": signal.SIGRTMIN + 1}
"""The faults ``tether drives`` injects on a signal (sim/drives.py, FAULT_SIGNALS)."""
CAN_GROUP = "239.74.163.2"
"""The udp_multicast group of CAN_SCENARIO's bus (python-can's default IPv4 group)."""


def can_scenario(workdir: Path, port: int, duration_s: float) -> Path:
    """:data:`CAN_SCENARIO` with an explicit bus port (the caller runs the drives) and a
    duration of ``duration_s``."""
    text = CAN_SCENARIO.read_text()
    text = text.replace('heartbeat_timeout_periods = 5 }', f'heartbeat_timeout_periods = 5, bus_options = {{ port = {port} }} }}')
    text = text.replace("duration = 120.0", f"duration = {duration_s}")
    path = Path(workdir) / "paper3-can.toml"
    path.write_text(text)
    data = tomllib.loads(text)
    assert data["robots"][0]["hal_options"]["bus_options"]["port"] == port and data["sim"]["duration"] == duration_s
    return path


class Drives:
    """Simulated ODrive axes (``tether drives``, nodes 0 and 1) on udp_multicast ``port``,
    logging to ``drives.log`` in ``workdir``; open once it prints its banner."""

    BANNER = "tether drives: nodes 0,1"

    def __init__(self, workdir: Path, port: int) -> None:
        self.log = Path(workdir).resolve() / "drives.log"
        self.group = ProcessGroup()
        self.child = self.group.start("drives", [
            *TETHER, "drives", "--interface", "udp_multicast", "--channel", "239.74.163.2", "--nodes", "0,1",
            "--bus-option", f"port={port}"], self.log)
        self.process = self.child.process
        try:
            assert wait_for_banner(self.child, self.BANNER, 20.0), self.log.read_text(errors="replace")
        except BaseException:
            self.stop()
            raise

    def inject(self, fault: str, timeout_s: float = 5.0) -> None:
        """Send ``fault``'s signal; returns once the drives report ``fault_injected`` for it
        (AssertionError with the log if they do not within ``timeout_s``)."""
        before = len(self.events("fault_injected"))
        self.process.send_signal(DRIVE_FAULTS[fault])
        wait_for(lambda: len(self.events("fault_injected")) > before or self.process.poll() is not None, timeout_s,
                 f"the drives to report {fault}", lambda: self.log.read_text(errors="replace"), poll_s=0.01)
        assert self.process.poll() is None, self.log.read_text(errors="replace")

    def stop(self) -> dict[str, dict[str, Any]]:
        """SIGTERM (SIGKILL after 10 s); its reports (``fault_injected``, ``setpoints_zero``,
        ``wheels_stopped``, ``armed``, ``watchdog_expired``: the last of each kind)."""
        self.group.stop(self.child, 10.0)
        return {e["event"]: e for e in self.events()}

    def events(self, event: str | None = None) -> list[dict[str, Any]]:
        """Every report so far (of kind ``event``), in order."""
        return [e for e in read_events(self.log) if "event" in e and (event is None or e["event"] == event)]


def drive_fault_run(workdir: Path, fault: str | None, *, at_robot_s: float, duration_s: float,
                    result_timeout_s: float | None = None, **run_args: Any) -> tuple[SwarmRun, dict[str, Any], dict[str, Any]]:
    """:data:`CAN_SCENARIO` on loopback: p1 drives simulated ODrives (:class:`Drives`, a
    private bus port), p2 and p3 are sim-p3dx; at robot time ``at_robot_s`` the drives get
    ``fault`` (a key of :data:`DRIVE_FAULTS`; None: no fault). Ends at the monitor's result;
    the agents are stopped, then the drives (their at-exit report).

    Returns ``(run, row, reports)``: the stopped :class:`SwarmRun` (its logs, ``t0``), its
    :meth:`SwarmRun.summary` and the drives' reports."""
    port = free_udp_port()
    drives = Drives(workdir, port)
    try:
        with SwarmRun(workdir, can_scenario(workdir, port, duration_s), duration_s=duration_s, **run_args) as run:
            run.start()
            if fault is not None:
                run.wait_robot_time(at_robot_s, 60)
                drives.inject(fault)
            result = run.wait_result(result_timeout_s if result_timeout_s is not None else duration_s + 60)
            run.stop_all()
            row = run.summary(result)
    finally:
        reports = drives.stop()
    return run, row, reports

