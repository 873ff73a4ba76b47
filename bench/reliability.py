"""Reliability suite: faults, kernel packet loss and hostile input, as one table.

    .venv/bin/python bench/reliability.py --write docs/reliability.md [--trials N] [--fuzz 100000]

Every row runs real ``tether agent`` processes and a ``tether monitor`` (paper9-fast: 9
agents, guarded fast law, two obstacles; the CAN rows paper3-p3dx-can, whose p1 drives
simulated ODrives over a python-can bus) and reports the monitor's ground-truth metrics plus
what the agents logged. Rows marked netns need root (network namespaces, nftables); they are
skipped elsewhere, with the reason in the table. Fuzz counts come from sim/lab/fuzzing.py.
"""
from __future__ import annotations

import contextlib
import json
import math
import re
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

from agent.cli import OneLineArgumentParser
from sim.lab import fuzzing, netns
from sim.lab.recording import load_mcap
from sim.lab.canlab import agent_stop_run
from sim.lab.swarmlab import TETHER, SwarmRun, drive_fault_run, router_restart_run

ROOT = Path(__file__).resolve().parents[1]

SCENARIO = ROOT / "scenarios" / "paper9-fast.toml"
DURATION_S = 40.0
STARTUP_S = 8.0
"""Kernel-loss rows: wall seconds from starting the processes to tick 0."""


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")[:60]


KEEP_LOGS = False
"""--log-dir given: agents log at debug level (gather misses per tick) and the monitor records MCAP."""


def _mcap(workdir: Path) -> Path | None:
    return workdir / "monitor.mcap" if KEEP_LOGS else None


def _agent_args() -> dict[str, list[str]]:
    return {"*": ["--log-level", "debug"]} if KEEP_LOGS else {}


def _ids() -> list[str]:
    from agent.scenario import load_scenario

    return list(load_scenario(SCENARIO).ids())


def fault_free(workdir: Path) -> dict[str, Any]:
    with SwarmRun(workdir, SCENARIO, mcap=_mcap(workdir), agent_args=_agent_args(), duration_s=DURATION_S) as run:
        run.start()
        return run.summary(run.wait_result(DURATION_S + 60))


def kernel_loss(percent: int, rto_min_ms: int | None = None, dead_after_s: float | None = None,
                overrides: dict[str, Any] | None = None, links: str = "tcp+datagrams") -> Callable[[Path], dict[str, Any]]:
    def trial(workdir: Path) -> dict[str, Any]:
        ids = _ids()
        with netns.NetnsLab([*ids, "mon"], tcp_rto_min_ms=rto_min_ms) as lab:
            lab.set_loss(percent, ids, exempt=["mon"])
            with SwarmRun(workdir, SCENARIO, mcap=_mcap(workdir), agent_args=_agent_args(), lab=lab,
                          duration_s=DURATION_S, startup_s=STARTUP_S, dead_after_s=dead_after_s,
                          config_overrides=overrides, links=links) as run:
                run.start()
                row = run.summary(run.wait_result(DURATION_S + 60))
                counts = [lab.counters(n) for n in ids]
                row["kernel_dropped"] = sum(c.get("dropped", 0) for c in counts)
                row.update(_bring_up(run))
        # Which link carried what the agents received (after the drop): TCP (Zenoh), or UDP
        # (datagram states, or a QUIC link's datagrams).
        for proto in ("tcp", "udp"):
            row[f"{proto}_kbytes_in"] = round(sum(c.get(f"{proto}_bytes", 0) for c in counts) / 1000)
        return row
    return trial


def _bring_up(run: SwarmRun) -> dict[str, Any]:
    """When the agents' processes were up and when every agent had heard every other, robot
    time [s] (negative: before tick 0). ``late_start_s`` > 0 means a process started after
    tick 0 (a machine too busy for the trial); ``all_peers_seen_s`` None: some pair never met."""
    opened, heard = [], []
    for robot in run.ids:
        events = run.events(robot)
        opened += [e["ts"] for e in events if e.get("event") == "hal_open"][:1]
        seen = {}
        for e in events:
            if e.get("event") == "peer_seen":
                seen.setdefault(e.get("peer"), e["ts"])
        heard.append(max(seen.values()) if len(seen) == len(run.ids) - 1 else None)
    t0 = run.t0 or 0.0
    return {"late_start_s": round(max(opened) - t0, 1) if opened else None,
            "all_peers_seen_s": None if None in heard or not heard else round(max(heard) - t0, 1)}


