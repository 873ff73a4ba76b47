"""Kernel-level packet loss (nftables ``numgen random``) between network namespaces.

First the harness is proven with plain Zenoh pub/sub processes: the measured delivery rate
follows the configured drop on UDP links, and on TCP links loss becomes delay. Then real
tether agents run in namespaces with that loss (``test_agents_*``): as `tether launch` runs
them, Zenoh on one TCP link per pair and states as UDP datagrams (agent.transport.datagrams),
and, for comparison, with states on the TCP link too. Zenoh's own ways to a best-effort path
(below, measured with the same probe) were not dependable enough to carry states.

What Zenoh 1.10.2 does with kernel loss (measured with this harness):
- UDP unicast (``udp/10.77.x.1:7447``): data samples are lost at the configured rate, but
  so are the session handshake and the declarations (subscribers, liveliness tokens), which
  are never repeated: with loss from the start a subscriber is often never matched at all
  (0 of 300 samples at 10 % and 50 %). Only once a session is up does UDP deliver ~1-P.
- TCP (``tcp/...``): the kernel retransmits; loss becomes delay (RTO back-off), and
  publishers with CongestionControl.DROP drop at the sender while TCP backs off (measured:
  88 % delivered at 30 % loss each way). At 50 % each way the delay reaches seconds.
- TCP ``?rel=1`` + raw UDP ``?rel=0`` with ``transport/unicast/max_links`` 2: best-effort
  samples do take the UDP link when it exists (Zenoh picks the link whose reliability
  matches, io/zenoh-transport/src/unicast/universal/tx.rs ``select``; nft counters: 227 of
  300 samples on UDP at 30 %, 5 packets on TCP), but the UDP link's own handshake is not
  repeated: with loss from the start it was lost in 2 of 3 runs at 50 %, no UDP link came up
  and every sample fell back to TCP ("any match"), at TCP's delays.
- QUIC alone (``udp/...?rel=1;mixed_rel=1``: streams + datagrams): the handshake is
  retransmitted, but Zenoh's QUIC listener sets connections up one at a time
  (eclipse-zenoh/zenoh#2719): one stalled handshake blocks every new connection on that
  listener, and at 50 % 3-4 of 10 pairs had not connected after 20 s.
- TCP + QUIC (agent.transport.zenoh_config.swarm_endpoints: the probe given both endpoints,
  ``--reliable`` for samples published as the e-stop is): not reliable enough to assert. Of two runs at 30 % and 50 %, the
  first delivered best-effort samples at the configured rate over the datagrams (0.72 /
  0.49, p50 0.9 ms) and every reliable one; in the second the QUIC link did not come up at
  50 % (0.41 delivered, p50 2.4 s: states fell back to TCP) and at 30 % only 9 of 200
  reliable samples arrived. With paper9-fast agents on both links: 8.8 / 8.7 / 10.2 s at
  0 / 10 / 30 %, but the monitor declared a robot dead at 30 % and 50 % did not converge.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.lab import netns
from sim.lab.swarmlab import SwarmRun
from agent.scenario import load_scenario

pytestmark = pytest.mark.netns

REASON = netns.missing_requirements() if sys.platform == "linux" else "Linux only"
requires_netns = pytest.mark.skipif(REASON is not None, reason=REASON or "")
PY = sys.executable
PROBE = [PY, "-m", "sim.lab.netns"]


def _probe(lab, proto: str, loss: int, count: int, rate: float, loss_after_match: bool,
           window_s: float = 8.0, wait_s: float = 20.0) -> dict:
    """One publisher (node p) -> one subscriber (node s) on ``PROTO/ADDRESS:7447``; returns
    measured numbers."""
    endpoint = f"{proto}/{lab.address('s')}:7447"
    lab.set_loss(0 if loss_after_match else loss)
    sub = lab.popen("s", [*PROBE, "sub", "--listen", endpoint,
                          "--count", str(count), "--window", str(window_s), "--wait", str(wait_s + 10)],
                    stdout=subprocess.PIPE, text=True)
    assert sub.stdout.readline().strip() == "READY"
    pub = lab.popen("p", [*PROBE, "pub", "--connect", endpoint,
                          "--count", str(count), "--rate", str(rate), "--wait", str(wait_s), "--go-on-stdin"],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    state = pub.stdout.readline().strip()
    if loss_after_match:
        lab.set_loss(loss)
    pub.stdin.write("go\n")
    pub.stdin.flush()
    pub_out = json.loads(pub.stdout.readline())
    sub_out = json.loads(sub.communicate(timeout=window_s + wait_s + 30)[0].strip().splitlines()[-1])
    pub.stdin.write("stop\n")  # the publisher's session stayed open until the subscriber was done
    pub.stdin.close()
    pub.wait(timeout=30)
    counters = lab.counters("s")
    return {
        "proto": proto, "loss": loss, "matched": state == "MATCHED",
        "delivered": sub_out["received"] / count, "span_s": sub_out["span_s"],
        "delay_p50_ms": sub_out["delay_p50_ms"], "delay_p99_ms": sub_out["delay_p99_ms"],
        "send_s": pub_out["send_s"], "kernel_dropped": counters.get("dropped", 0),
        "udp_bytes": counters.get("udp_bytes", 0), "tcp_bytes": counters.get("tcp_bytes", 0),
    }


@requires_netns
def test_harness_builds_isolated_namespaces_and_cleans_up():
    with netns.NetnsLab(["a", "b", "c"]) as lab:
        names = list(lab.namespaces.values()) + [lab.hub]
        listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert all(name in listed for name in names)
        # Every node reaches every other over the bridge (TCP connect to a closed port
        # is refused: the packet arrived).
        code = ("import socket,sys\ntry:\n socket.create_connection((sys.argv[1], 9), timeout=3)\n"
                "except ConnectionRefusedError:\n print('refused')\n")
        for src in lab.nodes:
            for dst in lab.nodes:
                if src != dst:
                    out = lab.run(src, [PY, "-c", code, lab.address(dst)]).stdout
                    assert out.strip() == "refused", (src, dst, out)
        lab.set_loss(30, ["b"])
        assert "numgen random mod 100 < 30" in lab.ruleset("b")
        assert "numgen random" not in lab.ruleset("a")
        # A process left running is killed at teardown.
        sleeper = lab.popen("a", ["sleep", "600"])
    assert sleeper.poll() is not None
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(name in listed for name in names)


@requires_netns
def test_stale_namespaces_of_dead_runs_are_removed():
    dead_pid = 2**22 + 12345  # above pid_max's default: no such process
    stale = f"{netns.PREFIX}-{dead_pid}-beef-x"
    subprocess.run(["ip", "netns", "add", stale], check=True)
    try:
        with netns.NetnsLab(["a"]):
            listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
            assert stale not in listed
    finally:
        subprocess.run(["ip", "netns", "del", stale], capture_output=True)


@requires_netns
def test_cleanup_happens_when_the_body_raises():
    with pytest.raises(RuntimeError):
        with netns.NetnsLab(["a", "b"]) as lab:
            names = list(lab.namespaces.values()) + [lab.hub]
            raise RuntimeError("boom")
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(name in listed for name in names)


@requires_netns
@pytest.mark.parametrize("loss", [0, 10, 30, 50])
def test_udp_delivery_follows_kernel_drop(loss, record_property):
    """On an established UDP session the delivery rate is 1 - P (binomial, 600 samples:
    the bound of 0.08 is > 4 standard deviations)."""
    with netns.NetnsLab(["s", "p"]) as lab:
        result = _probe(lab, "udp", loss, count=600, rate=200, loss_after_match=True, window_s=6)
    print(json.dumps(result))
    record_property("netns_probe", json.dumps(result))
    assert result["matched"]
    assert abs(result["delivered"] - (1 - loss / 100)) < 0.08, result
    if loss:
        assert result["kernel_dropped"] > 0


@requires_netns
@pytest.mark.parametrize("loss", [0, 10, 30, 50])
def test_tcp_turns_kernel_drop_into_delay(loss, record_property):
    """TCP: loss from the very start (handshake included) and in both directions (each
    namespace drops P % of its input); the kernel drops packets (counter), the session
    still comes up (TCP and Zenoh retry) and samples get through, later; the rest are
    dropped at the sender (CongestionControl.DROP while TCP backs off). How many is a matter
    of where the first losses fall: at 30 % measured 0.37 and 0.88 delivered with the
    kernel's 200 ms minimum retransmission timeout, 0.48-1.0 over 5 runs with `rto_min 20ms`,
    so the share is recorded, not asserted. One back-off can outlast a short send: CI once
    had 0 of 300 samples sent over 3 s arrive (6 drops, one stalled segment, and the
    publisher closed 0.5 s later); so it sends for 10 s and keeps its session open until the
    subscriber is done. At 50 % each way a TCP handshake (and Zenoh's, and the subscriber's
    declaration) gets through only after several back-offs and reconnects: CI once had no
    match within 45 s (31 drops, 2131 TCP bytes), so the match may take up to 120 s there.
    Agents ride this out (stale states -> hold; the agent rows below and
    docs/reliability.md), which is what matters."""
    with netns.NetnsLab(["s", "p"]) as lab:
        result = _probe(lab, "tcp", loss, count=1000, rate=100, loss_after_match=False,
                        window_s=15, wait_s=120 if loss >= 50 else 45)
    print(json.dumps(result))
    record_property("netns_probe", json.dumps(result))
    assert result["matched"], result
    if loss:
        assert result["kernel_dropped"] > 0, result
    if loss == 0:
        assert result["delivered"] == 1.0, result
    elif loss <= 30:
        assert result["delivered"] > 0.0, result


# ------------------------------------------------------------- real agents, kernel loss

AGENT_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper9-fast.toml"
LOSSY_DEAD_AFTER_S = 10.0
"""dead_after of agents and monitor on lossy TCP-only links [s]: well above the longest silence."""


def run_agents_with_kernel_loss(workdir: Path, loss: int, time_scale: float = 1.0,
                                duration_s: float = 40.0, tcp_rto_min_ms: int | None = None,
                                links: str = "tcp+datagrams", dead_after_s: float | None = None) -> dict:
    """paper9-fast: 9 agents, each in its own namespace, every agent namespace dropping
    ``loss`` % of what it receives from the other agents (the monitor, the measuring
    instrument, is exempt), from the start. ``links`` as SwarmRun's (default: states as UDP
    datagrams, as `tether launch`). Returns the table row (SwarmRun.summary) with the
    kernel's counters: drops, and what got through over TCP and UDP."""
    ids = list(load_scenario(AGENT_SCENARIO).ids())
    with netns.NetnsLab([*ids, "mon"], tcp_rto_min_ms=tcp_rto_min_ms) as lab:
        lab.set_loss(loss, ids, exempt=["mon"])
        with SwarmRun(workdir, AGENT_SCENARIO, time_scale=time_scale, lab=lab, duration_s=duration_s,
                      startup_s=8.0, links=links, dead_after_s=dead_after_s) as run:
            run.start()
            result = run.wait_result(timeout_s=duration_s / time_scale + 60)
            counts = [lab.counters(n) for n in ids]
            row = run.summary(result)
            codes = run.stop_all()
    row.update(loss_percent=loss, kernel_dropped=sum(c.get("dropped", 0) for c in counts), exit_codes=codes,
               tcp_rto_min_ms=tcp_rto_min_ms, links=links, udp_bytes_in=sum(c.get("udp_bytes", 0) for c in counts),
               tcp_bytes_in=sum(c.get("tcp_bytes", 0) for c in counts))
    return row


