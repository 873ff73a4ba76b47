"""A group of child processes on this machine: start with a log file each, stop in order.

`tether launch` (sim/launch.py) and the test swarms (sim/lab/swarmlab.py) both start their
agents, monitor and simulated drives through :class:`ProcessGroup`: each child runs in its
own process group (Ctrl-C reaches the parent only, which stops the children in order) and
writes stdout and stderr to one log file; :meth:`ProcessGroup.stop_all` sends SIGTERM to
every child, then SIGKILL after a grace period. The helpers beside it pick free ports, wait
for a start-up banner in a log and read a log's JSON-line events.
"""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from agent.errors import RunFailed


def tether_command() -> list[str]:
    """How to start a `tether` subcommand with this interpreter."""
    return [sys.executable, "-m", "agent.cli"]


def free_udp_port() -> int:
    """A UDP port free on this host right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("", 0))
        return probe.getsockname()[1]


def free_ports(count: int) -> list[int]:
    """``count`` distinct TCP ports free on 127.0.0.1 right now (the OS picks them)."""
    sockets, ports = [], []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            sockets.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in sockets:
            s.close()
    return ports


def free_dual_ports(count: int, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct port numbers free on ``host`` for TCP and for UDP right now (the OS
    picks them): a tether node listens on both with one number
    (agent.transport.zenoh_config.swarm_endpoints)."""
    held, ports = [], []
    try:
        while len(ports) < count:
            tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            held.append(tcp)
            tcp.bind((host, 0))
            port = tcp.getsockname()[1]
            udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            held.append(udp)
            try:
                udp.bind((host, port))
            except OSError:
                continue  # UDP taken on that number: the TCP socket stays held, try another
            ports.append(port)
    finally:
        for s in held:
            s.close()
    return ports


def stop_process(process: subprocess.Popen, grace_s: float = 5.0) -> int | None:
    """SIGTERM ``process`` if it still runs, SIGKILL after ``grace_s`` seconds; its return
    code (None if even SIGKILL left it running for 5 s)."""
    if process.poll() is None:
        try:
            process.terminate()
            process.wait(grace_s)
        except subprocess.TimeoutExpired:
            process.kill()
            try:
                process.wait(5.0)
            except subprocess.TimeoutExpired:
                pass
        except ProcessLookupError:
            pass
    return process.returncode


@dataclass
class Child:
    """One started process: its name, the :class:`subprocess.Popen` and its log file."""

    name: str
    process: subprocess.Popen
    log_path: Path
    log_file: Any = None


@dataclass
class ProcessGroup:
    """The processes a launch started; :meth:`stop_all` ends every one (terminate, then kill)."""

    children: list[Child] = field(default_factory=list)

    def start(self, name: str, argv: Sequence[str], log_path: Path) -> Child:
        """Start ``argv`` with stdout and stderr into ``log_path`` (stdin closed)."""
        log_file = log_path.open("wb")
        process = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                                   process_group=0)  # own group: Ctrl-C reaches the launcher, which stops them in order; same session: one scheduler autogroup
        child = Child(name, process, log_path, log_file)
        self.children.append(child)
        return child

    def stop(self, child: Child, grace_s: float = 5.0) -> int | None:
        """SIGTERM ``child``, SIGKILL after ``grace_s`` seconds; its return code."""
        stop_process(child.process, grace_s)
        if child.log_file is not None and not child.log_file.closed:
            child.log_file.close()
        return child.process.returncode

    def stop_all(self, grace_s: float = 5.0) -> None:
        """SIGTERM every child at once, SIGKILL those still running after ``grace_s`` seconds."""
        for child in self.children:
            if child.process.poll() is None:
                try:
                    child.process.terminate()
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace_s
        for child in self.children:
            try:
                child.process.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                child.process.kill()
                child.process.wait(5.0)
            if child.log_file is not None and not child.log_file.closed:
                child.log_file.close()


def start_router(group: ProcessGroup, endpoint: str, log_path: Path, timeout_s: float = 20.0) -> Child:
    """A ``tether router`` listening on ``endpoint`` (no multicast scouting), returned once
    it logs ``listening``: a Zenoh client that meets no router when it opens exits, so its
    clients start after this. Raises RunFailed naming the log if it does not open."""
    router = group.start("router", [*tether_command(), "router", "--listen", endpoint, "--no-multicast-scouting"],
                         log_path)
    if not wait_for_banner(router, '"event":"listening"', timeout_s):
        raise RunFailed(f"the router did not open on {endpoint} (log {log_path})")
    return router


def wait_for_banner(child: Child, text: str, timeout_s: float) -> bool:
    """True once ``text`` appears in the child's log (False if it exits or time runs out)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if text in child.log_path.read_text(errors="replace"):
                return True
        except OSError:
            pass
        if child.process.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def read_events(path: Path) -> list[dict[str, Any]]:
    """The JSON-line events of a log file (other lines skipped)."""
    events = []
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return events
    for line in text.splitlines():
        if line.startswith("{"):
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return events


def last_event(path: Path, name: str, offset: int) -> tuple[dict[str, Any] | None, int]:
    """Last ``name`` event written to ``path`` since byte ``offset``; the new offset (a
    partial last line is left for the next call)."""
    try:
        with path.open("rb") as handle:
            handle.seek(offset)
            chunk = handle.read()
    except OSError:
        return None, offset
    end = chunk.rfind(b"\n")
    if end < 0:
        return None, offset
    found = None
    for line in chunk[:end].splitlines():
        if f'"event":"{name}"'.encode() in line:
            try:
                found = json.loads(line)
            except json.JSONDecodeError:
                pass
    return found, offset + end + 1
