"""Runtime benchmark: N real agent processes at 10 Hz on this machine, over Zenoh on loopback.

    .venv/bin/python bench/runtime.py [--agents 3 9 25] [--seconds 20] [--repeats K] [--signing on off] [--cpu-latency none 0] [--write-docs]

For each N it prints publish-to-receive latency p50/p99 between processes (receive time minus
the sender's publish time, one clock), tick jitter p50/p99 (how late each tick started), the
share of ticks that missed the gather deadline, CPU and RSS per agent (psutil), discovery
time (a new agent started last until every other agent logged it: ``peer_seen``, at tick
resolution) and the time to detect a SIGKILLed agent (``peer_gone`` in every other agent).
``--signing on`` (default) runs the agents as `tether launch` does, every message signed and
verified against a roster made for the case (agent.identity); ``off`` runs them ``--insecure``;
both give one row each, so the table shows what signatures cost per tick.
With --write-docs the table replaces the section between ``<!-- bench:runtime -->`` and
``<!-- /bench:runtime -->`` in docs/benchmarks.md.
"""
from __future__ import annotations

import json
import math
import os
import platform
import signal
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import psutil

from agent.cli import OneLineArgumentParser
from sim.processes import ProcessGroup, free_dual_ports, free_ports, read_events, start_router, tether_command

ROOT = Path(__file__).resolve().parents[1]
TETHER = tether_command()


def grid_scenario(count: int, path: Path) -> list[str]:
    """A connected grid of ``count`` robots 2 m apart (r = 4.05 m), consensus law at a low
    gain so they stay spread out during the measurement."""
    side = math.ceil(math.sqrt(count))
    lines = ['name = "bench"', "[swarm]", "comm_range = 4.05", "hysteresis = 0.05", "rendezvous_radius = 0.1",
             "[controller]", 'law = "consensus"', "gain = 0.01", "max_speed = 0.05",
             "[sim]", "dt = 0.1", "duration = 3600.0"]
    ids = []
    for index in range(count):
        ids.append(f"b{index:02d}")
        lines += ["[[robots]]", f'id = "{ids[-1]}"', f"position = [{2.0 * (index % side)}, {2.0 * (index // side)}]"]
    path.write_text("\n".join(lines) + "\n")
    return ids


def thread_cpu_s(process: psutil.Process) -> dict[str, float]:
    """CPU seconds of one agent so far by part: ``main`` (the tick loop), ``callbacks``
    (other Python threads: Zenoh delivers samples on one), ``zenoh`` (its Rust runtime
    threads, named rx-*, tx-*, net-*, acc-*, app-*)."""
    parts = {"main": 0.0, "callbacks": 0.0, "zenoh": 0.0}
    for thread in process.threads():
        try:
            name = Path(f"/proc/{process.pid}/task/{thread.id}/comm").read_text().strip()
        except OSError:
            continue
        part = "main" if thread.id == process.pid else ("zenoh" if name.split("-")[0] in ZENOH_THREADS else "callbacks")
        parts[part] += thread.user_time + thread.system_time
    return parts


ZENOH_THREADS = {"rx", "tx", "net", "acc", "app"}


LINKS = ("tcp+datagrams", "tcp", "tcp+quic")
"""``tcp+datagrams``: one TCP link per pair for Zenoh, states and beacons as UDP datagrams on
the same port numbers (agent.transport.datagrams; as `tether launch`); ``tcp``: everything on
TCP; ``tcp+quic``: also a QUIC link whose datagrams carry states
(agent.transport.zenoh_config.swarm_endpoints)."""
LEASE_S = 3.0
"""Zenoh lease of the agents with ``tcp+quic`` [s]: a killed agent's QUIC link closes no
socket, so it is gone when its lease runs out (TCP alone: at once)."""


def link_endpoints(link: str, count: int) -> list[tuple[str, ...]]:
    """Each of ``count`` agents' listen endpoints on 127.0.0.1 for links of kind ``link``
    (one of :data:`LINKS`)."""
    from agent.transport.zenoh_config import swarm_endpoints

    if link == "tcp":
        return [(f"tcp/127.0.0.1:{p}",) for p in free_ports(count)]
    if link == "tcp+datagrams":
        return [(f"tcp/127.0.0.1:{p}",) for p in free_dual_ports(count)]
    return [swarm_endpoints("127.0.0.1", p) for p in free_dual_ports(count)]


TOPOLOGIES = ("mesh", "router")
"""``mesh``: every agent a Zenoh peer with an explicit endpoint to every other (a full mesh of
N - 1 sessions each, as `tether launch` runs); ``router``: one `tether router` on this host and
every agent a client of it (one session each, as a router per host would serve the robots of
one machine). States go as datagrams either way (link ``tcp+datagrams``)."""