@requires_netns
@pytest.mark.parametrize("loss", [0, 10, 30, 50])
def test_agents_with_datagram_states_meet_under_kernel_loss(tmp_path, loss, record_property):
    # As `tether launch` runs them, every setting at its default: Zenoh on TCP, states and
    # beacons as UDP datagrams, so a lost state is just lost (the guard plans for that) and
    # never holds back the next one. Measured here (one run each): 8.3, 8.8, 9.1, 10.5 s at
    # 0, 10, 30, 50 %; on TCP alone 30 % took 15.6-35.9 s and 50 % never met in 40 s.
    row = run_agents_with_kernel_loss(tmp_path, loss)
    print(json.dumps(row))
    record_property("netns_agents", json.dumps(row))
    assert row["links_broken"] == 0, row
    assert row["obstacle_hits"] == 0, row
    assert row["collisions"] == 0, row
    # Established links never break; a candidate link whose handshake state was lost may be
    # dropped one-sided (docs/design.md, Guard: best effort until confirmed; CI once saw one
    # at 50 %, r9-r5 at 4.07 m, converged in 9.7 s, connected throughout): reported, not failed.
    assert row["agent_breaks_established"] == [] and row["dead_declared"] == 0, row
    assert row["connected_throughout"] is True, row
    assert row["converged"], row
    assert row["tcp_bytes_in"] > 0 and row["udp_bytes_in"] > 0, row  # Zenoh on TCP, states on UDP
    if loss:
        assert row["kernel_dropped"] > 0, row