def partition(workdir: Path) -> dict[str, Any]:
    """Kernel-level partition {r1..r4} | {r5..r9} from robot time 2 s for 10 s, then heal."""
    ids = _ids()
    with netns.NetnsLab([*ids, "mon"]) as lab:
        with SwarmRun(workdir, SCENARIO, mcap=_mcap(workdir), agent_args=_agent_args(), lab=lab, duration_s=DURATION_S, startup_s=8.0) as run:
            run.start()
            run.wait_robot_time(2.0, 60)
            lab.partition([ids[:4], ids[4:]])  # the monitor (not in a group) hears everyone
            time.sleep(10.0)
            lab.heal()
            return run.summary(run.wait_result(DURATION_S + 60))


def sigkill_restart(workdir: Path) -> dict[str, Any]:
    """SIGKILL r5 at robot time 3 s, restart it 3 s later where it stood."""
    from agent.transport import Transport, TransportConfig

    with SwarmRun(workdir, SCENARIO, mcap=_mcap(workdir), agent_args=_agent_args(), duration_s=DURATION_S, dead_after_s=2.0, extra_nodes=["obs"]) as run:
        run.start()
        config = TransportConfig(listen=(run.endpoints["obs"],), multicast_scouting=False,
                                 connect=tuple(e for n, e in run.endpoints.items() if n != "obs"))
        with Transport(config, run.swarm, None, subscribe_truth=True) as observer:
            run.wait_robot_time(3.0, 60)
            run.kill("r5", signal.SIGKILL)
            time.sleep(0.5)
            pos = observer.latest_truths()["r5"][0].pos
            time.sleep(2.5)
            run.start_agent("r5", "--position", str(pos[0]), str(pos[1]), log_name="r5-restarted")
            return run.summary(run.wait_result(DURATION_S + 60))


def slow_agent(workdir: Path) -> dict[str, Any]:
    """r5 CPU-starved: SIGSTOP 150 ms / SIGCONT 150 ms for the whole run."""
    with SwarmRun(workdir, SCENARIO, mcap=_mcap(workdir), agent_args=_agent_args(), duration_s=DURATION_S) as run:
        run.start()
        process = run.processes["r5"]
        while not run.result_path.is_file() and run.processes["monitor"].poll() is None:
            process.send_signal(signal.SIGSTOP)
            time.sleep(0.15)
            process.send_signal(signal.SIGCONT)
            time.sleep(0.15)
        return run.summary(run.wait_result(30))


def rogue(workdir: Path) -> dict[str, Any]:
    """A rogue process publishes on r5's state key for the whole run: NaN positions, replays
    of r5's real states (old seq), 20 m teleports (with a plausible and with a forged future
    timestamp) and garbage. Every agent must reject them (counted) and behave as without."""
    import subprocess

    with SwarmRun(workdir, SCENARIO, mcap=_mcap(workdir), agent_args=_agent_args(), duration_s=DURATION_S,
                  extra_nodes=["rogue"]) as run:
        run.start()
        rogue_log = (workdir / "rogue.out").open("w")
        process = subprocess.Popen([sys.executable, "-m", "sim.lab.rogue", "--swarm", run.swarm,
                                    "--victim", "r5", "--seconds", str(DURATION_S + 10), *run.network("rogue"),
                                    *(["--datagram-peers", *run.datagram_addresses.values()] if run.datagram_addresses else [])],
                                   stdout=rogue_log, stderr=subprocess.STDOUT, cwd=ROOT)
        try:
            result = run.wait_result(DURATION_S + 60)
        finally:
            process.terminate()
            process.wait(15)
            rogue_log.close()
        run.stop_all()  # the agents' `stopped` events carry the rejection counters
        row = run.summary(result)
        row["rogue"] = (workdir / "rogue.out").read_text()[-400:]
        rejected: dict[str, int] = {}
        for counts in row["rejected"].values():
            for reason, n in counts.items():
                rejected[reason] = rejected.get(reason, 0) + n
        row["note"] = "rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items()))
        return row


def estop_during_motion(workdir: Path) -> dict[str, Any]:
    """`tether estop` at robot time 3 s, while every robot moves: each robot's truth must stop
    changing within 2 ticks of the e-stop reaching the monitor (truth of every tick, MCAP)."""
    import subprocess

    mcap = workdir / "monitor.mcap"
    with SwarmRun(workdir, SCENARIO, mcap=mcap, agent_args=_agent_args(), duration_s=8.0, extra_nodes=["estop"]) as run:
        run.start()
        run.wait_robot_time(3.0, 60)
        out = subprocess.run([*TETHER, "estop", "--swarm", run.swarm, "--no-multicast-scouting",
                              *[a for e in run.endpoints.values() for a in ("--connect", e)]],
                             cwd=ROOT, capture_output=True, text=True, timeout=30)
        row = run.summary(run.wait_result(60))
        t0 = run.t0
        run.stop_all()
        latched = {r: (run.events(r, "estop_latched") or [{}])[0].get("tick") for r in run.ids}
    truth, _ = load_mcap(mcap, 0.1, t0)
    lags = {}
    for robot in _ids():
        if latched.get(robot) is None:
            lags[robot] = math.inf  # never latched: a failure
            continue
        estop_tick = latched[robot]  # the tick in which the robot's transport had the e-stop
        ticks = sorted(k for k in truth if robot in truth[k])
        last_move = max((k for a, k in zip(ticks, ticks[1:])
                         if math.dist(truth[a][robot]["pos"], truth[k][robot]["pos"]) > 1e-6), default=None)
        lags[robot] = None if last_move is None else round(last_move - estop_tick, 2)
    worst = max(v for v in lags.values() if v is not None)
    row.update(estop_exit=out.returncode, stop_ticks=lags, converged=worst <= 2.0,
               note=f"e-stop: last truth motion at most {worst:.0f} ticks after the tick that latched it "
                    "(converged column = stopped within 2 ticks)")
    return row


