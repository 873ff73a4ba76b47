"""deploy/robots/*.toml: example robot configs (README "Deploy to a robot").

- every file loads with agent.config.load_agent_config, names itself (id = file name) and
  gives its HAL backend only options the backend accepts;
- p3dx-01.toml is a P3DX-like base on socketcan with ODrive drives, TLS to the router;
- the same config with the CAN bus swapped for udp_multicast (simulated drives from
  `tether drives`) and a loopback router: the agent starts, opens the drives, joins the
  router (an observer sees its liveliness token) and stops cleanly on SIGTERM.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.config import load_agent_config
from sim.lab.swarmlab import wait_for
from sim.processes import free_ports, free_udp_port, read_events, stop_process

REPO = Path(__file__).resolve().parents[1]
ROBOTS = sorted((REPO / "deploy" / "robots").glob("*.toml"))
P3DX = REPO / "deploy" / "robots" / "p3dx-01.toml"


def test_there_is_an_example_robot():
    assert P3DX in ROBOTS


@pytest.mark.parametrize("path", ROBOTS, ids=lambda p: p.name)
def test_robot_config_loads(path):
    from agent.hal.registry import resolve_backend

    config = load_agent_config(path)
    assert config.id == path.stem
    accepted = resolve_backend(config.hal.backend).options_model.model_fields
    unknown = set(config.hal.options) - set(accepted)
    assert not unknown, f"{path.name}: options the backend does not take: {unknown}"
    assert config.time_scale == 1.0 and config.t0 == 0.0  # a real robot runs on the wall clock


def test_p3dx_on_socketcan_with_odrives_and_tls():
    config = load_agent_config(P3DX)
    assert config.hal.backend == "can-odrive"
    options = config.hal.options
    assert options["interface"] == "socketcan" and options["channel"] == "can0"
    assert options["left_node_id"] != options["right_node_id"]
    assert config.swarm_params.robot_radius == 0.25  # P3-DX body radius (agent/hal/p3dx.toml)
    assert config.controller.guard is True
    transport = config.transport
    assert transport.multicast_scouting is False
    assert all(e.startswith("tls/") for e in transport.connect)
    tls = transport.tls
    assert tls is not None and tls.enable_mtls is True
    # make-certs.sh names: ca.crt, <id>.crt, <id>.key under /etc/tether/certs
    assert str(tls.root_ca_certificate) == "/etc/tether/certs/ca.crt"
    assert str(tls.connect_certificate) == f"/etc/tether/certs/{config.id}.crt"
    assert str(tls.connect_private_key) == f"/etc/tether/certs/{config.id}.key"


@pytest.mark.integration
def test_p3dx_config_runs_with_simulated_drives(tmp_path):
    """The robot config with only the bus and the endpoints changed (no CAN, no TLS here)."""
    bus_port, router_port = free_udp_port(), free_ports(1)[0]
    group = f"239.74.{os.getpid() % 250}.{bus_port % 250}"
    text = P3DX.read_text()
    text = re.sub(r'^interface = "socketcan".*$', 'interface = "udp_multicast"', text, flags=re.M)
    text = re.sub(r'^channel = "can0".*$', f'channel = "{group}"\nbus_options = {{ port = {bus_port} }}',
                  text, flags=re.M)
    text = text.replace('connect = ["tls/router.fleet.lan:7448"]', f'connect = ["tcp/127.0.0.1:{router_port}"]')
    text = text.replace('listen = ["tls/0.0.0.0:7448"]', "listen = []")
    text = text.split("[transport.tls]")[0]
    # Keys and roster of this test's fleet instead of /etc/tether's; no ACL (it needs TLS).
    from agent.identity import make_fleet

    fleet = make_fleet(tmp_path / "keys", ["p3dx-01"])
    text = re.sub(r'^access_control = .*$', "", text, flags=re.M)
    text = text.replace('key = "/etc/tether/keys/p3dx-01.key"', f'key = "{fleet.key("p3dx-01")}"')
    text = text.replace('roster = "/etc/tether/roster.toml"', f'roster = "{fleet.roster}"')
    swarm = f"deploytest{os.getpid()}"
    text = text.replace('swarm = "yard"', f'swarm = "{swarm}"')
    config = tmp_path / "p3dx-01.toml"
    config.write_text(text)
    assert load_agent_config(config).hal.options["interface"] == "udp_multicast"

    tether = [sys.executable, "-m", "agent.cli"]
    procs: list[subprocess.Popen] = []

    def start(name: str, *args: str) -> tuple[subprocess.Popen, Path]:
        log = tmp_path / f"{name}.log"
        proc = subprocess.Popen([*tether, *args], stdout=log.open("wb"), stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, cwd=tmp_path)
        procs.append(proc)
        return proc, log

    try:
        start("router", "router", "--listen", f"tcp/127.0.0.1:{router_port}", "--no-multicast-scouting")
        start("drives", "drives", "--interface", "udp_multicast", "--channel", group,
              "--bus-option", f"port={bus_port}", "--nodes", "0,1")
        time.sleep(1.0)
        agent, agent_log = start("agent", "agent", "--config", str(config))
        wait_for(lambda: any(e["event"] == "start" for e in read_events(agent_log)), 30, "the agent's start",
                 agent_log.read_text)
        opened = [e for e in read_events(agent_log) if e["event"] == "hal_open"]
        assert opened and opened[0]["ok"] is True and opened[0]["backend"] == "can-odrive", opened
        assert all(e["robot"] == "p3dx-01" for e in read_events(agent_log))
        # An observer on the router sees the robot's liveliness token.
        monitor, monitor_log = start("monitor", "monitor", "--swarm", swarm, "--connect",
                                     f"tcp/127.0.0.1:{router_port}", "--quiet", "--roster", str(fleet.roster))
        wait_for(lambda: '"event":"robot_alive"' in monitor_log.read_text(), 20, "the monitor hearing the robot",
                 monitor_log.read_text)
        assert agent.poll() is None
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(10) == 0
        stopped = [e for e in read_events(agent_log) if e["event"] == "stopped"]
        assert stopped and stopped[0]["hal_fault_ticks"] == 0, read_events(agent_log)[-3:]
    finally:
        for proc in reversed(procs):
            stop_process(proc, 10.0)
