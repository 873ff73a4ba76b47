"""The Compose stack (needs a Docker engine: run deploy/ci-docker.sh first; `make test-compose`).

Builds the image (deploy/build-image.sh, cached), runs docker-compose.yml (router, the 9
agents of paper9, monitor) until the monitor reports rendezvous, then checks:
- the monitor's JSON: converged, no broken link, the figures and the MCAP recording;
- every container stopped by itself or by SIGTERM (exit status 0, never killed);
- container logs are JSON lines naming the robot (parsed from `docker compose logs`);
- nothing is left: `down -v --remove-orphans` in a finally, then no container, network or
  volume of the run's own project name remains;
and the same with docker-compose.faults.yml (30 % of received states dropped).
Works with `docker compose` (v2) or `docker-compose` (v1).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import pytest

pytestmark = pytest.mark.compose

REPO = Path(__file__).resolve().parents[1]
AGENTS = [f"r{i}" for i in range(1, 10)]
SERVICES = ["router", "monitor", *AGENTS]
SCENARIO = "paper9-fast"


def sh(*args: str, timeout: float = 120, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)


def compose_command() -> list[str]:
    if shutil.which("docker") and sh("docker", "compose", "version").returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.skip("neither `docker compose` nor `docker-compose` installed (run deploy/ci-docker.sh)")


@dataclass
class StackRun:
    project: str
    up: subprocess.CompletedProcess
    wall_s: float
    results: Path
    containers: dict[str, dict] = field(default_factory=dict)  # service -> docker inspect State
    logs: str = ""
    leftovers: dict[str, list[str]] = field(default_factory=dict)

    @property
    def result(self) -> dict:
        path = self.results / f"{SCENARIO}.json"
        assert path.is_file(), f"no result JSON; up exit {self.up.returncode}:\n{self.up.stdout[-4000:]}\n{self.up.stderr[-2000:]}"
        return json.loads(path.read_text())


def project_objects(project: str) -> dict[str, list[str]]:
    label = f"label=com.docker.compose.project={project}"
    found = {
        "containers": sh("docker", "ps", "-a", "-q", "--filter", label).stdout.split(),
        "networks": sh("docker", "network", "ls", "-q", "--filter", label).stdout.split(),
        "volumes": sh("docker", "volume", "ls", "-q", "--filter", label).stdout.split(),
    }
    # Compose names everything after the project, whatever its labels.
    names = sh("docker", "ps", "-a", "--format", "{{.Names}}").stdout.split()
    found["containers"] += [n for n in names if n.startswith(project)]
    found["networks"] += [n for n in sh("docker", "network", "ls", "--format", "{{.Name}}").stdout.split()
                          if n.startswith(project)]
    return {kind: sorted(set(items)) for kind, items in found.items()}


def run_stack(tmp_path: Path, *files: str, extra_env: dict[str, str] | None = None) -> StackRun:
    compose = compose_command()
    project = f"tethertest{uuid.uuid4().hex[:10]}"
    results = tmp_path / "results"
    results.mkdir()
    env = dict(os.environ, TETHER_RESULTS_DIR=str(results), TETHER_UID=str(os.getuid()),
               TETHER_GID=str(os.getgid()), TETHER_SCENARIO=SCENARIO, **(extra_env or {}))
    if "TETHER_DROP" not in (extra_env or {}):
        env.pop("TETHER_DROP", None)  # the overlay's default, or none
    base = [*compose, "-p", project, "--project-directory", str(REPO)]
    for name in files:
        base += ["-f", str(REPO / name)]
    start = time.monotonic()
    run = None
    try:
        up = sh(*base, "up", "--no-color", "--abort-on-container-exit", "--exit-code-from", "monitor",
                timeout=600, env=env)
        run = StackRun(project, up, time.monotonic() - start, results)
        ids = sh("docker", "ps", "-a", "-q", "--filter", f"label=com.docker.compose.project={project}").stdout.split()
        for info in json.loads(sh("docker", "inspect", *ids).stdout) if ids else []:
            service = info["Config"]["Labels"]["com.docker.compose.service"]
            run.containers[service] = info["State"]
        run.logs = sh(*base, "logs", "--no-color", env=env).stdout
    finally:
        sh(*base, "down", "-v", "--remove-orphans", "--timeout", "10", timeout=180, env=env)
        leftovers = project_objects(project)
        if run is not None:
            run.leftovers = leftovers
    print(f"\ncompose {' '.join(files)}: up {run.wall_s:.1f} s, exit {run.up.returncode}")
    return run


def parse_logs(text: str) -> dict[str, list[str]]:
    """`compose logs` lines by service: v1 prefixes `r3_1  | `, v2 `r3-1  | `."""
    by_service: dict[str, list[str]] = {}
    for line in text.splitlines():
        prefix, sep, rest = line.partition(" | ")
        if not sep:
            continue  # "Attaching to ..." and the like
        name = prefix.strip()
        service = name.rsplit("_" if "_" in name else "-", 1)[0]
        by_service.setdefault(service, []).append(rest)
    return by_service


@pytest.fixture(scope="module")
def plain(image, tmp_path_factory) -> StackRun:
    return run_stack(tmp_path_factory.mktemp("plain"), "docker-compose.yml")


@pytest.fixture(scope="module")
def faulty(image, tmp_path_factory) -> StackRun:
    return run_stack(tmp_path_factory.mktemp("faults"), "docker-compose.yml", "docker-compose.faults.yml")


def diagnosis(run: StackRun) -> str:
    """What the agents and the monitor said about timing and links (for failure messages)."""
    logs = parse_logs(run.logs)
    lines = [line for line in logs.get("monitor", []) if '"event":"link_broken"' in line]
    for robot in AGENTS:
        for line in logs.get(robot, []):
            if '"event":"stopped"' in line or '"event":"link_broken"' in line:
                entry = json.loads(line)
                lines.append(json.dumps({k: entry.get(k) for k in (
                    "robot", "event", "tick", "neighbour", "distance_m", "skipped_ticks", "hold_ticks",
                    "links_broken", "jitter_p99_ms", "loop_p99_ms") if k in entry}))
    return "\n".join(lines)


def check_run(run: StackRun) -> dict:
    result = run.result
    if not (result["converged"] and result["links_broken"] == 0):
        print(f"diagnosis (load {os.getloadavg()}):\n{diagnosis(run)}")
    print(f"result: converged {result['converged']}, rendezvous {result['rendezvous_time_s']} s, "
          f"links broken {result['links_broken']}, spread {result['final_spread_m']} m")
    assert result["scenario"] == SCENARIO and result["robots"] == 9
    assert result["converged"] is True, result
    assert result["links_broken"] == 0, result
    assert result["connected_throughout"] is True, result
    assert run.up.returncode == 0, run.up.stdout[-3000:]
    return result


def check_stopped(run: StackRun) -> None:
    assert sorted(run.containers) == sorted(SERVICES), run.containers.keys()
    for service, state in run.containers.items():
        assert state["Status"] == "exited", (service, state)
        assert state["ExitCode"] == 0 and not state["OOMKilled"], (service, state)


def check_logs(run: StackRun) -> None:
    logs = parse_logs(run.logs)
    assert set(AGENTS) | {"monitor", "router"} <= set(logs), sorted(logs)
    for service in [*AGENTS, "monitor", "router"]:
        events = []
        for line in logs[service]:
            try:  # every line of an agent or the monitor is one JSON event
                entry = json.loads(line)
            except json.JSONDecodeError:
                pytest.fail(f"{service}: not a JSON line: {line!r}")
            assert entry["robot"] == service, (service, line)
            assert {"ts", "level", "event"} <= set(entry), line
            events.append(entry["event"])
        if service in AGENTS:
            # Started at the shared t0, stopped cleanly by `docker stop`'s SIGTERM.
            for needed in ("start", "signal", "stopped"):
                assert needed in events, (service, needed, events[-5:])
        elif service == "router":
            assert "listening" in events and "stopped" in events, (service, events)
        else:
            for needed in ("t0", "monitor_ready", "converged", "result", "figures"):
                assert needed in events, (service, needed)
    starts = [json.loads(line)["t0"] for s in AGENTS for line in logs[s] if '"event":"start"' in line]
    assert len(starts) == 9 and len(set(starts)) == 1, starts  # one t0 for the whole swarm


def check_no_leftovers(run: StackRun) -> None:
    assert run.leftovers == {"containers": [], "networks": [], "volumes": []}, run.leftovers


def check_files(run: StackRun) -> None:
    mcap = run.results / f"{SCENARIO}.mcap"
    assert mcap.is_file() and mcap.stat().st_size > 10_000
    figures = sorted(p.name for p in run.results.glob("*.png"))
    assert len(figures) >= 2, figures
    for png in run.results.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert png.stat().st_uid == os.getuid()  # the monitor wrote them as TETHER_UID


def test_stack_meets(plain):
    check_run(plain)


def test_stack_writes_recording_and_figures(plain):
    check_files(plain)


def test_every_container_stops(plain):
    check_stopped(plain)


def test_logs_are_json_lines_naming_the_robot(plain):
    check_logs(plain)
    # Without the overlay the fault layer drops nothing. States arrive as datagrams from the
    # other robots' containers (compose-node.sh: TETHER_DATAGRAM_PORT), none unresolved or refused.
    for robot in AGENTS:
        stopped = stopped_event(plain, robot)
        assert stopped["states_received"] > 0 and not stopped["injected_drops"].get("drop"), stopped
        datagrams = stopped.get("datagrams", {})
        assert datagrams.get("received", 0) >= stopped["states_received"] > 0, stopped
        assert datagrams.get("sent", 0) > 0 and not datagrams.get("unresolved") and not datagrams.get("send_failed"), stopped
        assert not datagrams.get("malformed") and not stopped["rejected"], stopped


def test_no_leftovers(plain):
    check_no_leftovers(plain)


def test_faults_overlay_30_percent_loss_no_broken_link(faulty):
    result = check_run(faulty)
    check_stopped(faulty)
    check_no_leftovers(faulty)
    check_logs(faulty)
    # The loss happened: every agent's fault layer dropped about 30 % of the states it received.
    # (states_received counts what passed the fault layer.)
    arrived = dropped = 0
    for robot in AGENTS:
        stopped = stopped_event(faulty, robot)
        arrived += stopped["states_received"] + stopped["injected_drops"].get("drop", 0)
        dropped += stopped["injected_drops"].get("drop", 0)
    print(f"faults: {dropped} of {arrived} arriving states dropped, rendezvous {result['rendezvous_time_s']} s")
    assert arrived > 1000 and 0.25 < dropped / arrived < 0.35, (dropped, arrived)


def stopped_event(run: StackRun, robot: str) -> dict:
    events = [json.loads(line) for line in parse_logs(run.logs)[robot] if '"event":"stopped"' in line]
    assert events, f"{robot} logged no stopped event"
    return events[-1]