def run_case(count: int, seconds: float, workdir: Path, signing: bool = True, link: str = "tcp+datagrams",
             topology: str = "mesh", cpu_latency_us: int | None = None) -> dict:
    # The first ``count`` agents run the grid of ``count`` (they expect each other at start-up);
    # the last one joins late (discovery) from the grid of ``count + 1`` and is killed.
    scenario = workdir / f"bench{count}.toml"
    grid_scenario(count, scenario)
    late_scenario = workdir / f"bench{count}-late.toml"
    ids = grid_scenario(count + 1, late_scenario)
    late = ids[-1]
    swarm = f"bench-{os.getpid()}-{count}-{time.monotonic_ns() % 10**6}"
    endpoints = link_endpoints(link, len(ids))
    t0 = math.ceil(time.time() + 3.0 + 0.25 * count)
    group = ProcessGroup()  # like `tether launch`: own process groups, one session
    processes: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}
    fleet = None
    if signing:
        from agent.identity import make_fleet

        fleet = make_fleet(workdir / f"{swarm}-keys", ids, ["operator"], keep=False)

    def trust(robot: str) -> list[str]:
        return ["--insecure"] if fleet is None else ["--key", str(fleet.key(robot)), "--roster", str(fleet.roster)]

    router_endpoint = None
    if topology == "router":
        router_endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
        start_router(group, router_endpoint, workdir / f"{swarm}-router.log")  # its clients after it

    def zenoh_options(index: int) -> list[str]:
        if router_endpoint is not None:
            return ["--mode", "client", "--connect", router_endpoint]
        others = [e for i, pair in enumerate(endpoints) if i != index for e in pair]
        return ["--listen", *endpoints[index], "--connect", *others]

    def start(index: int) -> None:
        robot = ids[index]
        logs[robot] = workdir / f"{swarm}-{robot}.log"
        datagrams = []
        if link == "tcp+datagrams":  # every agent of the case is every other's peer
            addresses = [pair[0].split("/", 1)[1] for pair in endpoints]
            datagrams = ["--datagram-listen", addresses[index], "--datagram-peers",
                         *[a for i, a in enumerate(addresses) if i != index]]
        processes[robot] = group.start(robot, [
            *TETHER, "agent", "--scenario", str(late_scenario if robot == late else scenario), "--id", robot, "--swarm", swarm, "--t0", str(t0),
            *zenoh_options(index), "--dead-after", "2",
            *(["--lease", str(LEASE_S)] if link == "tcp+quic" else []),
            *trust(robot), *datagrams,
            *([] if cpu_latency_us is None else ["--cpu-latency-us", str(cpu_latency_us)]),
            "--log-level", "debug"], logs[robot]).process  # debug: one gather_miss event per missed gather

    try:
        for index in range(count):
            start(index)
        while time.time() < t0 + 2.0:
            time.sleep(0.1)
        handles = {r: psutil.Process(p.pid) for r, p in processes.items()}
        for handle in handles.values():
            handle.cpu_percent(None)
        threads_before = {r: thread_cpu_s(h) for r, h in handles.items()}
        measure_start = time.time()
        time.sleep(seconds)
        cpu = [handle.cpu_percent(None) for handle in handles.values()]
        threads_after = {r: thread_cpu_s(h) for r, h in handles.items()}
        rss = [handle.memory_info().rss / 2**20 for handle in handles.values()]
        measure_end = time.time()
        measured_s = measure_end - measure_start
        ticks_measured = measured_s / 0.1
        split = {part: statistics.mean(
            (threads_after[r].get(part, 0.0) - threads_before[r].get(part, 0.0)) * 1000 / ticks_measured
            for r in handles) for part in ("main", "callbacks", "zenoh")}
        # Discovery: start the late agent, wait until every other agent has seen it.
        spawned = time.time()
        start(count)

        def seen_by_all(event: str, peer: str, after: float) -> float | None:
            times = []
            for robot in ids[:count]:
                hits = [e["ts"] for e in read_events(logs[robot]) if e.get("event") == event
                        and e.get("peer") == peer and e["ts"] >= after]
                if not hits:
                    return None
                times.append(min(hits))
            return max(times)

        deadline = time.time() + 30
        seen = None
        while seen is None and time.time() < deadline:
            time.sleep(0.2)
            seen = seen_by_all("peer_seen", late, spawned)
        late_start = next((e["ts"] for e in read_events(logs[late]) if e.get("event") == "start"), None)
        time.sleep(1.0)
        processes[late].send_signal(signal.SIGKILL)
        killed = time.time()
        processes[late].wait(5)
        gone = None
        deadline = time.time() + 30
        while gone is None and time.time() < deadline:
            time.sleep(0.2)
            gone = seen_by_all("peer_gone", late, killed)
    finally:
        group.stop_all(grace_s=10.0)
    stops = []
    for robot in ids[:count]:
        events = [e for e in read_events(logs[robot]) if e.get("event") == "stopped"]
        stops.append(events[-1])
    ticks = sum(s["ticks"] for s in stops)
    missed = sum(s["gather_misses"] for s in stops)
    # Sustained: gathers missed inside the measurement window (not start-up, the late
    # agent's join and kill, or the shutdown, where neighbours go silent on purpose).
    # A skipped tick (the loop woke a whole tick late) is a missed tick too.
    missed_in_window = sum(
        1 if e.get("event") == "gather_miss" else e.get("skipped", 0)
        for robot in ids[:count] for e in read_events(logs[robot])
        if e.get("event") in ("gather_miss", "ticks_skipped") and measure_start <= e["ts"] <= measure_end)
    skipped = sum(s["skipped_ticks"] for s in stops)
    return {
        "agents": count,
        "signing": "on" if signing else "off",
        "link": link,
        "topology": topology,
        "cpu_latency": "none" if cpu_latency_us is None else f"{cpu_latency_us} us",
        "measured_s": round(measured_s, 1),
        "latency_p50_ms": round(statistics.median(s["latency_p50_ms"] for s in stops), 3),
        "latency_p99_ms": max(s["latency_p99_ms"] for s in stops),
        "jitter_p50_ms": round(statistics.median(s["jitter_p50_ms"] for s in stops), 3),
        "jitter_p99_ms": max(s["jitter_p99_ms"] for s in stops),
        "gather_missed_pct": round(100.0 * missed_in_window / (count * ticks_measured), 2),
        "gather_missed_run_pct": round(100.0 * missed / max(ticks, 1), 2),
        "skipped_ticks": skipped,
        "cpu_pct_per_agent": round(statistics.mean(cpu), 1),
        "cpu_main_ms_per_tick": round(split["main"], 2),
        "cpu_callbacks_ms_per_tick": round(split["callbacks"], 2),
        "cpu_zenoh_ms_per_tick": round(split["zenoh"], 2),
        "cpu_total_ms_per_tick": round(sum(split.values()), 2),
        "rss_mb_per_agent": round(max(rss), 1),
        "discovery_from_spawn_s": None if seen is None else round(seen - spawned, 2),
        "discovery_from_session_s": None if seen is None or late_start is None else round(seen - late_start, 2),
        "kill_detect_s": None if gone is None else round(gone - killed, 2),
    }


