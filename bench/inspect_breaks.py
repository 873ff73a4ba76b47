"""Inspect the link breaks of one reliability trial (a ``bench/reliability.py --log-dir`` folder).

    .venv/bin/python bench/inspect_breaks.py /tmp/reliability-logs/run1/kernel-loss-30-netns-tcp-1

For every ``link_broken`` event (agents' and the monitor's) it prints: the pair and tick, the
true distance at that tick from the monitor's MCAP (``truth`` topic; both truths of the same
tick), the distance between the states the two robots published for that tick, whether each
robot listed the other in its tick-k state (established = both), their modes, and how old
each robot's last gathered state of the other was (``gather_miss`` debug events). Then the
largest true distance any established pair ever had (the monitor's metric, docs/design.md,
Result metrics).
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

from agent.cli import OneLineArgumentParser
from sim.lab.recording import load_mcap
from sim.processes import read_events


def ages_of(log: list[dict[str, Any]]) -> dict[int, set[str]]:
    """tick -> neighbours whose tick-k state had not arrived at the gather deadline."""
    return {e["tick"]: set(e.get("missing", ())) for e in log if e.get("event") == "gather_miss"}


def staleness(missing: dict[int, set[str]], tick: int, other: str) -> int:
    """Ticks since ``other``'s state last arrived in time (0 = fresh this tick), from gather misses."""
    age = 0
    while age <= tick and other in missing.get(tick - age, ()):
        age += 1
    return age


def inspect(folder: Path, comm_range: float = 4.05, tick_s: float = 0.1) -> dict[str, Any]:
    logs = {p.stem: read_events(p) for p in sorted(folder.glob("*.log"))}
    monitor = logs.pop("monitor", [])
    start = next(e for log in logs.values() for e in log if e.get("event") == "start")
    t0 = float(start["t0"])
    truth, state = load_mcap(folder / "monitor.mcap", tick_s, t0)
    missing = {r: ages_of(log) for r, log in logs.items()}
    events = [(r, e) for r, log in logs.items() for e in log if e.get("event") == "link_broken"]
    events += [("monitor", {**e, "neighbour": b, "robot_a": a}) for e in monitor
               if e.get("event") == "link_broken" for a, b in e.get("links", [])]
    rows = []
    for robot, e in events:
        a = e.get("robot_a", robot)
        b = e["neighbour"]
        k = e["tick"]
        ta, tb = truth.get(k, {}).get(a), truth.get(k, {}).get(b)
        sa, sb = state.get(k, {}).get(a), state.get(k, {}).get(b)
        row = {
            "by": robot, "pair": [a, b], "tick": k, "agent_distance_m": e.get("distance_m"),
            "true_distance_m": round(math.dist(ta["pos"], tb["pos"]), 4) if ta and tb else None,
            "state_distance_m": round(math.dist(sa["pos"], sb["pos"]), 4) if sa and sb else None,
            "a_lists_b": (b in sa["links"]) if sa else None, "b_lists_a": (a in sb["links"]) if sb else None,
            "modes": [sa["mode"] if sa else None, sb["mode"] if sb else None],
            "a_age_of_b": staleness(missing.get(a, {}), k, b) if a in missing else None,
            "b_age_of_a": staleness(missing.get(b, {}), k, a) if b in missing else None,
        }
        # When did each side first list the other (from the states the monitor recorded)?
        for x, y, key in ((a, b, "a_first_lists_b"), (b, a, "b_first_lists_a")):
            row[key] = next((t for t in sorted(state) if x in state[t] and y in state[t][x]["links"]), None)
        rows.append(row)
    # The worst true stretch of any established pair (both list each other in tick-k states).
    worst = (0.0, None)
    for k, by_robot in state.items():
        for a, sa in by_robot.items():
            for b in sa["links"]:
                sb = by_robot.get(b)
                if sb is None or a not in sb["links"] or a > b:
                    continue
                ta, tb = truth.get(k, {}).get(a), truth.get(k, {}).get(b)
                if ta and tb:
                    d = math.dist(ta["pos"], tb["pos"])
                    if d > worst[0]:
                        worst = (d, {"pair": [a, b], "tick": k})
    return {"folder": str(folder), "breaks": rows,
            "worst_established_true_distance_m": round(worst[0], 4), "worst_at": worst[1],
            "comm_range_m": comm_range}


def main(argv: list[str] | None = None) -> int:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    args = parser.parse_args(argv)
    for folder in args.folders:
        print(json.dumps(inspect(folder), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
