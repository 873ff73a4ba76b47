"""Real agent processes over real Zenoh on loopback (issue 4, done-when lines).

- `tether launch` paper3 (3 processes) and paper9 (9 processes) converge with no link broken,
  also with 30 % of received states dropped, each in under 2 minutes of wall time;
- SIGKILL one agent mid-run: the others never break a link, declare it dead within
  dead_after (+ one lease), the monitor reports it, and the restarted agent rejoins;
- SIGTERM: an agent stops its wheels and exits 0.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from sim.lab.swarmlab import SwarmRun, wait_for
from sim.processes import read_events, stop_process, tether_command

pytestmark = [pytest.mark.integration, pytest.mark.swarm]

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
TETHER = tether_command()
# 2 cores shared by 9 agents + monitor: 3x real time keeps gathers on time (docs/benchmarks.md).
TIME_SCALE = "3"


def launch(tmp_path: Path, scenario: str, *extra: str) -> tuple[dict, float]:
    out = tmp_path / "out.json"
    started = time.monotonic()
    completed = subprocess.run(
        [*TETHER, "launch", str(SCENARIOS / scenario), "--json", str(out), "--time-scale", TIME_SCALE,
         "--quiet", "--log-dir", str(tmp_path / "logs"), *extra],
        cwd=ROOT, capture_output=True, text=True, timeout=180,
    )
    wall_s = time.monotonic() - started
    assert completed.returncode == 0, completed.stderr[-2000:]
    return json.loads(out.read_text()), wall_s


def agent_stops(log_dir: Path) -> dict[str, dict]:
    stops = {}
    for path in sorted(log_dir.glob("*.log")):
        for event in read_events(path):
            if event.get("event") == "stopped":
                stops[path.stem] = event
    return stops


@pytest.mark.parametrize("scenario", ["paper3.toml", "paper9.toml"])
def test_launch_converges_without_breaking_a_link(tmp_path, scenario):
    result, wall_s = launch(tmp_path, scenario)
    assert result["converged"] is True, result
    assert result["links_broken"] == 0
    assert result["connected_throughout"] is True
    assert wall_s < 120.0
    # the same object as `tether sim --json`
    from sim.runner import simulate
    from agent.scenario import load_scenario

    reference = simulate(load_scenario(SCENARIOS / scenario)).result
    assert set(result) == set(reference)
    # the distributed run follows the centralised one closely (same brain, same ticks; a gather
    # that misses a state, on a loaded machine, moves the exact law's slow final approach)
    stops = agent_stops(tmp_path / "logs")
    late = {name: (s["gather_misses"], s["skipped_ticks"], s["ticks"]) for name, s in stops.items() if name != "monitor"}
    assert result["rendezvous_time_s"] == pytest.approx(reference["rendezvous_time_s"], rel=0.1), \
        f"gather misses, skipped ticks, ticks per agent: {late}"
    robots = [name for name in stops if name != "monitor"]
    assert len(robots) == result["robots"]
    assert all(stops[r]["links_broken"] == 0 and stops[r]["rejected"] == {} for r in robots)


@pytest.mark.parametrize("scenario", ["paper3.toml", "paper9.toml"])
def test_launch_with_30_percent_drops_converges_without_breaking_a_link(tmp_path, scenario):
    result, wall_s = launch(tmp_path, scenario, "--drop", "0.3", "--cpu-latency-us", "0")
    assert result["converged"] is True, result
    assert result["links_broken"] == 0
    assert wall_s < 120.0
    stops = agent_stops(tmp_path / "logs")
    drops = sum(s["injected_drops"].get("drop", 0) for name, s in stops.items() if name != "monitor")
    received = sum(s["states_received"] for name, s in stops.items() if name != "monitor")
    assert drops / (drops + received) == pytest.approx(0.3, abs=0.03)  # the fault layer really dropped
    # --cpu-latency-us reached every agent: each held the PM QoS request (or, not root, said why not)
    wanted = "cpu_latency" if os.access("/dev/cpu_dma_latency", os.W_OK) else "cpu_latency_unavailable"
    held = {name: any(e.get("event") == wanted for e in read_events(tmp_path / "logs" / f"{name}.log"))
            for name in stops if name != "monitor"}
    assert len(held) == result["robots"] and all(held.values()), held


def test_launch_through_one_router_converges_as_the_mesh_does(tmp_path):
    # --router: one `tether router`, every agent and the monitor its Zenoh client; the datagram
    # states still go agent to agent.
    result, wall_s = launch(tmp_path, "paper9-fast.toml", "--router")
    assert result["converged"] is True, result
    assert result["links_broken"] == 0 and result["connected_throughout"] is True
    assert result["command_reversals"] == 0
    assert wall_s < 120.0
    logs = tmp_path / "logs"
    listening = [e for e in read_events(logs / "router.log") if e.get("event") == "listening"]
    assert len(listening) == 1 and len(listening[0]["endpoints"]) == 1, listening
    router_endpoint = listening[0]["endpoints"][0]
    stops = agent_stops(logs)
    robots = [name for name in stops if name not in ("monitor", "router")]
    assert len(robots) == result["robots"] == 9
    assert all(stops[r]["links_broken"] == 0 and stops[r]["rejected"] == {} for r in robots)
    # every agent was a client of that router, listening on no Zenoh endpoint of its own, and
    # still heard the other eight (through it)
    for robot in robots:
        events = read_events(logs / f"{robot}.log")
        joined = [e for e in events if e.get("event") == "zenoh_open"]
        assert [(e["mode"], e["connect"], e["listen"]) for e in joined] == [("client", [router_endpoint], [])], joined
        seen = {e["peer"] for e in events if e.get("event") == "peer_seen"}
        assert seen == set(robots) - {robot}, (robot, seen)


def _process_with(*words: str) -> int | None:
    """The pid of a running process whose command line holds every one of ``words``."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if all(word in command for word in words):
            return int(entry.name)
    return None