COLUMNS = [
    ("agents", "agents"), ("topology", "topology"), ("link", "link"), ("signing", "signing"), ("cpu_latency", "CPU latency request"), ("latency_p50_ms", "latency p50 [ms]"), ("latency_p99_ms", "latency p99 [ms]"),
    ("jitter_p50_ms", "jitter p50 [ms]"), ("jitter_p99_ms", "jitter p99 [ms]"),
    ("gather_missed_pct", "gather missed [%]"), ("gather_missed_run_pct", "gather missed, whole run [%]"),
    ("skipped_ticks", "skipped ticks"),
    ("cpu_pct_per_agent", "CPU/agent [%]"), ("cpu_main_ms_per_tick", "CPU main [ms/tick]"),
    ("cpu_callbacks_ms_per_tick", "CPU callbacks [ms/tick]"), ("cpu_zenoh_ms_per_tick", "CPU Zenoh [ms/tick]"),
    ("cpu_total_ms_per_tick", "CPU total [ms/tick]"),
    ("rss_mb_per_agent", "RSS/agent max [MB]"),
    ("discovery_from_spawn_s", "discovery from spawn [s]"), ("discovery_from_session_s", "discovery from session [s]"),
    ("kill_detect_s", "kill detected by all [s]"),
]


def markdown(rows: list[dict], seconds: float, busy_before_pct: float | None = None) -> str:
    header = "| " + " | ".join(title for _, title in COLUMNS) + " |"
    rule = "|" + "|".join("---:" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join("-" if row[key] is None else str(row[key]) for key, _ in COLUMNS) + " |" for row in rows]
    cpu_count = psutil.cpu_count()
    notes = [
        "",
        f"Measured by `bench/runtime.py` on {platform.machine()} with {cpu_count} CPU(s)"
        + (f" ({busy_before_pct:.0f} % busy in the 3 s before the first case)" if busy_before_pct is not None else "")
        + f", {seconds:.0f} s per case, 10 Hz ticks, real `tether agent` processes on loopback (explicit endpoints, "
        "no multicast; topology `mesh`: every agent a Zenoh peer of every other, `router`: one `tether router`, "
        "every agent its client; link `tcp+datagrams`: states as UDP datagrams to every other agent, as `tether launch`). Latency: receive time minus the sender's publish time of fresh states "
        "(same clock). Jitter: how late each tick started. Gather missed: ticks where some linked neighbour's "
        "tick-k state had not arrived by the 0.4 h deadline, plus ticks skipped, in the measurement window (whole run: also "
        "start-up, the late agent's join and kill, and the shutdown). Discovery: a new agent until every other agent "
        "logged `peer_seen` (tick resolution, 0.1 s). Kill: SIGKILL until every other agent logged `peer_gone` "
        "(liveliness; `neighbour_dead` follows `dead_after` later). As configured from a scenario, agents publish "
        "at phases spread over 0.48 h before the tick and, once moving, follow only robots within reach "
        "(the grid contracts under the consensus law, so that set grows during the run). Agents share the bench's session (own "
        "process groups), so the kernel schedules them in one autogroup, as `tether launch` does; with one "
        "session per agent (25 autogroups) 88-92 % of the 25-agent ticks missed the gather. CPU main / callbacks / Zenoh: one agent's "
        "CPU per tick in its tick loop, its other Python threads (Zenoh delivers samples on one; the datagram "
        "receiver is one) and Zenoh's Rust threads (psutil per thread, mean over agents). Signing on: every state, beacon and truth signed "
        "(Ed25519, PyNaCl) and every received one verified against the case's roster, as `tether launch` runs; "
        "off: `--insecure`. CPU latency request: none, or every agent run with `--cpu-latency-us` (a Linux PM QoS "
        "request held while it runs, agent.cpu_latency: idle CPUs stay out of idle states slower to leave). "
        "Latency and jitter p99: the worst agent's. "
        "Targets: latency p99 < 5 ms and jitter p99 < 5 ms at 9 agents, 25 agents with < 1 % missed ticks, "
        "RSS < 80 MB per agent.",
    ]
    return "\n".join([header, rule, *body, *notes])


