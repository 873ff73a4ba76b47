"""The `tether` command line (agent/cli.py): every subcommand's options in one parser, one
set of Zenoh options for every command, and the robot's resources released on every path."""
from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

import agent.hal.registry as hal_registry
import agent.robot
from agent.cli import SUBCOMMANDS, build_parser, transport_config, zenoh_options
from agent.config import load_agent_config
from agent.errors import InputError
from agent.options import parse_key_values, parse_value, with_dotted_options

ROOT = Path(__file__).resolve().parents[1]
ROBOT = """
id = "r1"
swarm = "yard"
[swarm_params]
comm_range = 4.0
[controller]
law = "paper"
[trust]
insecure = true
"""


def test_help_imports_no_command_module():
    code = ("import sys, agent.cli; agent.cli.build_parser().format_help(); "
            "print(sorted(m for m in ('zenoh', 'numpy', 'pydantic', 'rich', 'can', 'agent.commands', 'sim.commands')"
            " if m in sys.modules))")
    completed = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.strip() == "[]"


def test_every_subcommand_names_a_function_and_parses_its_help():
    for name, (target, _help, _options) in SUBCOMMANDS.items():
        module, _, function = target.partition(":")
        assert module in ("agent.commands", "sim.commands", "sim.monitor") and function, name
        with pytest.raises(SystemExit) as done:
            build_parser().parse_args([name, "--help"])
        assert done.value.code == 0


@pytest.mark.parametrize("command", [["agent", "--scenario", "s.toml"], ["monitor", "--swarm", "s"],
                                     ["estop", "--swarm", "s"], ["router"]])
def test_connect_and_listen_take_both_the_repeated_and_the_list_form(command):
    repeated = build_parser().parse_args([*command, "--connect", "tcp/a:1", "--connect", "tcp/b:2",
                                          "--listen", "tcp/c:3"])
    listed = build_parser().parse_args([*command, "--connect", "tcp/a:1", "tcp/b:2", "--listen", "tcp/c:3"])
    assert repeated.connect == listed.connect == ["tcp/a:1", "tcp/b:2"]
    assert zenoh_options(repeated) == zenoh_options(listed) == {
        "connect": ("tcp/a:1", "tcp/b:2"), "listen": ("tcp/c:3",)}


def test_zenoh_options_are_only_those_given_and_override_the_defaults():
    args = build_parser().parse_args(["estop", "--swarm", "s", "--no-multicast-scouting", "--lease", "3"])
    assert zenoh_options(args) == {"multicast_scouting": False, "lease_s": 3.0}
    config = transport_config(args, mode="client", multicast_scouting=True)
    assert config.mode == "client" and not config.multicast_scouting and config.lease_s == 3.0
    router = build_parser().parse_args(["router", "--config", "deploy/router.json5"])
    assert transport_config(router, mode="router").config_file == Path("deploy/router.json5")


def test_a_bad_zenoh_option_is_named_by_its_flag():
    args = build_parser().parse_args(["estop", "--swarm", "s", "--connect", "tcp/a:1", "nonsense", "--lease", "0"])
    with pytest.raises(InputError) as error:
        transport_config(args)
    lines = str(error.value).splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("--connect: endpoint 'nonsense'")
    assert lines[1].startswith("--lease: ")