def clock_offset(offset_s: float) -> Callable[[Path], dict[str, Any]]:
    """r5's clock lags the swarm's by ``offset_s``: its ticks start that much later."""
    def trial(workdir: Path) -> dict[str, Any]:
        with SwarmRun(workdir, SCENARIO, mcap=_mcap(workdir), agent_args=_agent_args(), duration_s=DURATION_S,
                      t0_offset_s={"r5": offset_s}) as run:
            run.start()
            return run.summary(run.wait_result(DURATION_S + 60))
    return trial


def router_restart(workdir: Path) -> dict[str, Any]:
    """Every agent and the monitor are Zenoh clients of one `tether router`; the router is
    SIGKILLed at robot time 3 s and back on the same endpoint 4 s later."""
    row = router_restart_run(workdir, SCENARIO, kill_at_robot_s=3.0, down_s=4.0, duration_s=DURATION_S,
                             result_timeout_s=DURATION_S + 60, mcap=_mcap(workdir), agent_args=_agent_args())
    seen = row["router_events"].values()
    both = sum(events[:2] == ["isolated", "reconnected"] for events in seen)
    dead = sum(events.count("neighbour_dead") for events in seen)
    row["note"] = (f"router down 4 s from robot time 3 s; agents that logged isolated, then reconnected: "
                   f"{both}/{len(row['router_events'])}, neighbour_dead events: {dead}")
    return row


CAN_FAULT_AT_S = 21.5
"""Robot time of a drive fault: p1 moving fast (the paper's law speeds up late)."""


def can_drives(fault: str | None) -> Callable[[Path], dict[str, Any]]:
    """paper3-p3dx-can: p1 on can-odrive against simulated ODrives (`tether drives`), p2, p3
    on sim-p3dx; ``fault`` injected into the drives at robot time 21.5 s (None: none)."""
    def trial(workdir: Path) -> dict[str, Any]:
        run, row, reports = drive_fault_run(workdir, fault, at_robot_s=CAN_FAULT_AT_S, duration_s=DURATION_S,
                                            mcap=_mcap(workdir), agent_args=_agent_args())
        row["drives"] = reports
        if fault is not None:
            faults = run.events("p1", "hal_fault")
            zero = reports.get("setpoints_zero", {}).get("after_s")
            held = (run.events("p1", "stopped") or [{}])[-1].get("hal_fault_ticks")
            driving = reports.get("fault_injected", {}).get("recent_input_velocity_max_rev_s")
            row["note"] = (f"p1: wheels commanded up to {'?' if driving is None else f'{driving:.2f}'} rev/s "
                           "in the second before the fault, "
                           f"hal_fault {faults[0]['reason'] if faults else 'never logged'!r}, wheels commanded zero "
                           f"{'?' if zero is None else f'{zero:.2f}'} s after the fault, held {held} ticks")
        return row
    return trial


def _p1_largest_step_m(mcap: Path, t0: float) -> float | None:
    """The largest distance p1's consecutive states moved per tick [m] (from the MCAP)."""
    _, states = load_mcap(mcap, 0.1, t0)
    track = sorted((tick, entry["p1"]["pos"]) for tick, entry in states.items() if "p1" in entry)
    steps = [math.dist(a, b) / (kb - ka) for (ka, a), (kb, b) in zip(track, track[1:]) if kb > ka]
    return max(steps) if steps else None


