"""Simulator speed vs swarm size: steps per second of ``sim.world.World.step`` for
N = 10, 100, 1000, 10000 robots scattered so each has about 6 neighbours.

    .venv/bin/python bench/sim_scale.py [--sizes 10,100,1000,10000] [--seconds 3] [--horizon 200]
        [--variants paper:off,fast:off,fast:on] [--write docs/benchmarks.md]

Prints a table; with --write, replaces its section of docs/benchmarks.md.
Steps per second are per second of this process's CPU time (one core; on a shared machine
the wall clock also counts the time other processes had the CPU), with the wall-clock rate
beside it. The controller is the scenarios' (gain 5, max_accel 2 m/s^2, margin 0.01 m).
Targets: N = 1000 at >= 100 steps/s (issue 2); guarded fast at >= 300 steps/s (issue 14).

The robots gather, so a scene's links grow as it runs (1000 guarded robots: 6 neighbours
each at the start, 20 after 200 steps, 70 after 1000): a row that ran for a fixed time would
measure a heavier scene the faster the code is. Each row therefore measures whole runs of
the scene's first ``--horizon`` steps (the world reset between runs, not timed) until
``--seconds`` of CPU time have passed, and reports the mean neighbours over the steps it
measured. ``--horizon 0``: one run for ``--seconds``, however far the scene gets (the
method before 2026-12-16).
"""
from __future__ import annotations

import importlib.util
import os
import platform
import re
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from agent.cli import OneLineArgumentParser
from agent.brain import ControllerSettings
from sim.world import World, WorldConfig

COMM_RANGE_M = 4.0
NEIGHBOURS = 6.0
MARKER = "bench:sim-scale"