def test_a_router_killed_mid_launch_isolates_every_agent_breaks_no_link_and_fails_the_launch(tmp_path):
    # The router is the one Zenoh node every agent goes through: kill it hard mid-run. Each
    # agent must see everyone go at once (isolated: nobody declared dead), the datagram states
    # keep the links, and the launch is a run that failed (exit 3), naming the router.
    logs = tmp_path / "logs"
    launcher = subprocess.Popen(
        [*TETHER, "launch", str(SCENARIOS / "paper9.toml"), "--router", "--time-scale", TIME_SCALE, "--quiet",
         "--log-dir", str(logs), "--json", str(tmp_path / "out.json")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        robots = [f"r{index}" for index in range(1, 10)]

        def running() -> bool:  # every agent's first stats line: 10 s into its loop, mid-run
            return all((logs / f"{r}.log").is_file()
                       and any(e.get("event") == "stats" for e in read_events(logs / f"{r}.log")) for r in robots)

        wait_for(running, 90, "every agent's first stats line")
        endpoint = next(e for e in read_events(logs / "router.log") if e.get("event") == "listening")["endpoints"][0]
        router = _process_with("router", "--listen", endpoint)
        assert router is not None, endpoint
        killed_at = time.time()  # before the kill: an agent may log before this process runs again
        os.kill(router, signal.SIGKILL)
        _, stderr = launcher.communicate(timeout=60)
    finally:
        stop_process(launcher, 30.0)  # SIGTERM first: the launcher stops its agents (SIGKILL would orphan them)
    assert launcher.returncode == 3, stderr[-2000:]
    assert stderr.strip().splitlines()[-1].startswith("tether launch: router exited early"), stderr[-2000:]
    for robot in robots:
        events = read_events(logs / f"{robot}.log")
        isolated = [e for e in events if e.get("event") == "isolated" and e["ts"] >= killed_at]
        assert len(isolated) == 1 and isolated[0]["ts"] - killed_at < 2.0, (robot, isolated)
        stopped = [e for e in events if e.get("event") == "stopped"]
        assert stopped and stopped[-1]["links_broken"] == 0 and stopped[-1]["dead_declared"] == 0, (robot, stopped)


# ------------------------------------------------------------------ kill and restart


def test_killed_agent_is_declared_dead_others_keep_their_links_and_it_rejoins(tmp_path):
    from agent.transport import Transport, TransportConfig

    dead_after_s = 2.0
    lease_s = 10.0  # Zenoh's default link lease (a killed process's socket usually closes at once)
    swarm = SwarmRun(tmp_path, SCENARIOS / "paper3.toml", time_scale=2, startup_s=4.0,
                     dead_after_s=dead_after_s, extra_nodes=["test"])
    out = swarm.result_path
    try:
        swarm.start()  # the monitor, then p1, p2, p3 (each with --dead-after)
        observer_config = TransportConfig(listen=(swarm.endpoints["test"],), connect=tuple(
            e for n, e in swarm.endpoints.items() if n != "test"), multicast_scouting=False)
        with Transport(observer_config, swarm.swarm, None, subscribe_truth=True) as observer:
            # Run until robot time 6 s (tick 60), then kill p3 hard.
            wait_for(lambda: all(r in observer.latest_truths() for r in swarm.ids), 30, "every robot's truth")
            wait_for(lambda: observer.latest_states().get("p3", (None,))[0] is not None
                     and observer.latest_states()["p3"][0].tick >= 60, 30, "tick 60")
            swarm.kill("p3", signal.SIGKILL)
            killed_at = time.time()
            last_truth = observer.latest_truths()["p3"][0]

            for robot in ("p1", "p2"):
                event = wait_for(lambda r=robot: swarm.events(r, "neighbour_dead"), dead_after_s + lease_s + 5,
                                 f"{robot} declaring p3 dead")[0]
                assert event["neighbour"] == "p3"
                detected_s = event["ts"] - killed_at
                assert dead_after_s - 0.2 <= detected_s <= dead_after_s + lease_s, detected_s
                print(f"{robot} declared p3 dead {detected_s:.2f} s after SIGKILL")
            reported = wait_for(lambda: swarm.events("monitor", "robot_dead"), 15, "the monitor reporting p3 dead")
            assert reported[0]["id"] == "p3"

            # Restart p3 where it stood (a simulated robot resumed), same id.
            swarm.start_agent("p3", log_name="p3-restarted", position=last_truth.pos)
            for robot in ("p1", "p2"):
                wait_for(lambda r=robot: [e for e in swarm.events(r, "link_added") if e["neighbour"] == "p3"
                                          and e["ts"] > killed_at], 30, f"{robot} relinking p3")
            wait_for(lambda: len(swarm.events("p3-restarted", "link_added")) == 2, 30, "p3 relinking both")
            wait_for(lambda: swarm.events("monitor", "robot_back"), 10, "the monitor seeing p3 back")
            wait_for(lambda: out.is_file(), 90, "rendezvous (monitor result)")
        result = json.loads(out.read_text())
        assert result["converged"] is True
        assert result["links_broken"] == 0
        for robot in ("p1", "p2"):
            assert swarm.events(robot, "link_broken") == []
            dead = swarm.events(robot, "neighbour_dead")
            assert [e["neighbour"] for e in dead] == ["p3"]  # p1 and p2 never lost each other
    finally:
        codes = swarm.stop_all()
    # SIGTERM: every surviving agent stopped its wheels and exited 0
    assert codes["p1"] == 0 and codes["p2"] == 0 and codes["p3-restarted"] == 0, codes
    for robot in ("p1", "p2", "p3-restarted"):
        assert swarm.events(robot, "signal") and swarm.events(robot, "stopped")
