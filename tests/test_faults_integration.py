"""Fault scenarios with real agents on loopback (issue 7): clock offset, e-stop during motion,
a rogue publisher on another robot's state key, a router restart in client mode. Three guarded agents (r4, r5, r6 of
paper9-fast: a line 4 m apart, meeting near the origin in ~3 s), so each test stays short.
The full 9-robot rows are in bench/reliability.py.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from sim.lab.recording import load_mcap
from sim.lab.swarmlab import TETHER, SwarmRun, router_restart_run

pytestmark = [pytest.mark.integration, pytest.mark.swarm]

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "scenarios" / "paper9-fast.toml"
DURATION_S = 12.0


def _line_scenario(tmp_path: Path) -> Path:
    """paper9-fast reduced to r4 (-4, 0), r5 (0, 0), r6 (4, 0); obstacles kept."""
    text = SOURCE.read_text()
    head = text[:text.index("[[robots]]")].replace('name = "paper9-fast"', 'name = "line3"')
    obstacles = text[text.index("[[obstacles]]"):]
    robots = "".join(f'[[robots]]\nid = "r{i}"\nposition = [{x:.1f}, 0.0]\n' for i, x in ((4, -4), (5, 0), (6, 4)))
    path = tmp_path / "line3.toml"
    path.write_text(head + robots + obstacles)
    return path


def _truths(mcap: Path, t0: float) -> dict[int, dict[str, dict]]:
    return load_mcap(mcap, 0.1, t0)[0]


def _assert_safe(row: dict) -> None:
    assert row["links_broken"] == 0, row
    assert row["agent_breaks_established"] == [], row
    assert row["obstacle_hits"] == 0 and row["collisions"] == 0, row


@pytest.mark.parametrize("offset_s", [0.05, 0.2], ids=["50ms", "2ticks"])
def test_a_lagging_clock_breaks_no_link(tmp_path, offset_s):
    scenario = _line_scenario(tmp_path)
    with SwarmRun(tmp_path, scenario, duration_s=DURATION_S, t0_offset_s={"r5": offset_s}) as run:
        run.start()
        row = run.summary(run.wait_result(DURATION_S + 40))
    _assert_safe(row)
    # Convergence is not asked of this row by issue 7; see the test below for a longer lag.


# Was a known liveness gap (strict xfail until 2026-12-14): r5's clock lags 70 ms, so its
# states (publish phase -16 ms here) go out 54 ms into the tick, after r4's and r6's gather
# deadline (40 ms): they always see it 1 tick old. Their links start at d = 4.0 m, and the
# stale-shrunk disk (r/2 - margin - V a h / 2 = 1.965 m) does not contain them (d/2 = 2.0 m):
# they held, r5 sat at the symmetric middle, nobody moved. Now a robot outside its shrunk
# disk steps toward the neighbour inside the ray set (agent/guard.py), provably inside the
# true shared disk.
def test_a_clock_lagging_past_the_gather_deadline_still_converges(tmp_path):
    scenario = _line_scenario(tmp_path)
    with SwarmRun(tmp_path, scenario, duration_s=DURATION_S, t0_offset_s={"r5": 0.07}) as run:
        run.start()
        row = run.summary(run.wait_result(DURATION_S + 40))
    _assert_safe(row)
    assert row["converged"] and row["connected_throughout"], json.dumps(row)


def test_estop_during_motion_stops_every_robot_within_two_ticks(tmp_path):
    scenario = _line_scenario(tmp_path)
    mcap = tmp_path / "monitor.mcap"
    with SwarmRun(tmp_path, scenario, duration_s=6.0, mcap=mcap, extra_nodes=["estop"]) as run:
        run.start()
        # E-stop while r4 and r6 move: start-up ends by robot time 2 s (startup_ticks), and
        # they need ~2 s more to meet.
        run.wait_robot_time(2.3, 60)
        done = subprocess.run([*TETHER, "estop", "--swarm", run.swarm, "--no-multicast-scouting",
                               *[a for n, e in run.endpoints.items() if n != "estop" for a in ("--connect", e)]],
                              cwd=ROOT, capture_output=True, text=True, timeout=30)
        run.wait_result(40)
        t0 = run.t0
        latched = {r: run.events(r, "estop_latched") for r in run.ids}
    assert done.returncode == 0, done.stderr
    assert all(latched.values()), latched
    truth = _truths(mcap, t0)
    for robot in ("r4", "r5", "r6"):
        sent_tick = latched[robot][0]["tick"]  # the tick whose e-stop check saw the latch
        ticks = sorted(k for k in truth if robot in truth[k])
        moves = [k for a, k in zip(ticks, ticks[1:]) if math.dist(truth[a][robot]["pos"], truth[k][robot]["pos"]) > 1e-6]
        if robot != "r5":  # r4 and r6 were moving when the e-stop came
            assert any(k < sent_tick for k in moves), (robot, moves[:5])
        last_move = max(moves, default=0)
        assert last_move <= sent_tick + 2, (robot, last_move, sent_tick)


def test_a_rogue_publisher_moves_nobody_and_is_counted(tmp_path):
    scenario = _line_scenario(tmp_path)
    mcap = tmp_path / "monitor.mcap"
    with SwarmRun(tmp_path, scenario, duration_s=DURATION_S, mcap=mcap, extra_nodes=["rogue"]) as run:
        run.start()
        rogue = subprocess.Popen([sys.executable, "-m", "sim.lab.rogue", "--swarm", run.swarm,
                                  "--victim", "r5", "--seconds", str(DURATION_S + 20), *run.network("rogue"),
                                  *(["--datagram-peers", *run.datagram_addresses.values()] if run.datagram_addresses else [])],
                                 cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            result = run.wait_result(DURATION_S + 40)
        finally:
            rogue.terminate()
            rogue.wait(15)
        run.stop_all()
        row = run.summary(result)
        t0 = run.t0
    _assert_safe(row)
    assert row["converged"], row
    # Every neighbour of the victim heard the rogue and rejected each kind, by reason.
    for robot in ("r4", "r6"):
        rejected = row["rejected"].get(robot) or {}
        for reason in ("old_seq", "bad_signature", "unsigned", "undecodable"):  # signed world (issue 12)
            assert rejected.get(reason, 0) > 0, (robot, reason, rejected)
    # Nobody moved because of them: without the rogue the symmetric line meets at the
    # origin; a forged r5 20 m away would pull r4 and r6 off it.
    truth = _truths(mcap, t0)
    last = max(k for k in truth if all(r in truth[k] for r in ("r4", "r5", "r6")))
    for robot in ("r4", "r5", "r6"):
        assert math.dist(truth[last][robot]["pos"], (0.0, 0.0)) < 0.3, (robot, truth[last][robot])


def test_a_router_restart_in_client_mode_breaks_no_link_and_the_swarm_goes_on(tmp_path):
    # Every agent is a Zenoh client of one router. The router is SIGKILLed while the robots
    # move and comes back 4 s later on the same endpoint: meanwhile every token vanishes at
    # once and no state arrives. The robots hold on their stale links (nobody is declared
    # dead: they are cut off, not their neighbours), then reconnect and meet.
    scenario = _line_scenario(tmp_path)
    # Robot time 2.3 s: start-up is over and r4, r6 are on their way.
    row = router_restart_run(tmp_path, scenario, kill_at_robot_s=2.3, down_s=4.0, duration_s=40.0,
                             result_timeout_s=80)
    _assert_safe(row)
    assert row["dead_declared"] == 0, row
    for robot, seen in row["router_events"].items():
        assert seen[:2] == ["isolated", "reconnected"] and "neighbour_dead" not in seen, (robot, seen)
    assert row["converged"] and row["connected_throughout"], json.dumps(row)
    assert row["rendezvous_time_s"] > row["router_killed_robot_s"] + 4.0, row  # it did interrupt the run
