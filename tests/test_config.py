"""Robot config files and the config of a simulated agent derived from a scenario."""
from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from agent.cli import build_parser
from agent.commands import agent_config_from_args as build_config
from agent.config import AgentConfig, agent_config_from_scenario, load_agent_config
from agent.errors import InputError
from agent.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "robot-config.example.toml"

MINIMAL = """
id = "r1"
swarm = "yard"
[swarm_params]
comm_range = 4.0
[controller]
law = "paper"
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


def test_example_robot_config_is_valid():
    config = load_agent_config(EXAMPLE)
    assert config.id == "r1" and config.swarm == "yard"
    assert config.transport.connect == ("tcp/10.0.0.1:7447",)
    assert config.transport.datagrams.listen == "0.0.0.0:7450" and len(config.transport.datagrams.peers) == 3
    assert config.controller_settings().guard is True
    centers, radii = config.obstacle_arrays()
    assert centers.shape == (1, 2) and radii.tolist() == [0.5]


def test_minimal_config_takes_the_documented_defaults(tmp_path):
    config = load_agent_config(write(tmp_path, MINIMAL))
    assert config.tick_s == 0.1 and config.gather_fraction == 0.4
    assert config.stale_after_ticks == 5 and config.dead_after_s == 2.0
    assert config.t0 == 0.0 and config.time_scale == 1.0
    assert config.hal.backend == "sim-single-integrator"
    assert config.transport.mode == "peer" and config.transport.multicast_scouting


@pytest.mark.parametrize(
    "text, key",
    [
        (MINIMAL + "colour = 'red'\n", "colour"),
        (MINIMAL.replace('law = "paper"', 'law = "teleport"'), "controller.law"),
        (MINIMAL.replace("comm_range = 4.0", "comm_range = -1.0"), "swarm_params.comm_range"),
        (MINIMAL + "tick_s = 0\n", "tick_s"),
        (MINIMAL + "gather_fraction = 1.5\n", "gather_fraction"),
        (MINIMAL.replace('id = "r1"', 'id = "r/1"'), "id"),
        (MINIMAL + "[transport]\nconnect = ['localhost']\n", "transport.connect"),
        (MINIMAL + "[transport.datagrams]\nlisten = '0.0.0.0'\n", "transport.datagrams.listen"),
        (MINIMAL + "[transport.datagrams]\nlisten = '0.0.0.0:1'\npeers = ['a:1', 'a:1']\n", "transport.datagrams.peers"),
        (MINIMAL + "[transport.datagrams]\npeers = ['a:1']\n", "transport.datagrams.listen"),
        (MINIMAL + "[hal]\nbackend = 'warp-drive'\n", "hal.backend"),
        (MINIMAL.replace('swarm = "yard"\n', ""), "swarm"),
    ],
)
def test_bad_config_names_file_and_key(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(InputError) as error:
        load_agent_config(path)
    message = str(error.value)
    assert str(path) in message and key in message


def test_unreadable_and_invalid_toml_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="no such robot config"):
        load_agent_config(tmp_path / "missing.toml")
    with pytest.raises(InputError, match="not valid TOML"):
        load_agent_config(write(tmp_path, "id = "))


def test_scenario_agent_takes_everything_from_the_scenario():
    scenario = load_scenario(ROOT / "scenarios" / "paper9.toml")
    config = agent_config_from_scenario(scenario, "r5", t0=123.0, time_scale=4.0)
    assert config.swarm == "paper9"  # the scenario's name by default
    assert config.hal.options["initial_pose"] == [0.0, 0.0, 0.0]  # a point robot: q_i is the robot
    assert config.tick_s == scenario.sim.dt and config.t0 == 123.0 and config.tick_wall_s == pytest.approx(0.025)
    settings = config.controller_settings()
    assert settings == scenario.controller_settings()
    assert len(config.obstacles) == 2
    assert config.transport.multicast_scouting and config.transport.faults.drop_probability == 0.0


def test_scenario_agent_overrides():
    scenario = load_scenario(ROOT / "scenarios" / "paper3.toml")
    config = agent_config_from_scenario(scenario, "p2", swarm="run-7", drop=0.3, listen=("tcp/127.0.0.1:7001",),
                                        connect=("tcp/127.0.0.1:7002",), start_position=(1.0, 2.0))
    assert config.swarm == "run-7"
    assert config.transport.faults.drop_probability == 0.3
    assert not config.transport.multicast_scouting  # explicit endpoints: no scouting
    assert config.hal.options["initial_pose"] == [1.0, 2.0, 0.0]
    # each robot's fault layer has its own seed
    other = agent_config_from_scenario(scenario, "p3", drop=0.3)
    assert other.transport.faults.seed != config.transport.faults.seed


def test_unknown_robot_id_is_an_input_error():
    scenario = load_scenario(ROOT / "scenarios" / "paper3.toml")
    with pytest.raises(InputError, match="no robot with id 'p9'"):
        agent_config_from_scenario(scenario, "p9")


def parse(argv: list[str]) -> argparse.Namespace:
    return build_parser().parse_args(["agent", *argv])


def test_cli_builds_scenario_and_file_configs(tmp_path):
    config = build_config(parse(["--scenario", str(ROOT / "scenarios/paper3.toml"), "--id", "p1",
                                 "--swarm", "s1", "--t0", "5", "--time-scale", "2", "--drop", "0.1"]))
    assert (config.id, config.swarm, config.t0, config.time_scale) == ("p1", "s1", 5.0, 2.0)
    assert config.transport.faults.drop_probability == 0.1
    path = write(tmp_path, MINIMAL)
    config = build_config(parse(["--config", str(path), "--swarm", "other", "--connect", "tcp/127.0.0.1:7447"]))
    assert config.swarm == "other" and config.transport.connect == ("tcp/127.0.0.1:7447",)
    with pytest.raises(InputError, match="--id"):
        build_config(parse(["--scenario", str(ROOT / "scenarios/paper3.toml")]))


def test_cli_zenoh_options_override_a_robot_config_and_are_validated(tmp_path):
    path = write(tmp_path, MINIMAL + "[transport]\nconnect = ['tcp/10.0.0.1:7447']\nlease_s = 5.0\n")
    config = build_config(parse(["--config", str(path), "--connect", "tcp/127.0.0.1:1", "tcp/127.0.0.1:2",
                                 "--mode", "client", "--no-multicast-scouting", "--drop", "0.2"]))
    assert config.transport.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2")
    assert config.transport.mode == "client" and not config.transport.multicast_scouting
    assert config.transport.lease_s == 5.0  # the file's, not given on the command line
    assert config.transport.faults.drop_probability == 0.2
    with pytest.raises(InputError, match=r"robot\.toml: transport\.connect: endpoint 'nonsense'"):
        build_config(parse(["--config", str(path), "--connect", "nonsense"]))


def test_cli_scenario_robot_takes_every_zenoh_option():
    config = build_config(parse(["--scenario", str(ROOT / "scenarios/paper3.toml"), "--id", "p2",
                                 "--listen", "tcp/127.0.0.1:7001", "--connect", "tcp/127.0.0.1:7002",
                                 "--connect", "tcp/127.0.0.1:7003", "--lease", "2.5",
                                 "--zenoh-config", "deploy/router.json5"]))
    assert config.transport.listen == ("tcp/127.0.0.1:7001",)
    assert config.transport.connect == ("tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003")
    assert not config.transport.multicast_scouting  # explicit endpoints: no scouting
    assert config.transport.lease_s == 2.5 and config.transport.config_file == Path("deploy/router.json5")
    scouting = build_config(parse(["--scenario", str(ROOT / "scenarios/paper3.toml"), "--id", "p2",
                                   "--connect", "tcp/127.0.0.1:7002", "--multicast-scouting"]))
    assert scouting.transport.multicast_scouting


def test_cli_hal_options_reach_into_tables():
    config = build_config(parse(["--scenario", str(ROOT / "scenarios/paper3-p3dx-can.toml"), "--id", "p1",
                                 "--hal-option", "bus_options.port=43200", "--hal-option", "bitrate=500000"]))
    assert config.hal.options["bus_options"]["port"] == 43200
    assert config.hal.options["bitrate"] == 500000
    with pytest.raises(InputError, match="--hal-option: expected KEY=VALUE"):
        build_config(parse(["--scenario", str(ROOT / "scenarios/paper3.toml"), "--id", "p1", "--hal-option", "a."]))


def test_scenario_and_robot_config_share_one_model_per_section():
    from agent.scenario import Scenario
    from agent.schema import ControllerParameters, ObstacleDisk, SwarmParameters

    robot, scene = AgentConfig.model_fields, Scenario.model_fields
    assert robot["controller"].annotation is scene["controller"].annotation is ControllerParameters
    assert robot["obstacles"].annotation == scene["obstacles"].annotation == list[ObstacleDisk]
    assert robot["swarm_params"].annotation is SwarmParameters
    assert issubclass(scene["swarm"].annotation, SwarmParameters)
    # what the scenario's [swarm] adds is its agreement radius alone
    assert set(scene["swarm"].annotation.model_fields) - set(SwarmParameters.model_fields) == {"rendezvous_radius"}


def test_scenario_robot_config_keeps_every_swarm_and_controller_value():
    scenario = load_scenario(ROOT / "scenarios" / "paper9.toml")
    config = agent_config_from_scenario(scenario, "r1")
    assert config.controller == scenario.controller
    assert config.swarm_params.model_dump() == {
        key: value for key, value in scenario.swarm.model_dump().items() if key != "rendezvous_radius"}
    assert config.obstacles == scenario.obstacles