def can_encoders(fault: str) -> Callable[[Path], dict[str, Any]]:
    """paper3-p3dx-can; at robot time 21.5 s, while p1 drives, the drives silence their
    encoder estimates (``encoder_stop``, heartbeats go on) or send one corrupt estimate of
    1e30 turns on node 0 (``encoder_corrupt``)."""
    def trial(workdir: Path) -> dict[str, Any]:
        mcap = workdir / "monitor.mcap"
        run, row, reports = drive_fault_run(workdir, fault, at_robot_s=CAN_FAULT_AT_S, duration_s=DURATION_S,
                                            mcap=mcap, agent_args=_agent_args())
        row["drives"] = reports
        faults = run.events("p1", "hal_fault")
        held = (run.events("p1", "stopped") or [{}])[-1].get("hal_fault_ticks")
        driving = reports.get("fault_injected", {}).get("recent_input_velocity_max_rev_s")
        step = _p1_largest_step_m(mcap, run.t0)
        row["p1_largest_step_m"] = step
        note = (f"p1: wheels commanded up to {'?' if driving is None else f'{driving:.2f}'} rev/s in the second "
                f"before; hal_fault {faults[0]['reason'] if faults else 'never logged'!r}")
        if fault == "encoder_stop":
            zero = reports.get("setpoints_zero", {}).get("after_s")
            note += (f", wheels commanded zero {'?' if zero is None else f'{zero:.3f}'} s after the silence "
                     f"(freshness bound 0.05 s + one heartbeat period 0.1 s), held {held} ticks")
        row["note"] = note + (f"; largest step of p1's states {step:.3f} m per tick (V h = 0.08 m)" if step else "")
        return row
    return trial


def can_agent_stopped(sig: int) -> Callable[[Path], dict[str, Any]]:
    """paper3-p3dx-can; from robot time 21.5 s, once p1's wheels turn faster than 0.1
    turn/s, p1's agent process is SIGKILLed (or SIGSTOPped, continued 2 s later): the drives
    must stop by themselves (their watchdog, armed by the agent on start)."""
    def trial(workdir: Path) -> dict[str, Any]:
        run, row, measured = agent_stop_run(workdir, sig, duration_s=DURATION_S, at_robot_s=CAN_FAULT_AT_S,
                                            min_speed_rev_s=0.1, mcap=_mcap(workdir), agent_args=_agent_args())
        row["drives"] = measured
        expired = measured["watchdog_expired_after_s"]
        speeds = ", ".join(f"{v:.2f}" for v in measured["velocity_at_signal_rev_s"])
        zero, error = measured["zero_velocity_after_s"], measured["heartbeat_error_after_s"]
        note = (f"p1 {signal.Signals(sig).name} with wheels at {speeds} turn/s: the drives' watchdogs (armed "
                f"{measured['armed_timeout_s']} s by the agent) expired "
                f"{max(expired.values()) if expired else float('nan'):.3f} s after it, heartbeats reported "
                f"WATCHDOG_TIMER_EXPIRED {'?' if error is None else f'{error:.3f}'} s, both axes at zero velocity "
                f"{'?' if zero is None else f'{zero:.3f}'} s")
        if sig == signal.SIGSTOP:
            faults = run.events("p1", "hal_fault")
            note += f"; continued 2 s later, p1 logged hal_fault {faults[0]['reason'] if faults else 'never'!r} and held"
        row["note"] = note
        return row
    return trial


def rows(netns_ok: bool) -> list[tuple[str, str, Callable[[Path], dict[str, Any]] | None]]:
    # As `tether launch`: Zenoh on one TCP link per pair, states and beacons as UDP datagrams
    # (agent.transport.datagrams), every setting at its default.
    netns_rows = [(f"kernel loss {p} % (netns, datagram states)", f"{p} %", kernel_loss(p) if netns_ok else None)
                  for p in (0, 10, 30, 50)]
    # For comparison, states on Zenoh's TCP link as before the datagrams, with the settings
    # lossy TCP links needed: TCP's minimum retransmission timeout at 20 ms (the default
    # 200 ms turns each lost segment into 2+ ticks of silence; Findings) and dead_after above
    # the longest silence (10 s: at the 2 s default, 30 % loss made agents declare live
    # neighbours dead and drop their links).
    netns_rows.append(("kernel loss 30 % (netns, states on TCP, rto_min 20 ms, dead_after 10 s)", "30 %",
                       kernel_loss(30, rto_min_ms=20, dead_after_s=10.0, links="tcp") if netns_ok else None))
    return [("fault-free (loopback)", "0", fault_free), *netns_rows,
            ("partition 4|5 for 10 s, heal (netns)", "0", partition if netns_ok else None),
            ("SIGKILL one agent, restart (loopback)", "0", sigkill_restart),
            ("slow agent: SIGSTOP/SIGCONT 150/150 ms", "0", slow_agent),
            ("clock of r5 lags 50 ms (loopback)", "0", clock_offset(0.05)),
            ("clock of r5 lags 2 ticks (loopback)", "0", clock_offset(0.2)),
            ("e-stop during motion (loopback)", "0", estop_during_motion),
            ("rogue publisher on r5's key (loopback)", "0", rogue),
            ("router restart (client mode): SIGKILL, back 4 s later (loopback)", "0", router_restart),
            ("CAN drives fault-free (paper3-p3dx-can, loopback)", "0", can_drives(None)),
            ("CAN drive heartbeat loss on p1 (paper3-p3dx-can, loopback)", "0", can_drives("heartbeat_stop")),
            ("CAN drive axis error on p1 (paper3-p3dx-can, loopback)", "0", can_drives("axis_error")),
            ("CAN agent p1 SIGKILL mid-motion (paper3-p3dx-can, loopback)", "0", can_agent_stopped(signal.SIGKILL)),
            ("CAN agent p1 SIGSTOP mid-motion (paper3-p3dx-can, loopback)", "0", can_agent_stopped(signal.SIGSTOP)),
            ("CAN encoders silenced on p1 (paper3-p3dx-can, loopback)", "0", can_encoders("encoder_stop")),
            ("CAN corrupt encoder frame on p1 (paper3-p3dx-can, loopback)", "0", can_encoders("encoder_corrupt"))]