def scattered_positions(robot_count: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform positions in a square whose density gives about NEIGHBOURS robots within r."""
    side_m = COMM_RANGE_M * np.sqrt(np.pi * robot_count / NEIGHBOURS)
    return rng.uniform(0.0, side_m, size=(robot_count, 2))


def bench_scene(robot_count: int, obstacles: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The benchmark's scene for ``robot_count`` robots (seeded by it): robot positions (n, 2)
    [m] (those within 0.5 m of an obstacle's centre left out), obstacle centres (obstacles, 2)
    [m] and radii (obstacles,) [m]."""
    rng = np.random.default_rng(robot_count)
    positions = scattered_positions(robot_count, rng)
    side_m = COMM_RANGE_M * np.sqrt(np.pi * robot_count / NEIGHBOURS)
    centers = rng.uniform(0.0, side_m, size=(obstacles, 2))
    radii = np.full(obstacles, 0.3)
    keep = np.min(np.linalg.norm(positions[:, None] - centers[None], axis=2), axis=1) > 0.5
    return positions[keep], centers, radii


def measure(robot_count: int, settings: ControllerSettings, seconds: float, horizon: int = 200,
            obstacles: int = 4) -> dict:
    """One row: steps/s of CPU and wall time over whole runs of the first ``horizon`` steps
    (0: one run for ``seconds``), and the mean directed links per robot over those steps."""
    positions, centers, radii = bench_scene(robot_count, obstacles)
    config = WorldConfig(settings=settings, obstacle_centers=centers, obstacle_radii=radii,
                         sensing_range=COMM_RANGE_M, packet_loss=0.1)
    world = World(config, positions, np.zeros(positions.shape[0]), seed=1)
    world.step()  # warm-up
    world.reset()
    steps, links, cpu, elapsed = 0, 0, 0.0, 0.0
    while True:
        started, cpu_started = time.perf_counter(), time.process_time()
        run = 0
        while (horizon and run < horizon) or (not horizon and time.process_time() - cpu_started < seconds):
            world.step()
            run += 1
            links += world.state.edge_owner.shape[0]
        cpu += time.process_time() - cpu_started
        elapsed += time.perf_counter() - started
        steps += run
        if not horizon or cpu >= seconds:
            break
        world.reset()
    return {"robots": positions.shape[0], "neighbours": links / steps / positions.shape[0],
            "steps_per_s": steps / cpu, "ms_per_step": 1000 * cpu / steps, "wall_steps_per_s": steps / elapsed}


def render_markdown(rows: list[dict], note: str) -> str:
    lines = [f"<!-- {MARKER} -->", "## Simulator speed (`bench/sim_scale.py`)", "", note, "",
             "| law | guard | robots | mean neighbours | steps/s (CPU) | ms/step (CPU) | steps/s (wall) |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for row in rows:
        lines.append(f"| {row['law']} | {row['guard']} | {row['robots']} | {row['neighbours']:.1f} | "
                     f"{row['steps_per_s']:.1f} | {row['ms_per_step']:.2f} | {row['wall_steps_per_s']:.1f} |")
    lines.append(f"<!-- /{MARKER} -->")
    return "\n".join(lines)


def write_section(path: Path, section: str) -> None:
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"<!-- {MARKER} -->.*?<!-- /{MARKER} -->", re.S)
    text = pattern.sub(section, text) if pattern.search(text) else text.rstrip() + "\n\n" + section + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def main() -> int:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10,100,1000,10000")
    parser.add_argument("--seconds", type=float, default=3.0, help="least CPU time measured per row [s]")
    parser.add_argument("--horizon", type=int, default=200,
                        help="steps of each measured run from the scene's start (0: one run of --seconds)")
    parser.add_argument("--variants", default="paper:off,fast:off,fast:on",
                        help="comma-separated law:guard rows to measure (guard on or off)")
    parser.add_argument("--write", type=Path, help="replace this benchmark's section of a markdown file")
    args = parser.parse_args()
    sizes = [int(size) for size in args.sizes.split(",")]
    base = ControllerSettings(law="paper", k=3.0, gain=5.0, max_speed=1.0, comm_range=COMM_RANGE_M,
                              hysteresis=0.05, tick_s=0.1, margin=0.01, max_accel=2.0)
    variants = []
    for variant in args.variants.split(","):
        law, _, guard = variant.partition(":")
        if guard not in ("on", "off"):
            parser.error(f"--variants: {variant!r} is not law:on or law:off")
        if guard == "off" or importlib.util.find_spec("agent.guard") is not None:
            variants.append((law, guard == "on"))
    rows = []
    with Progress(console=Console(stderr=True), transient=True) as progress:
        task = progress.add_task("measuring", total=len(sizes) * len(variants))
        for law, guard in variants:
            for size in sizes:
                row = measure(size, replace(base, law=law, guard=guard), args.seconds, args.horizon)
                rows.append({"law": law, "guard": "on" if guard else "off", **row})
                progress.advance(task)
    table = Table(title="World.step speed (one process, one core)")
    for column in ("law", "guard", "robots", "mean neighbours", "steps/s (CPU)", "ms/step (CPU)", "steps/s (wall)"):
        table.add_column(column, justify="right")
    for row in rows:
        table.add_row(row["law"], row["guard"], str(row["robots"]), f"{row['neighbours']:.1f}",
                      f"{row['steps_per_s']:.1f}", f"{row['ms_per_step']:.2f}", f"{row['wall_steps_per_s']:.1f}")
    Console().print(table)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    note = (f"`.venv/bin/python bench/sim_scale.py --write docs/benchmarks.md`, measured {time.strftime('%Y-%m-%d')} "
            f"on {platform.processor() or platform.machine()}, {os.cpu_count()} cores (load average {load:.1f} at the "
            f"end), Python {platform.python_version()}; 4 obstacles, 10 % packet loss, dt 0.1 s, gain 5, max_accel "
            "2 m/s^2. Steps per second of the process's CPU time (one core); the wall-clock rate beside it. "
            + (f"Each row: whole runs of the scene's first {args.horizon} steps (the robots gather, so the links "
               "grow as a run goes on; mean neighbours over the measured steps), at least "
               f"{args.seconds:g} s of CPU. " if args.horizon else
               f"Each row: one run of {args.seconds:g} s of CPU from the scene's start. ")
            + "Targets: 1000 robots at >= 100 steps/s; guarded fast at >= 300 steps/s.")
    if args.write:
        write_section(args.write, render_markdown(rows, note))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