def write_docs(text: str) -> None:
    path = ROOT / "docs" / "benchmarks.md"
    start, end = "<!-- bench:runtime -->", "<!-- /bench:runtime -->"
    current = path.read_text() if path.exists() else "# Benchmarks\n"
    section = f"{start}\n## Agent runtime (`bench/runtime.py`)\n\n{text}\n{end}"
    if start in current and end in current:
        before, rest = current.split(start, 1)
        _, after = rest.split(end, 1)
        current = before + section + after
    else:
        current = current.rstrip("\n") + "\n\n" + section + "\n"
    path.write_text(current)


def main() -> int:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[3, 9, 25])
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement time per case [s]")
    parser.add_argument("--repeats", type=int, default=1, metavar="K",
                        help="run each case K times, one row each (the spread shows how close to saturation it is)")
    parser.add_argument("--keep-logs", type=Path, metavar="DIR", help="write the agents' logs here (default: a temporary directory)")
    parser.add_argument("--signing", nargs="+", choices=["on", "off"], default=["on"],
                        help="sign and verify every message (on, as tether launch), --insecure (off), or both rows")
    parser.add_argument("--link", nargs="+", choices=LINKS, default=["tcp+datagrams"],
                        help="links between the agents: tcp+datagrams (Zenoh on TCP, states as UDP datagrams, as "
                             "tether launch), tcp (everything on Zenoh's TCP) or tcp+quic (states as QUIC datagrams); "
                             "several: one row each")
    parser.add_argument("--topology", nargs="+", choices=TOPOLOGIES, default=["mesh"],
                        help="mesh (every agent a peer of every other, as tether launch) or router (one router on "
                             "this host, agents its clients); several: one row each")
    parser.add_argument("--cpu-latency", nargs="+", default=["none"], metavar="US|none",
                        help="run the agents with --cpu-latency-us US (a PM QoS request: idle CPUs stay out of "
                             "slower idle states), or none; several: one row each")
    parser.add_argument("--write-docs", action="store_true", help="update docs/benchmarks.md")
    args = parser.parse_args()
    rows = []
    busy_before_pct = psutil.cpu_percent(interval=3.0)  # is anything else running?
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    try:
        latencies = [None if text == "none" else int(text) for text in args.cpu_latency]
    except ValueError:
        parser.error(f"--cpu-latency: each value must be an integer number of microseconds or none, got {args.cpu_latency}")
    with tempfile.TemporaryDirectory(prefix="tether-bench-") as directory:
        workdir = (args.keep_logs if args.keep_logs is not None else Path(directory)).resolve()
        workdir.mkdir(parents=True, exist_ok=True)
        for count in args.agents:
            for _ in range(args.repeats):
                for signing, link, topology, latency in ((s, k, t, c) for s in args.signing for k in args.link
                                                         for t in args.topology for c in latencies):
                    row = run_case(count, args.seconds, workdir, signing == "on", link, topology, latency)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    text = markdown(rows, args.seconds, busy_before_pct)
    print(text)
    if args.write_docs:
        write_docs(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