def main(argv: list[str] | None = None) -> int:
    from rich.console import Console
    from rich.progress import Progress

    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", type=Path, help="write the markdown report here")
    parser.add_argument("--trials", type=int, default=1)
    parser.add_argument("--fuzz", type=int, default=100_000, help="fuzzed inputs in total")
    parser.add_argument("--only", help="run only rows whose name contains this (with --write: the other rows "
                                       "are kept from the report's JSON)")
    parser.add_argument("--log-dir", type=Path, metavar="DIR",
                        help="keep every trial's agent/monitor logs, result and MCAP in DIR/<row>-<n>/ "
                             "(default: a temporary directory, deleted)")
    args = parser.parse_args(argv)
    console = Console(stderr=True)
    global KEEP_LOGS
    KEEP_LOGS = args.log_dir is not None
    reason = netns.missing_requirements()
    plan = [r for r in rows(reason is None) if not args.only or args.only in r[0]]
    table: list[dict[str, Any]] = []
    with Progress(console=console) as progress:
        task = progress.add_task("reliability", total=len(plan) * args.trials + 1)
        for name, loss, trial in plan:
            results = []
            for n in range(args.trials):
                progress.update(task, description=f"{name} [{n + 1}/{args.trials}]")
                if trial is not None:
                    with contextlib.ExitStack() as stack:
                        if args.log_dir is not None:
                            workdir = args.log_dir / f"{_slug(name)}-{n + 1}"
                            workdir.mkdir(parents=True, exist_ok=True)
                        else:
                            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="tether-rel-")))
                        try:
                            results.append(trial(workdir))
                        except Exception as error:  # noqa: BLE001 - a failed trial is a row too
                            results.append({"error": f"{type(error).__name__}: {error}"[:200]})
                        if args.log_dir is not None:
                            results[-1]["log_dir"] = str(workdir)
                progress.advance(task)
            table.append({"fault": name, "loss": loss, "trials": results,
                          "skipped": None if trial is not None else reason})
        progress.update(task, description=f"fuzzing {args.fuzz} inputs")
        fuzz = [r.as_dict() for r in fuzzing.fuzz_all(args.fuzz)]
        progress.advance(task)
    if args.write:
        written = table if not args.only else merged_rows(table, load_rows(args.write.with_suffix(".json")),
                                                           [name for name, _, _ in rows(reason is None)])
        report = render(written, fuzz)
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(report + kept_sections(args.write))
        (args.write.with_suffix(".json")).write_text(json.dumps({"rows": written, "fuzz": fuzz}, indent=1))
    else:
        report = render(table, fuzz)
    print(report)
    ok = all(not r.get("error") and r["links_broken"] == 0 and r["obstacle_hits"] == 0 and r["collisions"] == 0
             for row in table for r in row["trials"]) and all(f["crashes"] == 0 for f in fuzz)
    return 0 if ok else 1