@requires_netns
def test_agents_with_states_on_tcp_alone_keep_links_under_kernel_loss(tmp_path, record_property):
    # States on Zenoh's TCP link (SwarmRun links "tcp", what `tether launch --multicast` and a
    # deployment without [transport.datagrams] do), with the settings such links need: TCP's
    # default 200 ms minimum retransmission timeout turns every lost segment into 2+ ticks of
    # silence (with it, 30 %: no agreement in 40 s, 2 runs of 2; with rto_min 20 ms 24.6 s),
    # and dead_after above the longest silence (at the 2 s default, 30 % loss made agents
    # declare live neighbours dead 18 times in one run and drop those links). 10 % here:
    # at 30 % the time to meet is heavy-tailed (15.6-35.9 s, once over 40 s in CI).
    row = run_agents_with_kernel_loss(tmp_path, 10, tcp_rto_min_ms=20, links="tcp", dead_after_s=LOSSY_DEAD_AFTER_S)
    print(json.dumps(row))
    record_property("netns_agents_tcp", json.dumps(row))
    assert row["links_broken"] == 0 and row["obstacle_hits"] == 0 and row["collisions"] == 0, row
    assert row["udp_bytes_in"] == 0 and row["tcp_bytes_in"] > 0, row  # one TCP link per pair, nothing else
    assert row["kernel_dropped"] > 0, row
    assert row["connected_throughout"] is True and row["converged"], row


