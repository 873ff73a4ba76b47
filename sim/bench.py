"""`tether bench controllers`: every control law, guard on and off, over a seeded scene suite.

The suite: ``paper9`` and ``paper3`` (scenarios/), their 30 %-loss and 0.25 m-body variants,
and random connected scenes of 5-25 robots with 0-4 obstacles, steps of 0.1-0.3 s, packet
loss 0-50 %, point robots and 0.25 m bodies; then the seeded trap families of sim/traps.py
(obstacles on links, rings round an obstacle, walls, dense packs of bodies). Every scene runs with every registered law
(``agent.laws``), guard off and on, each with the gain its module declares for the bench
(``Law.bench_gain``; the scene's own gain for ``paper``), until agreement, until the swarm has stalled (spread down by less than
``STALL_DROP_M`` over ``STALL_WINDOW_S``), or until the scene's duration.

Per law and guard setting it reports: success rate (agreement, and no broken link, no
obstacle hit, no body collision), the number of scenes with a broken link / obstacle hit /
body collision, median and p90 of rendezvous time divided by its lower bound
T* = d / V + V / (2 a) (d the largest distance of a robot to the final centroid, V
max_speed, a max_accel; over the runs that agreed), the command reversals (consecutive
commands of a robot over 0.2 m/s more than 90 degrees apart, summed over the runs), the
largest command change per second and the largest commanded speed. The table is printed and written between
``<!-- bench:controllers -->`` and ``<!-- /bench:controllers -->`` in docs/benchmarks.md
(the rest of that file belongs to other suites), with a figure in docs/figures/.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.laws import law_named, law_names
from sim.traps import FAMILIES, family_of, trap_suite

REPO = Path(__file__).resolve().parents[1]
SCENARIO_DIR = REPO / "agent" / "scenarios"  # the packaged scenarios (a link to scenarios/ in the repository)
MARKER_BEGIN = "<!-- bench:controllers -->"
MARKER_END = "<!-- /bench:controllers -->"
STALL_WINDOW_S = 20.0
STALL_DROP_M = 0.005
RANDOM_DURATION_S = 150.0
BODY_RADIUS = 0.25
COLUMNS = (
    "law",
    "guard",
    "runs",
    "success",
    "broken link",
    "obstacle hit",
    "collision",
    "median T/T*",
    "p90 T/T*",
    "reversals",
    "max accel [m/s^2]",
    "max speed [m/s]",
)
FAMILY_COLUMNS = ("law", "guard", *FAMILIES)


def body_rendezvous_radius(robot_count: int, robot_radius: float) -> float:
    """Agreement radius for bodies [m]: every centre within (4/3) R sqrt(N) of the centroid
    (9 bodies of 0.25 m: 1.0 m; a hexagonal packing needs about R (sqrt(N / 0.9069) - 1))."""
    return max(0.1, 4.0 / 3.0 * robot_radius * math.sqrt(robot_count))


def _load(name: str) -> dict[str, Any]:
    import tomllib

    with open(SCENARIO_DIR / f"{name}.toml", "rb") as handle:
        return tomllib.load(handle)


def _variant(data: dict[str, Any], name: str, **changes: Any) -> dict[str, Any]:
    data = json.loads(json.dumps(data))
    data["name"] = name
    for key, value in changes.items():
        section, field = key.split("__")
        data[section][field] = value
    return data


def random_scene(index: int, rng: np.random.Generator) -> dict[str, Any]:
    """A random connected scene as a scenario mapping (docs/design.md, Scenario schema)."""
    n = int(rng.integers(5, 26))
    r = float(rng.uniform(3.0, 5.0))
    radius = float(rng.choice([0.0, BODY_RADIUS]))
    loss = float(rng.choice([0.0, 0.0, 0.1, 0.3, 0.5]))
    dt = float(rng.choice([0.1, 0.2, 0.3]))
    clearance = max(2 * radius + 0.3, 0.5)
    positions: list[np.ndarray] = [np.zeros(2)]
    while len(positions) < n:
        base = positions[int(rng.integers(len(positions)))]
        angle = rng.uniform(0, 2 * math.pi)
        candidate = base + rng.uniform(0.5, 0.95) * r * np.array([math.cos(angle), math.sin(angle)])
        if min(np.linalg.norm(candidate - p) for p in positions) > clearance:
            positions.append(candidate)
    q = np.array(positions)
    obstacles = []
    low, high = q.min(axis=0), q.max(axis=0)
    for _ in range(int(rng.integers(0, 5))):
        for _attempt in range(30):
            center = rng.uniform(low, high)
            rho = float(rng.uniform(0.3, 1.0))
            if np.all(np.linalg.norm(q - center, axis=1) > rho + radius + 0.3) and all(
                np.linalg.norm(center - np.array(o["center"])) > rho + o["radius"] + 0.2 for o in obstacles
            ):
                obstacles.append({"center": [float(center[0]), float(center[1])], "radius": rho})
                break
    return {
        "name": f"random{index:02d}",
        "swarm": {
            "comm_range": r,
            "hysteresis": 0.05,
            "robot_radius": radius,
            "rendezvous_radius": body_rendezvous_radius(n, radius) if radius > 0 else 0.1,
        },
        "controller": {"law": "paper", "k": 3.0, "gain": 2.0, "max_speed": 1.0, "guard": False, "margin": 0.01},
        "sim": {"model": "single-integrator", "dt": dt, "duration": RANDOM_DURATION_S, "packet_loss": loss, "seed": index},
        "robots": [{"id": f"r{i}", "position": [float(x), float(y)]} for i, (x, y) in enumerate(q)],
        "obstacles": obstacles,
    }


def scene_suite(count: int, seed: int = 0) -> list[dict[str, Any]]:
    """``count`` scenes (at least the 6 fixed ones): paper9, paper3, paper9 at 30 % loss,
    paper9 with bodies, paper3 at 30 % loss, paper3 with bodies, then random scenes."""
    paper9, paper3 = _load("paper9"), _load("paper3")
    fixed = [
        paper9,
        paper3,
        _variant(paper9, "paper9-loss30", sim__packet_loss=0.3),
        _variant(paper9, "paper9-bodies", swarm__robot_radius=BODY_RADIUS, swarm__rendezvous_radius=1.0),
        _variant(paper3, "paper3-loss30", sim__packet_loss=0.3),
        _variant(paper3, "paper3-bodies", swarm__robot_radius=BODY_RADIUS, swarm__rendezvous_radius=body_rendezvous_radius(3, BODY_RADIUS)),
    ]
    rng = np.random.default_rng(seed)
    randoms = [random_scene(index, rng) for index in range(max(0, count - len(fixed)))]
    return (fixed + randoms)[: max(count, 1)]


@dataclass(frozen=True)
class Task:
    scene: dict[str, Any]
    law: str
    guard: bool


def run_task(task: Task) -> dict[str, Any]:
    """One scene with one law and guard setting; the result metrics plus bench fields."""
    from agent.scenario import parse_scenario
    from sim.metrics import MetricsRecorder
    from sim.world import world_from_scenario

    data = json.loads(json.dumps(task.scene))
    data["controller"]["law"] = task.law
    data["controller"]["guard"] = task.guard
    bench_gain = law_named(task.law).bench_gain
    if bench_gain is not None:
        data["controller"]["gain"] = bench_gain
    scenario = parse_scenario(data, data["name"])
    world = world_from_scenario(scenario)
    recorder = MetricsRecorder.for_scenario(scenario)
    dt = scenario.sim.dt
    window = max(1, int(round(STALL_WINDOW_S / dt)))
    history: list[float] = []
    stalled = False

    def on_step(state, info) -> bool:  # noqa: ANN001
        nonlocal stalled
        recorder.observe(state.time_s, state.position, info.links_before, np.linalg.norm(info.velocity, axis=1),
                         commanded_velocity_mps=info.velocity)
        if recorder.converged:
            return True
        history.append(recorder.final_spread_m)
        if len(history) > window and history[-window - 1] - history[-1] < STALL_DROP_M:
            stalled = True
            return True
        return not np.all(np.isfinite(state.position))

    start = time.perf_counter()
    final = world.run(int(math.ceil(scenario.sim.duration / dt)), on_step)
    result = recorder.result(time.perf_counter() - start)
    initial = scenario.positions()
    centroid = final.position.mean(axis=0) if np.all(np.isfinite(final.position)) else initial.mean(axis=0)
    speed, accel = scenario.controller.max_speed, scenario.controller.max_accel
    lower_bound = float(np.max(np.linalg.norm(initial - centroid, axis=1))) / speed + speed / (2.0 * accel)
    clearance = result["min_obstacle_clearance_m"]
    gap = result["min_robot_gap_m"]
    hit = clearance is not None and clearance <= 0
    collision = scenario.swarm.robot_radius > 0 and gap is not None and gap <= 0
    broken = result["links_broken"] > 0
    time_ratio = None
    if result["converged"] and lower_bound > 0:
        time_ratio = result["rendezvous_time_s"] / lower_bound
    result.update(
        law=task.law,
        guard=task.guard,
        robot_radius=scenario.swarm.robot_radius,
        packet_loss=scenario.sim.packet_loss,
        dt=dt,
        obstacles=len(scenario.obstacles),
        stalled=stalled,
        lower_bound_s=round(lower_bound, 6),
        time_ratio=None if time_ratio is None else round(time_ratio, 6),
        broken=broken,
        obstacle_hit=hit,
        collision=collision,
        success=bool(result["converged"] and not broken and not hit and not collision),
    )
    return result


def bench_gains_text() -> str:
    """The bench gain of every law, as the section states it: "the scene's for `paper`;
    `fast` 2.0, ..." (``Law.bench_gain``)."""
    gains = {name: law_named(name).bench_gain for name in law_names()}
    own = ", ".join(f"`{name}`" for name, gain in gains.items() if gain is None)
    fixed = ", ".join(f"`{name}` {gain}" for name, gain in gains.items() if gain is not None)
    return "; ".join(part for part in (f"the scene's for {own}" if own else "", fixed) if part)


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (law, guard): the columns of ``COLUMNS``."""
    rows = []
    for law in law_names():
        for guard in (False, True):
            runs = [r for r in results if r["law"] == law and r["guard"] == guard]
            if not runs:
                continue
            ratios = [r["time_ratio"] for r in runs if r["time_ratio"] is not None and r["success"]]
            rows.append(
                {
                    "law": law,
                    "guard": "on" if guard else "off",
                    "runs": len(runs),
                    "success": sum(r["success"] for r in runs),
                    "broken link": sum(r["broken"] for r in runs),
                    "obstacle hit": sum(r["obstacle_hit"] for r in runs),
                    "collision": sum(r["collision"] for r in runs),
                    "median T/T*": float(np.median(ratios)) if ratios else None,
                    "p90 T/T*": float(np.percentile(ratios, 90)) if ratios else None,
                    "reversals": sum(r.get("command_reversals", 0) for r in runs),
                    "max accel [m/s^2]": max(r.get("max_command_accel_mps2", 0.0) for r in runs),
                    "max speed [m/s]": max(r["max_speed_mps"] for r in runs),
                }
            )
    return rows


def family_table(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (law, guard): successes per trap family (``FAMILY_COLUMNS``)."""
    rows = []
    for law in law_names():
        for guard in (False, True):
            runs = [r for r in results if r["law"] == law and r["guard"] == guard]
            if not runs:
                continue
            row: dict[str, Any] = {"law": law, "guard": "on" if guard else "off"}
            for family in FAMILIES:
                mine = [r for r in runs if family_of(r["scenario"]) == family]
                row[family] = (sum(r["success"] for r in mine), len(mine))
            rows.append(row)
    return rows


