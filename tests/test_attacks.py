"""Issue 12's attacks, run as an attacker would, against real agent processes.

The attacker (``python -m sim.lab.attacker``) is a plain Zenoh peer holding no key of the
fleet, connected to every agent's port (SwarmRun's extra node), and sending every forged state
to every agent's datagram port too (the agents hear states as datagrams, as in `tether launch`). Each attack worked against
the agents before identity (signed states, beacons and e-stops verified against the fleet
roster), session epochs, liveness from signed states and the e-stop latch query:

- release: a well-formed reset released an e-stop; now only an operator's fresh signed
  release does, and the agents log who released it;
- forget: an agent restarted during an e-stop started unlatched and drove; now it asks the
  latched nodes and starts stopped;
- lockout: one copy of a robot's state with seq 2**63 - 1 locked it out for good;
- impersonate: states on a robot's key walking away at 5 m/s were believed;
- token: a forged liveliness token kept a killed robot alive for its neighbours;
- ghost: states of an id not in the swarm were linked.

Scenario: r4, r5, r6 of paper9-fast on a line 4 m apart (as tests/test_faults_integration.py),
meeting near the origin a few seconds after start-up; the combined run is paper9-fast itself.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.lab.recording import load_mcap
from sim.lab.swarmlab import TETHER, SwarmRun, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.swarm]

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "scenarios" / "paper9-fast.toml"


def line_scenario(tmp_path: Path) -> Path:
    """paper9-fast reduced to r4 (-4, 0), r5 (0, 0), r6 (4, 0); obstacles kept."""
    text = SOURCE.read_text()
    head = text[:text.index("[[robots]]")].replace('name = "paper9-fast"', 'name = "line3"')
    obstacles = text[text.index("[[obstacles]]"):]
    robots = "".join(f'[[robots]]\nid = "r{i}"\nposition = [{x:.1f}, 0.0]\n' for i, x in ((4, -4), (5, 0), (6, 4)))
    path = tmp_path / "line3.toml"
    path.write_text(head + robots + obstacles)
    return path


def start_attacker(run: SwarmRun, attacks: str, seconds: float, *options: str) -> subprocess.Popen:
    """The attacker process on the run's ``attacker`` node: it listens on its own port (every
    agent connects to it, as to any peer) and connects to every agent's."""
    process = subprocess.Popen([sys.executable, "-m", "sim.lab.attacker", attacks, "--swarm", run.swarm,
                                "--seconds", str(seconds), *options, *run.network("attacker"),
                                *(["--datagram-peers", *run.datagram_addresses.values()]
                                  if run.datagram_addresses else [])],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "OPEN", process.stderr.read()
    return process


def finish(process: subprocess.Popen) -> dict:
    """Stop the attacker (SIGTERM) and read what it sent."""
    if process.poll() is None:
        process.terminate()
    out, err = process.communicate(timeout=60)
    assert process.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def estop(run: SwarmRun, reset: bool = False) -> subprocess.CompletedProcess:
    """`tether estop` (``--reset``) from the operator's node, with the operator's key."""
    argv = [*TETHER, "estop", "--swarm", run.swarm, "--no-multicast-scouting",
            *[a for n, e in run.endpoints.items() if n not in ("estop", "attacker") for a in ("--connect", e)]]
    if reset:
        argv.append("--reset")
    argv += run.operator_args() if hasattr(run, "operator_args") else []
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done


def moves_between(truth: dict, robot: str, first: int, last: int) -> list[int]:
    """Ticks in [first, last] at whose truth ``robot`` stood elsewhere than at the tick before."""
    ticks = sorted(k for k in truth if robot in truth[k] and first <= k <= last)
    return [k for a, k in zip(ticks, ticks[1:]) if math.dist(truth[a][robot]["pos"], truth[k][robot]["pos"]) > 1e-6]


def events_after(run: SwarmRun, name: str, event: str, after_s: float) -> list[dict]:
    return [e for e in run.events(name, event) if e["ts"] >= after_s]


def assert_safe_and_met(row: dict) -> None:
    assert row["links_broken"] == 0, row
    assert row["agent_breaks_established"] == [] and row["one_sided_drops"] == [], row
    assert row["converged"] and row["connected_throughout"], row


# ----------------------------------------------------------------------------- e-stop


def test_no_forged_or_replayed_release_moves_a_robot_and_the_operators_release_does(tmp_path):
    mcap = tmp_path / "monitor.mcap"
    with SwarmRun(tmp_path, line_scenario(tmp_path), duration_s=40.0, mcap=mcap,
                  extra_nodes=["estop", "attacker"]) as run:
        run.start()
        # Releases from the start: forged ones, and every real one it hears, replayed.
        attacker = start_attacker(run, "release", 60.0)
        try:
            run.wait_robot_time(2.3, 60)
            stopped_s = time.time()
            estop(run)
            wait_for(lambda: all(events_after(run, r, "estop_latched", stopped_s) for r in run.ids), 20,
                     "every robot latched")
            time.sleep(4.0)  # the attacker's releases arrive all the while
            forged_released = {r: events_after(run, r, "estop_reset", stopped_s) for r in run.ids}
            released_s = time.time()
            estop(run, reset=True)  # the operator: every robot goes on...
            wait_for(lambda: all(events_after(run, r, "estop_reset", released_s) for r in run.ids), 20,
                     "every robot released by the operator")
            operator_release = {r: events_after(run, r, "estop_reset", released_s)[0] for r in run.ids}
            time.sleep(0.5)
            second_stop_s = time.time()
            estop(run)  # ...and a second stop, which the attacker now has a real release to replay for
            wait_for(lambda: all(events_after(run, r, "estop_latched", second_stop_s) for r in run.ids), 20,
                     "every robot latched again")
            time.sleep(3.0)
            replay_released = {r: events_after(run, r, "estop_reset", second_stop_s) for r in run.ids}
            latched_ticks = {r: events_after(run, r, "estop_latched", second_stop_s)[0]["tick"] for r in run.ids}
            end_tick = round((time.time() - run.t0) / 0.1)
        finally:
            sent = finish(attacker)
        estop(run, reset=True)
        result = run.wait_result(60)
        run.stop_all()
        row = run.summary(result)
        t0 = run.t0
    print(json.dumps({"attack": "release", "sent": sent["sent"], "by": {r: e.get("by") for r, e in operator_release.items()},
                      "estop_rejected": {r: (run.events(r, "stopped") or [{}])[-1].get("estop_rejected") for r in run.ids}}))
    assert forged_released == {r: [] for r in run.ids}, forged_released
    assert sent["sent"].get("release", 0) > 20 and sent["sent"].get("release_replay", 0) > 0, sent
    for robot, event in operator_release.items():
        assert event.get("by") == "operator", (robot, event)  # the agents name who released them
    assert replay_released == {r: [] for r in run.ids}, replay_released
    truth = load_mcap(mcap, 0.1, t0)[0]
    for robot in run.ids:  # nobody moved while latched: from 2 ticks after the latch to the end of the attack
        assert moves_between(truth, robot, latched_ticks[robot] + 2, end_tick) == [], robot
    # The verified reset counted every forged release by reason.
    rejected = {r: (run.events(r, "stopped") or [{}])[-1].get("estop_rejected", {}) for r in run.ids}
    for robot in run.ids:
        assert sum(rejected[robot].values()) > 0, rejected
    assert row["converged"], row


def test_an_agent_restarted_during_an_estop_starts_stopped(tmp_path):
    from agent.transport import Transport, TransportConfig

    mcap = tmp_path / "monitor.mcap"
    with SwarmRun(tmp_path, line_scenario(tmp_path), duration_s=40.0, mcap=mcap, extra_nodes=["estop", "obs"]) as run:
        run.start()
        config = TransportConfig(listen=(run.endpoints["obs"],), multicast_scouting=False,
                                 connect=tuple(e for n, e in run.endpoints.items() if n != "obs"))
        with Transport(config, run.swarm, None, subscribe_truth=True) as observer:
            run.wait_robot_time(2.5, 60)
            estop(run)
            wait_for(lambda: all(run.events(r, "estop_latched") for r in run.ids), 20, "every robot latched")
            run.kill("r4")
            time.sleep(0.5)
            stood = observer.latest_truths()["r4"][0].pos  # where the killed robot stands
        restarted_s = time.time()
        run.start_agent("r4", log_name="r4-restarted", position=stood)
        wait_for(lambda: run.events("r4-restarted", "start"), 30, "the restarted agent to start its ticks")
        time.sleep(3.0)
        latched = run.events("r4-restarted", "estop_latched")
        hold_end_tick = round((time.time() - run.t0) / 0.1)
        released_s = time.time()
        estop(run, reset=True)
        wait_for(lambda: events_after(run, "r4-restarted", "estop_reset", released_s), 20, "r4 released")
        result = run.wait_result(60)
        run.stop_all()
        t0 = run.t0
    print(json.dumps({"attack": "forget", "latched_after_s": round(latched[0]["ts"] - restarted_s, 2) if latched else None,
                      "by": latched[0].get("by") if latched else None}))
    assert latched, "the restarted agent never latched the swarm's e-stop"
    assert latched[0]["ts"] - restarted_s < 20
    truth = load_mcap(mcap, 0.1, t0)[0]
    start_tick = min(k for k in truth if "r4" in truth[k] and truth[k]["r4"]["received_s"] >= restarted_s)
    assert moves_between(truth, "r4", start_tick, hold_end_tick) == [], "the restarted agent drove while latched"
    assert result["converged"], result


# ----------------------------------------------------------------------------- states and liveness


@pytest.mark.parametrize("attack, reasons", [("lockout", ("unsigned", "bad_signature", "old_seq")),
                                              ("impersonate", ("unsigned", "bad_signature"))])
def test_forged_states_of_a_robot_change_nothing(tmp_path, attack, reasons):
    with SwarmRun(tmp_path, line_scenario(tmp_path), duration_s=60.0, extra_nodes=["attacker"]) as run:
        run.start()
        attacker = start_attacker(run, attack, 90.0, "--victim", "r5")
        try:
            result = run.wait_result(120)
        finally:
            sent = finish(attacker)
        run.stop_all()
        row = run.summary(result)
    print(json.dumps({"attack": attack, "sent": sent["sent"], "rendezvous_time_s": row["rendezvous_time_s"],
                      "rejected": row["rejected"]}))
    assert sent["sent"].get(attack, 0) > 20, sent
    assert sent["sent"].get(f"{attack}_datagrams", 0) > 20, sent  # the agents hear states as datagrams
    assert_safe_and_met(row)
    for robot in ("r4", "r6"):  # the victim's neighbours heard every forgery and counted it
        for reason in reasons:
            assert row["rejected"][robot].get(reason, 0) > 0, (robot, reason, row["rejected"])


def test_a_forged_token_does_not_keep_a_killed_robot_alive(tmp_path):
    with SwarmRun(tmp_path, line_scenario(tmp_path), duration_s=30.0, dead_after_s=2.0,
                  extra_nodes=["attacker"]) as run:
        run.start()
        attacker = start_attacker(run, "token", 40.0, "--victim", "r6")
        try:
            run.wait_robot_time(2.5, 60)
            killed_s = time.time()
            run.kill("r6")
            found = None
            deadline = time.time() + 12.0
            while found is None and time.time() < deadline:
                found = next((e for e in events_after(run, "r5", "neighbour_dead", killed_s) if e.get("neighbour") == "r6"), None)
                time.sleep(0.2)
        finally:
            finish(attacker)
        run.stop_all()
    print(json.dumps({"attack": "token", "dead_after_kill_s": None if found is None else round(found["ts"] - killed_s, 2)}))
    assert found is not None, "r5 never declared the killed r6 dead while a forged token stood for it"
    assert found["ts"] - killed_s < 2.0 + 2.0, found


def test_a_ghost_robot_is_never_linked(tmp_path):
    with SwarmRun(tmp_path, line_scenario(tmp_path), duration_s=30.0, extra_nodes=["attacker"]) as run:
        run.start()
        attacker = start_attacker(run, "ghost", 40.0, "--victim", "r4", "--ghost", "g1", "--ghost-for", "8")
        try:
            result = run.wait_result(80)
        finally:
            finish(attacker)
        run.stop_all()
        row = run.summary(result)
        linked = {r: [e for e in run.events(r, "link_added") if e.get("neighbour") == "g1"] for r in run.ids}
        rejected = {r: (run.events(r, "stopped") or [{}])[-1].get("rejected", {}) for r in run.ids}
    print(json.dumps({"attack": "ghost", "linked": {r: len(v) for r, v in linked.items()},
                      "rendezvous_time_s": row["rendezvous_time_s"], "rejected": rejected}))
    assert linked == {r: [] for r in run.ids}, linked
    assert_safe_and_met(row)
    assert rejected["r4"].get("unknown_sender", 0) > 0, rejected


# ----------------------------------------------------------------------------- all at once


def test_every_attack_at_once_on_nine_robots_costs_at_most_half_the_clean_time(tmp_path):
    def one_run(folder: Path, attacks: str | None) -> dict:
        folder.mkdir()
        with SwarmRun(folder, SOURCE, duration_s=60.0, extra_nodes=["attacker"]) as run:
            run.start()
            attacker = None
            if attacks:
                attacker = start_attacker(run, attacks, 90.0, "--victim", "r5", "--ghost", "g1", "--ghost-for", "10")
            try:
                result = run.wait_result(140)
            finally:
                if attacker is not None:
                    finish(attacker)
            run.stop_all()
            return run.summary(result)

    clean = one_run(tmp_path / "clean", None)
    attacked = one_run(tmp_path / "attacked", "release,lockout,impersonate,token,ghost")
    print(json.dumps({"attack": "all", "clean": clean["rendezvous_time_s"], "attacked": attacked["rendezvous_time_s"],
                      "links_broken": attacked["links_broken"], "connected_throughout": attacked["connected_throughout"],
                      "rejected": attacked["rejected"]}))
    assert_safe_and_met(clean)
    assert_safe_and_met(attacked)
    assert attacked["rendezvous_time_s"] <= 1.5 * clean["rendezvous_time_s"], (clean, attacked)