# ------------------------------------------------------------- real agents, a partition

@requires_netns
def test_agents_cut_in_two_for_ten_seconds_find_each_other_again_after_the_heal(tmp_path, record_property):
    # {r1..r4} | {r5..r9} at the kernel from robot time 2 s for 10 s: r4 and r5 declare each
    # other dead (dead_after 2 s) and each group meets on its own, about 5-6 m from the other
    # (r = 4.05 m). After the heal only the rejoin pull (agent.runtime: a lost neighbour heard
    # again out of link range) brings them together: without it, one run of two did not meet
    # within 40 s and the other took 34.5 s; with it 16.1-17.4 s (docs/reliability.md).
    ids = list(load_scenario(AGENT_SCENARIO).ids())
    with netns.NetnsLab([*ids, "mon"]) as lab:
        with SwarmRun(tmp_path, AGENT_SCENARIO, lab=lab, duration_s=40.0, startup_s=8.0) as run:
            run.start()
            run.wait_robot_time(2.0, 60)
            lab.partition([ids[:4], ids[4:]])  # the monitor (in no group) hears everyone
            time.sleep(10.0)
            lab.heal()
            row = run.summary(run.wait_result(timeout_s=100))
            rejoins = {robot: [e["neighbour"] for e in run.events(robot, "rejoined")] for robot in ("r4", "r5")}
            run.stop_all()
    print(json.dumps({**row, "rejoined": rejoins}))
    record_property("netns_partition", json.dumps(row))
    assert row["links_broken"] == 0 and row["obstacle_hits"] == 0 and row["collisions"] == 0, row
    assert rejoins == {"r4": ["r5"], "r5": ["r4"]}, rejoins
    assert row["converged"], row