def _cell(row: dict[str, Any], column: str) -> str:
    value = row[column]
    if isinstance(value, tuple):
        done, total = value
        return f"{done}/{total} ({100.0 * done / total:.0f} %)" if total else "-"
    if column == "success":
        return f"{value}/{row['runs']} ({100.0 * value / row['runs']:.0f} %)"
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def markdown_table(rows: list[dict[str, Any]], columns: tuple[str, ...] = COLUMNS) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(row, c) for c in columns) + " |" for row in rows]
    return "\n".join(lines)


def write_section(path: Path, section: str) -> None:
    """Replace (or append) this suite's section of ``path`` between its markers only."""
    block = f"{MARKER_BEGIN}\n{section.rstrip()}\n{MARKER_END}"
    text = path.read_text(encoding="utf-8") if path.exists() else "# Benchmarks\n"
    if MARKER_BEGIN in text and MARKER_END in text:
        head, rest = text.split(MARKER_BEGIN, 1)
        _, tail = rest.split(MARKER_END, 1)
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


def write_figure(path: Path, rows: list[dict[str, Any]], subset_rows: list[dict[str, Any]],
                 family_rows: list[dict[str, Any]] | None = None) -> None:
    """Success rate and median time ratio per law, guard off and on; with trap families, the
    guarded success per family."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 3 if family_rows else 2
    fig, axes = plt.subplots(1, panels, figsize=(5 * panels, 3.8))
    laws = law_names()
    x = np.arange(len(laws))
    width = 0.38
    for offset, guard, colour in ((-width / 2, "off", "#c44e52"), (width / 2, "on", "#4c72b0")):
        by_law = {row["law"]: row for row in rows if row["guard"] == guard}
        subset = {row["law"]: row for row in subset_rows if row["guard"] == guard}
        success = [100.0 * by_law[l]["success"] / by_law[l]["runs"] if l in by_law else 0 for l in laws]
        ratio = [subset[l]["median T/T*"] if l in subset and subset[l]["median T/T*"] is not None else np.nan for l in laws]
        axes[0].bar(x + offset, success, width, label=f"guard {guard}", color=colour)
        axes[1].bar(x + offset, ratio, width, label=f"guard {guard}", color=colour)
    axes[0].set_ylabel("success rate [%] (today's scenes)")
    axes[1].set_ylabel("median T / T* (loss-free point scenes)")
    axes[1].axhline(2.0, color="grey", linestyle="--", linewidth=1)
    for axis in axes[:2]:
        axis.set_xticks(x, laws)
        axis.legend(frameon=False)
    if family_rows:
        guarded = {row["law"]: row for row in family_rows if row["guard"] == "on"}
        bar = 0.8 / len(FAMILIES)
        for k, family in enumerate(FAMILIES):
            share = [100.0 * guarded[l][family][0] / max(guarded[l][family][1], 1) if l in guarded else 0 for l in laws]
            axes[2].bar(x - 0.4 + bar * (k + 0.5), share, bar, label=family)
        axes[2].set_ylabel("trap families: success, guard on [%]")
        axes[2].set_xticks(x, laws)
        axes[2].legend(frameon=False, fontsize=8)
    fig.suptitle("tether bench controllers")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from agent.errors import InputError

    laws = [law.strip() for law in args.laws.split(",") if law.strip()]
    known = law_names()
    unknown = [law for law in laws if law not in known]
    if unknown:
        raise InputError(f"--laws: unknown law {unknown[0]!r}; known: {', '.join(known)}")
    if args.scenes < 1:
        raise InputError("--scenes must be at least 1")
    if args.traps < 0:
        raise InputError(f"--traps: must be at least 0, got {args.traps}")
    base_scenes = scene_suite(args.scenes, args.seed)
    scenes = base_scenes + trap_suite(args.traps, args.seed)
    only = getattr(args, "only", None)
    guard_choice = getattr(args, "guard", "both")
    if only is not None:
        wanted = [name.strip() for name in only.split(",") if name.strip()]
        known_names = {scene["name"] for scene in scenes}
        missing = [name for name in wanted if name not in known_names]
        if missing or not wanted:
            raise InputError(f"--only: no scene {missing[0] if missing else only!r} in this suite "
                             f"(--scenes {args.scenes}, --traps {args.traps})")
        base_scenes = [scene for scene in base_scenes if scene["name"] in wanted]
        scenes = [scene for scene in scenes if scene["name"] in wanted]
    if only is not None or guard_choice != "both":
        args.no_write = True  # a subset's tables are not the suite's
    guards = {"off": (False,), "on": (True,), "both": (False, True)}[guard_choice]
    tasks = [Task(scene, law, guard) for scene in scenes for law in laws for guard in guards]
    console = Console(stderr=True)
    results: list[dict[str, Any]] = []
    start = time.perf_counter()
    with Progress(
        TextColumn("controllers"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console, transient=False
    ) as progress:
        bar = progress.add_task("runs", total=len(tasks))
        if args.workers > 1:
            import multiprocessing

            with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
                for result in pool.imap_unordered(run_task, tasks, chunksize=2):
                    results.append(result)
                    progress.advance(bar)
        else:
            for task in tasks:
                results.append(run_task(task))
                progress.advance(bar)
    wall = time.perf_counter() - start
    order = {(s["name"], law, guard): i for i, (s, law, guard) in enumerate((t.scene, t.law, t.guard) for t in tasks)}
    results.sort(key=lambda r: order[(r["scenario"], r["law"], r["guard"])])
    base_names = {scene["name"] for scene in base_scenes}
    base = [r for r in results if r["scenario"] in base_names]
    traps = [r for r in results if r["scenario"] not in base_names]
    rows = summarise(base)
    trap_rows = summarise(traps)
    family_rows = family_table(traps)
    subset = [r for r in base if r["robot_radius"] == 0 and r["packet_loss"] == 0]
    subset_rows = summarise(subset)

    out = Console(width=max(Console().width, 150))
    tables = [(f"today's scenes ({len(base_scenes)})", COLUMNS, rows)]
    if traps:
        tables += [(f"trap scenes ({len(scenes) - len(base_scenes)})", COLUMNS, trap_rows),
                   ("trap families: success", FAMILY_COLUMNS, family_rows)]
    tables.append((f"loss-free point-robot scenes ({len({r['scenario'] for r in subset})})", COLUMNS, subset_rows))
    for title, columns, table_rows in tables:
        table = Table(title=f"controllers: {title}")
        for column in columns:
            table.add_column(column, justify="left" if column in ("law", "guard") else "right")
        for row in table_rows:
            table.add_row(*(_cell(row, c) for c in columns))
        out.print(table)
    if only is not None:  # a few scenes: every run on its own line too
        for r in results:
            ratio = "-" if r["time_ratio"] is None else f"{r['time_ratio']:.2f}"
            out.print(f"{r['scenario']} {r['law']} guard {'on' if r['guard'] else 'off'}: "
                      f"{'success' if r['success'] else 'failed'}, T = {r['rendezvous_time_s']} s, T/T* {ratio}, "
                      f"stalled {r['stalled']}, reversals {r.get('command_reversals', 0)}")
    cores = args.workers
    out.print(f"{len(tasks)} runs in {wall:.1f} s wall on {cores} worker{'s' if cores > 1 else ''}")

    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1), encoding="utf-8")
    if not args.no_write:
        write_figure(args.figure, rows, subset_rows, family_rows)
        try:
            figure_ref = args.figure.resolve().relative_to(args.out.resolve().parent)
        except ValueError:
            figure_ref = args.figure
        counts = {
            "point": sum(1 for s in base_scenes if s["swarm"].get("robot_radius", 0) == 0),
            "bodies": sum(1 for s in base_scenes if s["swarm"].get("robot_radius", 0) > 0),
            "lossy": sum(1 for s in base_scenes if s.get("sim", {}).get("packet_loss", 0) > 0),
        }
        trap_text = ""
        if traps:
            trap_text = f"""
