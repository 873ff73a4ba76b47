"""Which drive simulators `tether launch` starts for can-odrive robots (sim/launch.py
``plan_drives``), and which settings it refuses before starting anything; the launches
themselves run in
tests/test_integration_launch.py and tests/test_integration_hal.py."""
from __future__ import annotations

from pathlib import Path

import pytest

from agent.errors import InputError
from agent.scenario import load_scenario
from sim.launch import LaunchSettings, check_settings, plan_drives

ROOT = Path(__file__).resolve().parents[1]
CAN_SCENARIO = ROOT / "scenarios" / "paper3-p3dx-can.toml"


def scenario_with_bus(tmp_path: Path, hal_options: str):
    text = CAN_SCENARIO.read_text()
    start = text.index("hal_options = {")
    end = text.index("\n", start)
    path = tmp_path / "can.toml"
    path.write_text(text[:start] + f"hal_options = {{ {hal_options} }}" + text[end:])
    return load_scenario(path)


def test_launched_drives_answer_on_the_robots_bus_with_its_node_ids(tmp_path):
    scenario = scenario_with_bus(tmp_path, 'interface = "udp_multicast", channel = "239.74.163.2", '
                                           'left_node_id = 4, right_node_id = 5')
    (plan,) = plan_drives(scenario, start_drives=True)
    assert plan.robot == "p1"
    argv = plan.drives_argv
    assert argv[argv.index("--interface") + 1] == "udp_multicast"
    assert argv[argv.index("--channel") + 1] == "239.74.163.2"
    assert argv[argv.index("--nodes") + 1] == "4,5"
    # a free port, given to both the drives and the agent
    port = argv[argv.index("--bus-option") + 1]
    assert port.startswith("port=") and plan.agent_argv == ["--hal-option", f"bus_options.{port}"]


def test_no_drives_starts_none_and_keeps_an_explicit_port(tmp_path):
    scenario = scenario_with_bus(tmp_path, 'interface = "udp_multicast", channel = "239.74.163.2", '
                                           'bus_options = { port = 43291 }')
    (plan,) = plan_drives(scenario, start_drives=False)
    assert plan.drives_argv == [] and plan.agent_argv == []


def test_no_drives_on_udp_multicast_without_a_port_is_refused_naming_the_robot(tmp_path):
    scenario = scenario_with_bus(tmp_path, 'interface = "udp_multicast", channel = "239.74.163.2"')
    with pytest.raises(InputError, match=r"robots\[0\] \(p1\): --no-drives needs an explicit"):
        plan_drives(scenario, start_drives=False)


def test_a_virtual_bus_cannot_reach_launched_drives(tmp_path):
    scenario = scenario_with_bus(tmp_path, 'interface = "virtual", channel = "bus0"')
    with pytest.raises(InputError, match="virtual"):
        plan_drives(scenario, start_drives=True)


def test_settings_are_checked_before_anything_starts():
    scenario = load_scenario(ROOT / "scenarios" / "paper3.toml")
    check_settings(scenario, LaunchSettings(drop=0.3, time_scale=4.0))  # a simulated swarm: fine
    with pytest.raises(InputError, match=r"--drop: must be in \[0, 1\), got 1.0"):
        check_settings(scenario, LaunchSettings(drop=1.0))
    with pytest.raises(InputError, match=r"--time-scale: must be in \(0, 100\]"):
        check_settings(scenario, LaunchSettings(time_scale=0.0))
    with pytest.raises(InputError, match=r"hardware backends \(p1\) run in real time"):
        check_settings(load_scenario(CAN_SCENARIO), LaunchSettings(time_scale=2.0))


# ---------------------------------------------------------------- the summary after a launch


def _agents_with_stops(tmp_path: Path, stops: dict[str, dict]) -> list:
    import json

    from sim.processes import Child

    agents = []
    for name, fields in stops.items():
        log = tmp_path / f"{name}.log"
        lines = [{"ts": 1.0, "level": "info", "robot": name, "event": "start", "tick": 0}]
        if fields is not None:
            lines.append({"ts": 2.0, "level": "info", "robot": name, "event": "stopped", "links_broken": 0,
                          "dead_declared": 0, **fields})
        log.write_text("".join(json.dumps(line) + "\n" for line in lines))
        agents.append(Child(name, None, log))
    return agents


def test_a_launch_whose_agents_skipped_ticks_says_the_machine_did_not_keep_up(tmp_path):
    from sim.launch import agent_summaries

    agents = _agents_with_stops(tmp_path, {
        "r1": {"ticks": 900, "skipped_ticks": 100, "gather_misses": 450},
        "r2": {"ticks": 950, "skipped_ticks": 50, "gather_misses": 400},
        "r3": None,  # killed: no stopped line, not counted
    })
    lines = agent_summaries(agents, time_scale=3.0)
    assert lines == ["tether launch: this machine did not keep up at --time-scale 3: 7.5 % of the agents' ticks "
                     "were skipped and 42 % missed a neighbour's state, so the robots decided from older states "
                     "(slower than tether sim); a lower --time-scale gives each tick more time"]


def test_gathers_missed_to_loss_alone_say_nothing_of_the_machine(tmp_path):
    from sim.launch import agent_summaries

    # --drop 0.3: many gathers miss, no tick skipped (and 1 % skipped is within what a busy
    # machine does now and then)
    agents = _agents_with_stops(tmp_path, {
        "r1": {"ticks": 990, "skipped_ticks": 10, "gather_misses": 600, "links_broken": 1},
    })
    assert agent_summaries(agents) == ["agent r1: links broken 1, dead declared 0"]
