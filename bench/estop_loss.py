"""E-stop latency through kernel packet loss, with and without datagram stops (as root).

    sudo .venv/bin/python bench/estop_loss.py [--loss 0 30 50] [--trials 2]

paper9-fast in network namespaces (sim.lab.netns): every robot drops ``loss`` % of what it
receives (except the monitor's packets). At robot time 3 s `tether estop` is started in a
namespace of its own, once with Zenoh alone and once also with ``--datagram-peers`` (the
robots' datagram addresses). For each case it prints one JSON line: how many robots logged
``estop_latched`` within 3 s, and the time from starting the command to each latch [s].
Then a markdown table (docs/reliability.md, Trust, has one).
"""
from __future__ import annotations

import json
import subprocess
import tempfile
import time
from pathlib import Path

from agent.cli import OneLineArgumentParser
from agent.scenario import load_scenario
from sim.lab import netns
from sim.lab.swarmlab import TETHER, SwarmRun

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper9-fast.toml"
WATCH_S = 3.0
"""How long after the command the robots' latches are looked for [s]."""


def trial(loss: int, datagrams: bool) -> dict:
    """One run: the e-stop at robot time 3 s; what latched and when."""
    ids = list(load_scenario(SCENARIO).ids())
    with tempfile.TemporaryDirectory() as directory, netns.NetnsLab([*ids, "mon", "estop"]) as lab:
        lab.set_loss(loss, ids, exempt=["mon"])
        with SwarmRun(Path(directory), SCENARIO, lab=lab, duration_s=15.0, startup_s=8.0,
                      extra_nodes=["estop"]) as run:
            run.start()
            run.wait_robot_time(3.0, 60)
            sent = time.time()
            argv = [*lab.exec_prefix("estop"), *TETHER, "estop", "--swarm", run.swarm, "--no-multicast-scouting",
                    *[a for node, e in run.endpoints.items() if node != "estop" for a in ("--connect", e)]]
            if datagrams:
                argv += ["--datagram-peers", *run.datagram_addresses.values()]
            done = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=ROOT)
            time.sleep(max(0.0, sent + WATCH_S - time.time()))
            run.stop_all()
            latched = {}
            for robot in ids:
                events = [e for e in run.events(robot, "estop_latched") if sent - 0.5 <= e["ts"] <= sent + WATCH_S]
                latched[robot] = round(events[0]["ts"] - sent, 3) if events else None
    times = [t for t in latched.values() if t is not None]
    return {"loss_percent": loss, "datagrams": datagrams, "estop_exit": done.returncode,
            "latched": len(times), "robots": len(ids), "max_s": max(times) if times else None, "per_robot": latched}


def main() -> int:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--loss", type=int, nargs="+", default=[0, 30, 50], metavar="PERCENT")
    parser.add_argument("--trials", type=int, default=2)
    args = parser.parse_args()
    reason = netns.missing_requirements()
    if reason is not None:
        parser.exit(2, f"estop_loss: {reason}\n")
    if args.trials < 1 or any(not 0 <= p <= 100 for p in args.loss):
        parser.error("--trials must be at least 1 and --loss percentages in [0, 100]")
    rows: dict[tuple[int, bool], list[dict]] = {}
    for loss in args.loss:
        for datagrams in (False, True):
            for _ in range(args.trials):
                row = trial(loss, datagrams)
                rows.setdefault((loss, datagrams), []).append(row)
                print(json.dumps(row), flush=True)

    def cell(results: list[dict]) -> str:
        counts = ", ".join(f"{r['latched']}/{r['robots']}" for r in results)
        worst = ", ".join("-" if r["max_s"] is None else f"{r['max_s']:.2f}" for r in results)
        return f"{counts} (max {worst} s)"

    print("| loss | `tether estop` (Zenoh only) | `tether estop --datagram-peers` |\n|---|---|---|")
    for loss in args.loss:
        print(f"| {loss} % | {cell(rows[(loss, False)])} | {cell(rows[(loss, True)])} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