@pytest.mark.parametrize("flags, message", [
    (["--datagram-peers", "127.0.0.1:9"], "--datagram-peers needs --datagram-listen HOST:PORT"),
    (["--datagram-listen", "127.0.0.1"], "--datagram-listen: datagram address '127.0.0.1' is not of the form HOST:PORT"),
    (["--datagram-listen", "0.0.0.0:1", "--datagram-peers", "p2:99999"],
     "--datagram-peers: datagram address 'p2:99999': port must be in [0, 65535], got 99999"),
])
def test_bad_datagram_flags_fail_with_one_line_naming_the_flag(flags, message):
    completed = subprocess.run([sys.executable, "-m", "agent.cli", "agent", "--scenario", "scenarios/paper3.toml",
                                "--id", "p1", "--insecure", *flags], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert completed.returncode == 2, completed.stderr
    assert completed.stderr.startswith("tether agent: ") and completed.stderr.count("\n") == 1, completed.stderr
    assert message in completed.stderr, completed.stderr


def test_key_value_options():
    assert [parse_value(text) for text in ("7", "0.5", "TRUE", "false", "can0")] == [7, 0.5, True, False, "can0"]
    assert parse_key_values(["port=43113", "fd=true"], "--bus-option") == {"port": 43113, "fd": True}
    with pytest.raises(InputError, match="--bus-option: expected KEY=VALUE, got 'port'"):
        parse_key_values(["port"], "--bus-option")
    options = {"channel": "x", "bus_options": {"port": 1}}
    updated = with_dotted_options(options, ["bus_options.port=2", "bus_options.ttl=3"], "--hal-option")
    assert updated == {"channel": "x", "bus_options": {"port": 2, "ttl": 3}}
    assert options["bus_options"] == {"port": 1}  # a copy
    with pytest.raises(InputError, match="channel is not a table"):
        with_dotted_options(options, ["channel.x=1"], "--hal-option")


def test_robot_hal_is_closed_when_the_transport_cannot_open(tmp_path, monkeypatch):
    opened = []
    real_open_hal = hal_registry.open_hal

    def recording_open_hal(name, **options):
        hal = real_open_hal(name, **options)
        opened.append(hal)
        return hal

    monkeypatch.setattr(hal_registry, "open_hal", recording_open_hal)
    path = tmp_path / "robot.toml"
    path.write_text(ROBOT + f"[transport]\nconfig_file = '{tmp_path / 'absent.json5'}'\n")
    with pytest.raises(InputError, match="transport: .*absent.json5"):
        agent.robot.run_robot(load_agent_config(path), logging.getLogger("test_cli"))
    assert len(opened) == 1 and not opened[0].is_open


def test_robot_resources_close_in_order_when_the_runtime_fails(tmp_path, monkeypatch):
    calls = []

    class Hal:
        def health(self):
            return SimpleNamespace(ok=True, reason="")

        def stop(self):
            calls.append("hal.stop")

        def close(self):
            calls.append("hal.close")

    class Transport:
        def __init__(self, *args, **kwargs):
            pass

        def open(self):
            calls.append("transport.open")

        def close(self):
            calls.append("transport.close")

    def failing_runtime(*args, **kwargs):
        raise RuntimeError("runtime failed")

    monkeypatch.setattr(agent.robot, "open_robot_hal", lambda config: Hal())
    monkeypatch.setattr(agent.robot, "Transport", Transport)
    monkeypatch.setattr(agent.robot, "AgentRuntime", failing_runtime)
    path = tmp_path / "robot.toml"
    path.write_text(ROBOT)
    with pytest.raises(RuntimeError, match="runtime failed"):
        agent.robot.run_robot(load_agent_config(path), logging.getLogger("test_cli"))
    assert calls == ["transport.open", "hal.stop", "transport.close", "hal.close"]


def test_bad_flags_fail_with_one_line_naming_the_flag():
    completed = subprocess.run([sys.executable, "-m", "agent.cli", "estop", "--swarm", "s", "--lease", "-1"],
                               cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert completed.returncode == 2
    assert completed.stderr.startswith("tether estop: --lease: ") and completed.stderr.count("\n") == 1


# ------------------------------------------------------------------ packaged scenarios, --foxglove


def test_a_scenario_argument_is_a_file_or_a_packaged_scenario_name(tmp_path, monkeypatch):
    import argparse

    from agent.cli import packaged_scenarios, scenario_path

    packaged = packaged_scenarios()
    assert {p.name for p in (ROOT / "scenarios").glob("*.toml")} == {path.name for path in packaged.values()}
    assert scenario_path("paper9") == scenario_path("paper9.toml") == packaged["paper9"]
    assert packaged["paper9"].read_bytes() == (ROOT / "scenarios" / "paper9.toml").read_bytes()
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper9.toml").write_text("name = 'mine'\n")
    assert scenario_path("paper9.toml") == Path("paper9.toml")  # a file in the working directory wins
    assert scenario_path("elsewhere/absent.toml") == Path("elsewhere/absent.toml")  # loading reports it
    with pytest.raises(argparse.ArgumentTypeError, match="neither a file nor a packaged scenario .*paper3"):
        scenario_path("paper99")


@pytest.mark.parametrize(("text", "ok"), [("0", True), ("8765", True), ("65535", True), ("65536", False),
                                          ("-1", False), ("http", False)])
def test_foxglove_port_range(text, ok):
    args = ["monitor", "--swarm", "s", "--foxglove", text]
    if ok:
        assert build_parser().parse_args(args).foxglove == int(text)
    else:
        with pytest.raises(SystemExit) as done:
            build_parser().parse_args(args)
        assert done.value.code == 2


# ------------------------------------------------------------------ environment overrides


def test_the_zenoh_override_variable_is_applied_last(monkeypatch):
    from agent.transport import TransportConfig, build_zenoh_config
    from agent.transport.zenoh_config import environment_overrides

    monkeypatch.setenv("TETHER_ZENOH_CONFIG_OVERRIDE",
                       'mode="client";connect/endpoints=["tcp/10.0.0.1:7447","tcp/[::1]:7448"] ; '
                       "scouting/multicast/enabled=false;")
    config = build_zenoh_config(TransportConfig(mode="peer", connect=("tcp/127.0.0.1:1",), multicast_scouting=True))
    assert config.get_json("mode") == '"client"'
    assert config.get_json("connect/endpoints") == '["tcp/10.0.0.1:7447","tcp/[::1]:7448"]'
    assert config.get_json("scouting/multicast/enabled") == "false"
    # ';' inside a string or a list does not split an entry
    assert environment_overrides('a/b="x;y";c=[1;2]') == [("a/b", '"x;y"'), ("c", "[1;2]")]
    with pytest.raises(ValueError, match="TETHER_ZENOH_CONFIG_OVERRIDE: expected KEY=VALUE"):
        environment_overrides("mode")


@pytest.mark.parametrize(("variable", "value", "expected"), [
    ("TETHER_ZENOH_CONFIG_OVERRIDE", "mode=nonsense", "tether estop: TETHER_ZENOH_CONFIG_OVERRIDE: mode=nonsense: "),
    ("TETHER_ZENOH_CONFIG_OVERRIDE", "just-a-word", "tether estop: TETHER_ZENOH_CONFIG_OVERRIDE: expected KEY=VALUE"),
    ("TETHER_ZENOH_CONFIG", "/nonexistent/zenoh.json5",
     "tether estop: TETHER_ZENOH_CONFIG: Zenoh config file /nonexistent/zenoh.json5 does not exist"),
    ("TETHER_LOG_LEVEL", "loud", "tether router: TETHER_LOG_LEVEL: must be one of debug, info, warning, error"),
])
def test_a_malformed_variable_is_one_line_and_status_2(variable, value, expected):
    import os

    command = ["router", "--listen", "tcp/127.0.0.1:0"] if variable == "TETHER_LOG_LEVEL" else \
        ["estop", "--swarm", "s", "--wait", "0", "--repeat-for", "0"]
    completed = subprocess.run([sys.executable, "-m", "agent.cli", *command], cwd=ROOT, capture_output=True, text=True,
                               timeout=60, env={**os.environ, variable: value})
    assert completed.returncode == 2, completed.stderr
    assert completed.stderr.startswith(expected) and completed.stderr.count("\n") == 1, completed.stderr


def test_an_agent_joins_where_the_override_variable_says(tmp_path):
    """A monitor listens on a loopback port; an agent given no endpoint at all, only
    TETHER_ZENOH_CONFIG_OVERRIDE, connects to it (its liveliness token is seen) and logs at
    the level TETHER_LOG_LEVEL says."""
    import json
    import os
    import signal
    import time

    from sim.processes import free_ports

    port = free_ports(1)[0]
    monitor = subprocess.Popen([sys.executable, "-m", "agent.cli", "monitor", "--swarm", "envtest", "--insecure",
                                "--no-multicast-scouting", "--listen", f"tcp/127.0.0.1:{port}"],
                               cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    env = {**os.environ, "TETHER_LOG_LEVEL": "warning", "TETHER_ZENOH_CONFIG_OVERRIDE":
           f'connect/endpoints=["tcp/127.0.0.1:{port}"];listen/endpoints=[];scouting/multicast/enabled=false'}
    try:
        time.sleep(1.0)
        agent = subprocess.run([sys.executable, "-m", "agent.cli", "agent", "--scenario", "paper3", "--id", "p1",
                                "--swarm", "envtest", "--insecure", "--ticks", "20"],
                               cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)
    finally:
        monitor.send_signal(signal.SIGTERM)
        _, monitor_log = monitor.communicate(timeout=30)
    assert agent.returncode == 0, agent.stderr
    levels = {json.loads(line)["level"] for line in agent.stderr.splitlines() if line.startswith("{")}
    assert levels <= {"warning", "error"}, levels  # no info lines: the variable's level
    seen = [json.loads(line) for line in monitor_log.splitlines() if '"robot_alive"' in line]
    assert [event["id"] for event in seen] == ["p1"], monitor_log[-2000:]