Trap families (sim/traps.py, {args.traps} scenes each, seed {args.seed}, point robots unless said, dt 0.1 s,
no loss): `link` (obstacles on the segments between linked robots of a chain), `ring` (robots
evenly spaced round an obstacle, exactly symmetric), `wall` (two groups linked across a wall of
overlapping disks), `pack` (12-30 bodies of 0.25 m starting packed: a long row, or two packs).

Trap scenes:

{markdown_table(trap_rows)}

Success per family:

{markdown_table(family_rows, FAMILY_COLUMNS)}
"""
        section = f"""## Controllers (`tether bench controllers`)

`tether bench controllers --traps {args.traps}`: {len(base_scenes)} scenes (seed {args.seed}): paper9, paper3, their 30 %-loss and 0.25 m-body
variants, and random connected scenes of 5-25 robots with 0-4 obstacles, steps of 0.1-0.3 s, packet
loss 0-50 % ({counts['point']} with point robots, {counts['bodies']} with 0.25 m bodies, {counts['lossy']} with loss), then the trap families.
Each run stops at agreement (every robot within `rendezvous_radius` of the centroid; for bodies
(4/3) R sqrt(N), 1.0 m for 9 bodies), when the spread has dropped by less than {STALL_DROP_M * 1000:.0f} mm in
{STALL_WINDOW_S:.0f} s (stalled), or at the scene's duration ({RANDOM_DURATION_S:.0f} s for random scenes).
Success = agreement with no broken link, no obstacle hit and no body collision. T/T* =
rendezvous time / (d / V + V / (2 a)), d the largest distance of a robot to the final centroid,
V = max_speed, a = max_accel (2 m/s^2), over successful runs. Reversals: consecutive commands of
a robot over 0.2 m/s more than 90 degrees apart, summed over the runs; max accel: the largest
change of a command between ticks, per second.
Gains: {bench_gains_text()}.
{len(tasks)} runs took {wall:.0f} s on {cores} worker{'s' if cores > 1 else ''}.

Today's scenes:

{markdown_table(rows)}
{trap_text}
Loss-free point-robot scenes only:

{markdown_table(subset_rows)}

![success rate and time ratio per law]({figure_ref})
"""
        write_section(args.out, section)
        out.print(f"wrote {args.out} and {args.figure}")
    return 0
