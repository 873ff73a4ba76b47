"""In-process A/B of ``World.step``: the code of a reference tree (a git worktree of an earlier
commit) against this tree, on bench/sim_scale.py's 1000-robot scene, step by step.

    .venv/bin/python bench/sim_step_ab.py --reference ../tree-of-main [--pairs 6]
        [--steps 200] [--guard on] [--probe agent.guard:project,...]

Exit status 0 when the two worlds end in the same state, 1 when they differ (the change is
not bit for bit), 2 for bad arguments (a reference without agent/ and sim/, counts below 1, a
probe that names no function).

On a shared host a whole run's speed drifts by +-10 % within minutes (docs/benchmarks.md), far
more than a change of a few per cent. Here both worlds live in one process and take their steps
alternately (A B, then B A), so every drift of the host falls on both: the ratio of their CPU
times over ``--steps`` steps repeats within about +-1 % (identical code: 0.98-1.00). The
reference tree's ``agent`` and ``sim`` packages are copied to a temporary folder as
``reference_agent`` and ``reference_sim`` (their absolute imports renamed) and its ``fast`` law
is registered under that name for the reference world. At the end the two worlds' states are
compared array for array (the same commands give the same bits).

``--probe module:function``: that function of this tree runs twice per call (the second result
is used): the ratio then says what it costs in the step, with the caches and the heap as the
step leaves them (its time measured alone is often a third of that).
"""
from __future__ import annotations

import importlib
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

from agent.cli import OneLineArgumentParser

import numpy as np

import sim_scale  # bench/sim_scale.py, beside this script

FIELDS = ("position", "heading", "velocity", "links", "edge_owner", "edge_other", "edge_known_position",
          "edge_known_velocity", "edge_age_ticks", "edge_confirmed")


def reference_packages(tree: Path, into: Path) -> None:
    """Copy ``tree``'s agent/ and sim/ to ``into`` as reference_agent/ and reference_sim/."""
    rename = [(re.compile(rf"\b(from|import) {name}(\.| import|$)", re.M), rf"\1 reference_{name}\2")
              for name in ("agent", "sim")]
    for name in ("agent", "sim"):
        shutil.copytree(tree / name, into / f"reference_{name}", ignore=shutil.ignore_patterns("__pycache__"))
        for path in (into / f"reference_{name}").rglob("*.py"):
            text = path.read_text()
            for pattern, replacement in rename:
                text = pattern.sub(replacement, text)
            path.write_text(text)


def bench_world(package: str, guard: bool):  # noqa: ANN201 - a World of either tree
    """bench/sim_scale.measure's 1000-robot scene (fast law) with ``package``'s World."""
    brain = importlib.import_module(f"{package}agent.brain")
    world = importlib.import_module(f"{package}sim.world")
    settings = brain.ControllerSettings(law="fast", k=3.0, gain=5.0, max_speed=1.0, comm_range=sim_scale.COMM_RANGE_M,
                                        hysteresis=0.05, tick_s=0.1, margin=0.01, max_accel=2.0, guard=guard)
    positions, centers, radii = sim_scale.bench_scene(1000)
    config = world.WorldConfig(settings=settings, obstacle_centers=centers, obstacle_radii=radii,
                               sensing_range=sim_scale.COMM_RANGE_M, packet_loss=0.1)
    return world.World(config, positions, np.zeros(positions.shape[0]), seed=1)


def probe(target: str) -> None:
    """Make ``module:function`` of this tree run twice per call."""
    module_name, _, name = target.partition(":")
    module = importlib.import_module(module_name)
    original = getattr(module, name)

    def twice(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        original(*args, **kwargs)
        return original(*args, **kwargs)

    setattr(module, name, twice)


def main() -> int:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", type=Path, required=True, help="a tree (git worktree) with agent/ and sim/")
    parser.add_argument("--pairs", type=int, default=6, help="runs of --steps steps of both worlds")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--guard", choices=("on", "off"), default="on")
    parser.add_argument("--probe", default="", help="comma-separated module:function of this tree to run twice")
    args = parser.parse_args()
    reference = args.reference.resolve()
    missing = [name for name in ("agent", "sim") if not (reference / name / "__init__.py").is_file()]
    if missing:
        parser.error(f"--reference: {reference} has no {' and no '.join(f'{name}/' for name in missing)} package")
    for flag, value in (("--pairs", args.pairs), ("--steps", args.steps)):
        if value < 1:
            parser.error(f"{flag}: must be at least 1, got {value}")
    targets = list(filter(None, args.probe.split(",")))
    for target in targets:
        module_name, _, name = target.partition(":")
        try:
            found = callable(getattr(importlib.import_module(module_name), name, None)) if name else False
        except ImportError:
            found = False
        if not found:
            parser.error(f"--probe: {target!r} is not module:function of this tree")
    with tempfile.TemporaryDirectory() as folder:
        reference_packages(reference, Path(folder))
        sys.path.insert(0, folder)
        reference_laws = importlib.import_module("reference_agent.laws")
        reference_laws._loaded["fast"] = importlib.import_module("reference_agent.laws.fast").LAW
        worlds = {"reference": bench_world("reference_", args.guard == "on"), "this": bench_world("", args.guard == "on")}
        for target in targets:
            probe(target)
        for world in worlds.values():  # warm-up
            world.step()
        rates: dict[str, list[float]] = {name: [] for name in worlds}
        ratios = []
        clock = time.process_time
        for _ in range(args.pairs):
            spent = dict.fromkeys(worlds, 0.0)
            for world in worlds.values():
                world.reset()
            for step in range(args.steps):
                for name in (("reference", "this") if step % 2 == 0 else ("this", "reference")):
                    started = clock()
                    worlds[name].step()
                    spent[name] += clock() - started
            for name, seconds in spent.items():
                rates[name].append(args.steps / seconds)
            ratios.append(spent["reference"] / spent["this"])
        first, second = worlds["reference"].state, worlds["this"].state
        same = all(np.array_equal(getattr(first, f), getattr(second, f))
                   and getattr(first, f).dtype == getattr(second, f).dtype for f in FIELDS)
    for name, values in rates.items():
        print(f"{name:9s} steps/s (CPU): " + " ".join(f"{value:.1f}" for value in values))
    print(f"speed this / reference: median {np.median(ratios):.3f} (least {min(ratios):.3f}, most {max(ratios):.3f}); "
          f"final states equal: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
