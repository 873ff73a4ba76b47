"""Exit status of `tether sim`, `tether launch` and `tether monitor` for each case
(agent/cli.py): 0 the swarm met with no broken link, 1 it did not (result JSON still
written), 2 bad input, 3 the run itself failed (an agent died, a timeout, a crash, a missing
optional dependency); `tether --version`; the version in every process's start log.

Real processes (`python -m agent.cli ...`) except where a failure cannot be caused from
outside (a crash inside the simulator, a module that is installed here): those call
``agent.cli.main`` in this process with the one piece swapped.
"""
from __future__ import annotations

import importlib
import json
import logging
import signal
import subprocess
import sys
import time
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

import agent.cli
from agent.messages import StateMessage, TruthMessage, encode_state, encode_truth
from agent.scenario import parse_scenario
from agent.transport import state_key, truth_key
from sim.monitor import SwarmMonitor, exit_status
from sim.processes import free_ports, read_events

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def tether(*args: str, cwd: Path = ROOT, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agent.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def short_paper3(tmp_path: Path, duration_s: float) -> Path:
    """paper3 (meets after about 26 s) cut to ``duration_s`` of robot time."""
    path = tmp_path / "paper3-short.toml"
    text = (SCENARIOS / "paper3.toml").read_text()
    data = tomllib.loads(text)
    assert data["sim"]["duration"] > duration_s
    path.write_text(text.replace(f"duration = {data['sim']['duration']}", f"duration = {duration_s}"))
    assert tomllib.loads(path.read_text())["sim"]["duration"] == duration_s
    return path


# ------------------------------------------------------------------ --version


def test_version_prints_the_installed_version_and_exits_0():
    completed = tether("--version")
    assert completed.returncode == 0, completed.stderr
    line = completed.stdout.strip()
    assert line.startswith(f"tether {metadata.version('tether')} (zenoh {metadata.version('eclipse-zenoh')}, Python ")
    assert completed.stdout.count("\n") == 1


# ------------------------------------------------------------------ tether sim


def test_sim_exits_0_when_the_swarm_meets(tmp_path):
    out = tmp_path / "r.json"
    completed = tether("sim", "paper3", "--quiet", "--json", str(out))  # a packaged scenario, by name
    assert completed.returncode == 0, completed.stderr
    result = json.loads(out.read_text())
    assert result["converged"] and result["links_broken"] == 0


def test_sim_exits_1_when_the_swarm_does_not_meet_and_still_writes_the_result(tmp_path):
    out = tmp_path / "r.json"
    completed = tether("sim", str(short_paper3(tmp_path, 5.0)), "--quiet", "--json", str(out))
    assert completed.returncode == 1, completed.stderr
    assert json.loads(out.read_text())["converged"] is False


@pytest.mark.parametrize("args", [("sim", "scenarios/absent.toml"), ("sim", "no-such-scenario"),
                                  ("launch", "paper3", "--drop", "2"), ("launch", "paper3", "--cpu-latency-us", "-1"),
                                  ("launch", "paper3", "--router", "--multicast"),
                                  ("monitor", "--swarm", "s", "--foxglove", "70000"),
                                  # what argparse refuses: one line too, not its usage block
                                  ("launch", "paper3", "--no-such-flag"), ("sim",), ("frobnicate",),
                                  ("launch", "paper3", "--time-scale", "fast"), ("estop", "--swarm")])
def test_bad_input_exits_2_with_one_line(args):
    completed = tether(*args)
    assert completed.returncode == 2, completed.stderr
    lines = completed.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tether"), completed.stderr


@pytest.mark.parametrize("value", ["-5", "1000001"])
def test_an_absurd_cpu_latency_request_exits_2_naming_the_option_and_range(value):
    completed = tether("agent", "--scenario", "paper3", "--id", "p1", "--insecure", "--cpu-latency-us", value, "--ticks", "1")
    assert completed.returncode == 2, completed.stderr
    assert completed.stderr.strip().splitlines() == [
        f"tether agent: --cpu-latency-us: cpu_latency_us: must be in [0, 1000000] us, got {value}"]


def test_a_crash_inside_a_command_exits_3_not_1(monkeypatch, tmp_path, capsys):
    import sim.runner

    def crash(*_args, **_kwargs):
        raise RuntimeError("integrator blew up")

    monkeypatch.setattr(sim.runner, "simulate", crash)
    assert agent.cli.main(["sim", str(SCENARIOS / "paper3.toml"), "--quiet"]) == 3
    assert capsys.readouterr().err.splitlines()[-1] == "tether sim: failed: RuntimeError: integrator blew up"


def test_a_missing_optional_dependency_names_the_extra_and_exits_3(monkeypatch, capsys):
    real = importlib.import_module

    def without_scipy(name, *args, **kwargs):
        if name == "sim.commands":
            raise ModuleNotFoundError("No module named 'scipy'", name="scipy")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(agent.cli.importlib, "import_module", without_scipy)
    assert agent.cli.main(["sim", str(SCENARIOS / "paper3.toml")]) == 3
    err = capsys.readouterr().err
    assert err == "tether sim: needs scipy, which is not installed: pip install 'tether[sim]'\n"


# ------------------------------------------------------------------ tether launch


@pytest.mark.integration
@pytest.mark.swarm
def test_launch_exits_0_when_the_swarm_meets(tmp_path):
    out = tmp_path / "r.json"
    completed = tether("launch", "paper3", "--time-scale", "3", "--quiet", "--json", str(out))
    assert completed.returncode == 0, completed.stderr[-2000:]
    assert json.loads(out.read_text())["converged"] is True


@pytest.mark.integration
@pytest.mark.swarm
def test_launch_exits_1_when_the_swarm_does_not_meet_and_still_writes_the_result(tmp_path):
    out = tmp_path / "r.json"
    completed = tether("launch", str(short_paper3(tmp_path, 4.0)), "--time-scale", "2", "--quiet", "--json", str(out))
    assert completed.returncode == 1, completed.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["converged"] is False and result["steps"] > 0


@pytest.mark.integration
@pytest.mark.swarm
def test_launch_exits_3_on_timeout_and_still_writes_the_result(tmp_path):
    out = tmp_path / "r.json"
    completed = tether("launch", "paper3", "--timeout", "6", "--startup", "3", "--quiet", "--json", str(out))
    assert completed.returncode == 3, completed.stderr[-2000:]
    assert completed.stderr.strip().splitlines()[-1].startswith("tether launch: timed out after 6 s")
    assert json.loads(out.read_text())["converged"] is False


@pytest.mark.integration
@pytest.mark.swarm
def test_launch_exits_3_when_an_agent_dies(tmp_path):
    """SIGKILL of one agent process mid-run (found among the launcher's children by its
    robot id): the launcher stops the rest and exits 3."""
    import psutil

    logs = tmp_path / "logs"
    process = subprocess.Popen([sys.executable, "-m", "agent.cli", "launch", "paper3", "--quiet",
                                "--log-dir", str(logs), "--json", str(tmp_path / "r.json")],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not any(e.get("event") == "start" for e in read_events(logs / "p2.log")):
            assert time.monotonic() < deadline and process.poll() is None, "p2 never started"
            time.sleep(0.2)
        victim = next(child for child in psutil.Process(process.pid).children(recursive=True)
                      if "--id" in child.cmdline() and child.cmdline()[child.cmdline().index("--id") + 1] == "p2")
        victim.send_signal(signal.SIGKILL)
        _, stderr = process.communicate(timeout=90)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(30)
    assert process.returncode == 3, stderr[-2000:]
    assert "p2 exited early" in stderr.strip().splitlines()[-1]


# ------------------------------------------------------------------ tether monitor


PAIR = """
name = "pair"
[swarm]
comm_range = 4.05
hysteresis = 0.05
rendezvous_radius = 0.1
[controller]
law = "consensus"
[sim]
dt = 0.1
duration = 60.0
[[robots]]
id = "a"
position = [0.0, 0.0]
[[robots]]
id = "b"
position = [2.0, 0.0]
"""


def fed_monitor(separations: list[float]) -> SwarmMonitor:
    """A monitor of the pair that heard both robots' states and truths, tick by tick, at these
    separations [m] (both listing the link)."""
    scenario = parse_scenario(tomllib.loads(PAIR), "pair.toml")
    monitor = SwarmMonitor("pair", scenario, t0=0.0, dead_after_s=2.0, logger=logging.getLogger("test-exit"))
    for tick, separation in enumerate(separations):
        for robot, x in (("a", 0.0), ("b", separation)):
            other = "b" if robot == "a" else "a"
            state = StateMessage(id=robot, seq=tick, tick=tick, t=tick * 0.1, pos=(x, 0.0), heading=0.0,
                                 vel=(0.0, 0.0), links=(other,))
            monitor.ingest("state", state_key("pair", robot), encode_state(state), tick * 0.1)
            monitor.ingest("truth", truth_key("pair", robot), encode_truth(TruthMessage(id=robot, t=tick * 0.1,
                                                                                          pos=(x, 0.0), heading=0.0)),
                           tick * 0.1)
        monitor.update(tick * 0.1)
    return monitor


def test_monitor_status_0_met_1_not_met_or_link_broken_3_robot_dead():
    assert exit_status(fed_monitor([2.0] * 5 + [0.05] * 3))[0] == 0
    assert exit_status(fed_monitor([2.0] * 8))[0] == 1  # never within the rendezvous radius
    broken = fed_monitor([2.0, 3.0, 4.2, 0.05, 0.05, 0.05])  # met, but the link reached r on the way
    assert broken.metrics.converged and exit_status(broken)[0] == 1
    dead = fed_monitor([2.0] * 5)  # then b falls silent, its token gone; a goes on
    dead.ingest("alive", "tether/pair/robot/b/alive", b"", 1.0, put=False)
    state = StateMessage(id="a", seq=99, tick=99, t=9.9, pos=(0.0, 0.0), heading=0.0, vel=(0.0, 0.0), links=())
    dead.ingest("state", state_key("pair", "a"), encode_state(state), 9.9)
    dead.update(10.0)
    assert exit_status(dead) == (3, "robot(s) b died")


def test_a_monitor_that_saw_no_tick_of_its_scenario_exits_3(tmp_path):
    port = free_ports(1)[0]
    process = subprocess.Popen([sys.executable, "-m", "agent.cli", "monitor", "--swarm", "nobody-here", "--insecure",
                                "--scenario", "paper3", "--no-multicast-scouting", "--listen", f"tcp/127.0.0.1:{port}",
                                "--json", str(tmp_path / "r.json")],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=30)
    assert process.returncode == 3, stderr
    stopped = [json.loads(line) for line in stderr.splitlines() if '"monitor_stopped"' in line][-1]
    assert stopped["status"] == 3 and stopped["reason"] == "no tick of the swarm observed"
    ready = [json.loads(line) for line in stderr.splitlines() if '"monitor_ready"' in line][-1]
    assert ready["version"] == metadata.version("tether")


def test_a_monitor_without_scenario_exits_0_when_stopped():
    port = free_ports(1)[0]
    process = subprocess.Popen([sys.executable, "-m", "agent.cli", "monitor", "--swarm", "nobody-here", "--insecure",
                                "--no-multicast-scouting", "--listen", f"tcp/127.0.0.1:{port}"],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=30)
    assert process.returncode == 0, stderr


# ------------------------------------------------------------------ versions in start logs


def test_agent_and_router_start_logs_name_the_version(tmp_path):
    version = metadata.version("tether")
    agent_run = tether("agent", "--scenario", "paper3", "--id", "p1", "--ticks", "3", "--insecure",
                       "--no-multicast-scouting", "--listen", f"tcp/127.0.0.1:{free_ports(1)[0]}", timeout=60)
    assert agent_run.returncode == 0, agent_run.stderr
    start = [json.loads(line) for line in agent_run.stderr.splitlines() if '"event":"start"' in line]
    assert start and start[0]["version"] == version
    router = subprocess.Popen([sys.executable, "-m", "agent.cli", "router", "--listen",
                               f"tcp/127.0.0.1:{free_ports(1)[0]}", "--no-multicast-scouting"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        line = router.stdout.readline()
        while '"listening"' not in line and time.monotonic() < deadline:
            line = router.stdout.readline()
    finally:
        router.send_signal(signal.SIGTERM)
        router.communicate(timeout=30)
    assert json.loads(line)["version"] == version