def load_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of an earlier report's JSON (``[]`` if there is none or it is not one)."""
    try:
        rows_before = json.loads(path.read_text())["rows"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    return [row for row in rows_before if isinstance(row, dict) and isinstance(row.get("fault"), str)]


def merged_rows(new: list[dict[str, Any]], old: list[dict[str, Any]], order: list[str]) -> list[dict[str, Any]]:
    """The report's rows after a run of some of them (``--only``): each row just run replaces
    the earlier one of its name, the others stay as they were; in the suite's ``order``, then
    earlier rows the suite no longer has (so nothing measured is lost silently)."""
    by_name = {row["fault"]: row for row in old}
    by_name.update({row["fault"]: row for row in new})
    ordered = [by_name.pop(name) for name in order if name in by_name]
    return ordered + [row for row in old if row["fault"] in by_name]


KEPT_SECTIONS = (("<!-- trust -->", "<!-- /trust -->"),)
"""Sections of docs/reliability.md written by other tests and kept when the file is rewritten
(the trust table: tests/test_attacks.py, tests/test_acl_peers.py)."""


def kept_sections(path: Path) -> str:
    """The :data:`KEPT_SECTIONS` of the file there now, to append to its new text."""
    try:
        old = path.read_text()
    except OSError:
        return ""
    kept = []
    for start, end in KEPT_SECTIONS:
        if start in old and end in old.split(start, 1)[1]:
            kept.append(start + old.split(start, 1)[1].split(end, 1)[0] + end)
    return "".join(f"\n\n{section}\n" for section in kept)


FINDINGS = """## Findings (kernel-loss link breaks, 50 % loss)

Measured with `bench/reliability.py --only "kernel loss" --log-dir /tmp/reliability-logs/...`
(agents at debug level, monitor MCAP) and `bench/inspect_breaks.py FOLDER`, which joins every
`link_broken` event with the truth and state messages of the same tick.

- **The "links broken" of the earlier 10-30 % rows were not broken links.** In 3 of 3 trials
  at 30 % every `link_broken` came from an agent dropping a *one-sided* link that the other
  robot never listed (r1-r4 at ticks 27 and 143, r2-r5 at tick 78, r3-r5 at tick 88; true
  distances 4.06-4.21 m, the other side first listed the link 15-120 ticks later or never).
  The guard does not guarantee a link before the handshake (docs/design.md, Guard), and the
  monitor counts established links only (docs/design.md, Result metrics). The largest true distance of any established pair (both list each
  other in their tick-k states, truths of tick k) was 4.015 m < r - 2 margin = 4.03 m. The
  harness had counted every agent `link_broken` event; it now counts breaks of links both
  sides listed (and the monitor's truth count) and reports one-sided drops apart.
- **Why the handshake never completed, and why 30 % did not converge (runtime; fixed).**
  Start-up used to wait for one tick whose gather heard *every* peer's fresh state; at 30 %
  kernel loss over TCP that never happened (gather misses on 386-408 of 411 ticks per robot),
  so after `startup_ticks` a robot moved without having heard some neighbour. Initial pairs
  at d = 4.0 m = r - omega could then never link again (hysteresis); where that pair was the
  only bridge (r4-r5 in one trial) the established graph was never connected. Now
  (agent/runtime.py) a robot holds before its first move until every peer it can hear and
  every expected peer (`expected_peers` in AgentConfig: the scenario's other robots, so a
  peer whose session comes up late is not left behind) has been heard at least once, from
  its latest state of any age (exact: nobody moves during start-up), and every link is
  confirmed (the neighbour lists this robot back); start-up links form at d < r from those
  states. `startup_ticks` (default 100) bounds the wait; a `startup_timeout` warning then
  names the unheard and unconfirmed peers.
- **Motion beyond the planned step (runtime; fixed).** The truth showed per-tick steps up to
  0.168 m at V h = 0.1 m: a late tick (up to 99 ms late on the 2 shared cores) kept the robot
  on its previous command during the lateness and the gather. Now tick k's step runs from its
  gather deadline for exactly one tick and the base stops there; the tick's state and
  decision use the point where the step in progress ends (agent/runtime.py `_command`,
  `_step_end_position`), so each step is a segment inside the convex set the guard planned.
- **50 %: neighbours declared dead.** Over TCP at 50 % each way a peer is silent for 12 s,
  Zenoh's 10 s lease closes the session, the token goes, and after `dead_after` (2 s) the
  link is removed (91 `peer_gone`/`neighbour_dead` events in one trial), so
  `connected_throughout` is false though no link stretched. That is the rule (docs/design.md,
  Wire format: token gone AND silent); for a lossy deployment it must be longer than the longest outage
  a live robot has: the 50 % row runs with `dead_after_s = 60` and `transport.lease_s = 60`
  (robot-config settings; the agents hold while silent, which is safe). Measured with it,
  before the start-up fix above: no `neighbour_dead`, no broken link; `connected_throughout`
  still false because the start-up handshake never completed (the established graph was
  never connected).

## Findings (fault rows)

- **Rogue publisher (fixed).** A forged state with `t + 1e4` s and `seq + 1e6` used to pass
  `StateDecoder`'s jump check (reach = max_speed x elapsed on the *sender's* clock), hijack
  r5's id and break its links. A state stamped more than 1 s ahead of the receiver's robot
  clock is now rejected (`future_time`, agent/messages.py); NaN, replays (old seq),
  teleports and garbage are rejected and counted by reason (the row's note). TLS + ACL
  (tests/test_tls.py) keep such a publisher off the network in a deployment.
- **E-stop during motion:** the row's converged column means every robot's truth stopped
  moving within 2 ticks of the tick whose e-stop check saw the latch; the note gives the
  measured worst case.
- **Clock lag:** r5's ticks start 50 ms / 200 ms late (`--t0` shifted). r5 publishes at phase
  -0.21 h (paper9-fast's spread), so at 50 ms its states reach the others about 29 ms into
  their ticks, before the 40 ms gather deadline; at 2 ticks the lagging robot takes the
  others' 200 ms old states for fresh, which the guard does not budget for. A lag past the
  deadline used to deadlock a 3-robot line (robots outside their stale-shrunk disks held);
  they now step toward the neighbour inside the guard's ray set, and
  tests/test_faults_integration.py asserts that a 70 ms lag converges there. Ticks should be
  numbered from a synchronised clock (docs/design.md, One tick).
- **SIGKILL/restart:** `connected_throughout` false by design (the killed robot is declared
  dead and its links removed).
- **Router restart (client mode):** every agent and the monitor are clients of one
  `tether router`, SIGKILLed at robot time 3 s and restarted on the same endpoint 4 s later.
  While no router is reachable an agent is cut off from every peer at once: it logs
  `isolated`, declares nobody dead and holds on its stale links, then logs `reconnected`
  and goes on (the note counts both events and any `neighbour_dead`).
- **CAN drive faults:** paper3-p3dx-can, p1 on `can-odrive` against simulated ODrives
  (`tether drives`, python-can udp_multicast). At robot time 21.5 s, while p1 drives, the
  drives stop their heartbeats (SIGUSR1; detected after 5 heartbeat periods, 0.5 s) or put
  the left axis in DRV_FAULT (SIGUSR2; the next heartbeat carries it). p1 logs `hal_fault`,
  commands its wheels to zero and holds (state mode `hold`) to the end of the run, still
  publishing; p2 and p3 keep their links to it. The note gives the drives' measured time to
  zero setpoints; tests/test_integration_hal.py asserts it is within detection + 2 ticks.
- **CAN agent SIGKILL / SIGSTOP (issue 13):** from robot time 21.5 s, once p1's wheels turn
  faster than 0.1 turn/s, p1's agent process is SIGKILLed (or SIGSTOPped and continued 2 s
  later). Nothing feeds the drives any more; the watchdog p1 armed in each of them on start
  (`drive_watchdog_s` 0.3 s, RxSdo writes read back) disarms both axes and they come to rest
  by themselves (the note: seconds after the signal, as the drives report it and as a third
  node on the bus hears it; tests/test_drive_watchdog.py asserts the bounds). Before, node 0
  kept reporting 0.274 turn/s for the 3 s watched. SIGKILL: p2 and p3 declare p1 dead, so
  `connected_throughout` is false by design and the swarm no longer meets p1. SIGSTOP: the
  continued agent finds its drives disarmed, latches the watchdog's fault and holds.
- **CAN encoders (issue 13):** encoder estimates silenced with heartbeats on -> p1 holds
  (wheels commanded zero within the freshness bound plus one heartbeat period) for the rest
  of the run instead of driving blind; one corrupt estimate of 1e30 turns -> rejected and
  counted, never integrated: p1 goes on and meets the others, its states never jump.
"""


def _kernel_note(row: dict[str, Any], good: list[dict[str, Any]], table: list[dict[str, Any]]) -> str:
    """A kernel-loss row's note: its mean time against the 0 % row of the same run, when every
    agent had heard every other and what the two links carried."""
    def mean_time(trials: list[dict[str, Any]]) -> float | None:
        times = [t["rendezvous_time_s"] for t in trials if t.get("rendezvous_time_s") is not None]
        return sum(times) / len(times) if times and len(times) == len(trials) else None

    parts = []
    zero = next((r for r in table if r["fault"].startswith("kernel loss 0 %")), None)
    base = mean_time([t for t in zero["trials"] if "error" not in t]) if zero else None
    mine = mean_time(good)
    if base and mine and row is not zero:
        parts.append(f"mean {mine:.1f} s = {mine / base:.2f} x the 0 % row")
    seen = [t.get("all_peers_seen_s") for t in good]
    parts.append("every agent heard every other at robot time " + ", ".join("never" if x is None else f"{x:g}" for x in seen) + " s")
    late = [t.get("late_start_s") for t in good if (t.get("late_start_s") or 0) > 0]
    if late:
        parts.append(f"a process started {max(late):g} s after tick 0 (machine too busy)")
    tcp = sum(t.get("tcp_kbytes_in", 0) for t in good) / len(good)
    udp = sum(t.get("udp_kbytes_in", 0) for t in good) / len(good)
    parts.append(f"received per trial {tcp:.0f} kB over TCP" + (f", {udp:.0f} kB over UDP" if udp else ""))
    return " (" + "; ".join(parts) + ")"


def render(table: list[dict[str, Any]], fuzz: list[dict[str, Any]]) -> str:
    reference = next((r["trials"][0].get("rendezvous_time_s") for r in table
                      if r["fault"].startswith("fault-free") and r["trials"]), None)
    lines = [
        "# Reliability", "",
        "Produced by `.venv/bin/python bench/reliability.py --write docs/reliability.md` (as root for",
        "the netns rows). Scenario: paper9-fast (9 real `tether agent` processes, guarded fast",
        f"law, two obstacles), robot-time limit {DURATION_S:.0f} s per trial. Metrics from the monitor's",
        "ground truth plus the agents' own logs. Kernel loss: every agent's namespace drops that",
        "share of the packets it receives from other agents (nftables `numgen random`), so each",
        "direction of a link loses it; Zenoh runs over TCP (UDP sessions lose their declarations,",
        "see tests/test_netns_loss.py) and the agents send their states as UDP datagrams, as `tether",
        "launch` does (agent.transport.datagrams), unless the row says states on TCP. CAN rows: paper3-p3dx-can (paper law, 3 robots: p1 on",
        "`can-odrive` against simulated ODrives, `tether drives`, on a python-can udp_multicast bus;",
        "p2, p3 on `sim-p3dx`), the drive fault injected at robot time "
        f"{CAN_FAULT_AT_S} s; compare their times with the CAN fault-free row.", "",
        "| fault | trials | loss rate | links broken | obstacle hits | collisions | converged | time to rendezvous [s] (fault-free: "
        f"{reference}) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in table:
        trials = row["trials"]
        if row["skipped"]:
            lines.append(f"| {row['fault']} | 0 | {row['loss']} | skipped: {row['skipped']} | | | | |")
            continue
        errors = [t["error"] for t in trials if "error" in t]
        good = [t for t in trials if "error" not in t]
        broken = sum(t["links_broken"] for t in good)
        hits = sum(t["obstacle_hits"] for t in good)
        coll = sum(t["collisions"] for t in good)
        conv = sum(t["converged"] for t in good)
        times = [t["rendezvous_time_s"] for t in good if t["rendezvous_time_s"] is not None]
        t_text = ", ".join(f"{x:.1f}" for x in times) or "-"
        note = f" (errors: {'; '.join(errors)})" if errors else ""
        notes = sorted({t["note"] for t in good if t.get("note")})
        if notes:
            note += " (" + "; ".join(notes) + ")"
        if row["fault"].startswith("kernel loss") and good:
            note += _kernel_note(row, good, table)
        one_sided = sum(len(t.get("one_sided_drops") or ()) for t in good)
        dead = sum(int(t.get("dead_declared") or 0) for t in good)
        if one_sided or dead:
            note += f" (one-sided candidate links dropped: {one_sided}; neighbours declared dead: {dead})"
        lines.append(f"| {row['fault']} | {len(trials)} | {row['loss']} | {broken} | {hits} | {coll} | "
                     f"{conv}/{len(trials)}{note} | {t_text} |")
    lines += ["", "## Fuzzing", "",
              "| decoder / parser | inputs tried | accepted | run end to end (refused at start) | rejected (clear reason) | crashes |",
              "|---|---|---|---|---|---|"]
    for f in fuzz:
        ran = f"{f.get('ran', 0)} ({sum(f.get('refused_at_start', {}).values())})" if f.get("runs_files") else "-"
        lines.append(f"| {f['name']} | {f['tried']} | {f['accepted']} | {ran} | {sum(f['rejected'].values())} | {f['crashes']} |")
    total = sum(f["tried"] for f in fuzz)
    crashes = sum(f["crashes"] for f in fuzz)
    ran = sum(f.get("ran", 0) for f in fuzz)
    lines += ["", f"Total: {total} fuzzed inputs, {ran} accepted files run end to end, {crashes} crashes. Messages: every",
              "rejection is counted under one of `agent.messages.REJECTION_REASONS` (releases: a latch event or",
              "`agent.estop.RELEASE_REJECTIONS`); in secure mode (a roster, as agents run) a state r1 did not sign",
              "for its key accepted as r1's, or a release the operator did not sign opening the latch, would count",
              "as a crash; configs: every rejection is an",
              "`InputError` with one line per problem, `FILE: KEY: why`. Every accepted file is then run for 3 ticks",
              "as the commands would (sim/lab/fuzzing.py: a scenario through `tether sim`'s simulation, `tether",
              "launch`'s plan and robot 0's agent; a robot config through `tether agent`'s HAL, runtime and the",
              "in-memory transport; a can-odrive HAL on a private virtual bus); refused at start = a clear",
              "`InputError` there (exit status 2), anything else raised (numpy's overflow, divide and invalid",
              "errors included) counts as a crash.", "", FINDINGS]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
