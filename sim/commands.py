"""The simulator-side commands: `tether sim`, `tether launch`, `tether plot`, `tether
drives`, `tether bench`.

Their options are declared in ``agent.cli``; each ``run_NAME(args) -> int`` reads them,
calls the library (``sim.runner``, ``sim.launch``, ``sim.figures``, ``sim.drives``,
``sim.bench``) and prints. Heavy dependencies (rich, matplotlib, python-can) are imported
inside the command that needs them. InputError (exit status 2) for a bad option or file.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from agent.errors import InputError


def _write_json(path: Path, result: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")


def goal_status(result: dict[str, Any]) -> int:
    """Exit status of a run's result (agent.cli): 0 the swarm met with no broken link, 1 not."""
    from agent.cli import EXIT_GOAL_FAILED, EXIT_OK

    return EXIT_OK if result.get("converged") and result.get("links_broken") == 0 else EXIT_GOAL_FAILED


# ------------------------------------------------------------------ tether sim


def run_sim(args: argparse.Namespace) -> int:
    """`tether sim SCENARIO`: simulate centrally; summary, ``--json`` result, ``--plot`` figures,
    ``--mcap`` recording (the channels `tether launch` records, ``sim.sim_mcap``)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from agent.scenario import load_scenario
    from sim.report import print_summary
    from sim.runner import simulate

    scenario = load_scenario(args.scenario)
    console = Console(stderr=True)
    recording = None
    if getattr(args, "mcap", None) is not None:
        from sim.sim_mcap import SimulationRecording

        try:
            recording = SimulationRecording(args.mcap, scenario, Path(args.scenario))
        except (OSError, RuntimeError, ValueError) as error:  # foxglove-sdk raises its own for a bad file
            raise InputError(f"--mcap: cannot write {args.mcap}: {getattr(error, 'strerror', None) or error}") from None
    try:
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                      TextColumn("{task.completed:.1f}/{task.total:.0f} s"),
                      TimeElapsedColumn(), console=console, disable=args.quiet, transient=True) as progress:
            task = progress.add_task(f"simulating {scenario.name}", total=scenario.sim.duration)
            run = simulate(scenario, on_progress=lambda t: progress.update(task, completed=t), recording=recording)
    finally:
        if recording is not None:
            recording.close()
    if recording is not None and not args.quiet:
        console.print(f"recording: {recording.path}")
    if args.json:
        _write_json(args.json, run.result)
    if not args.quiet:
        print_summary(run.result, console=console)
    if args.plot:
        from sim.figures import write_run_figures

        for path in write_run_figures(run, scenario, args.plot):
            if not args.quiet:
                console.print(f"figure: {path}")
    return goal_status(run.result)


# ------------------------------------------------------------------ tether launch


def run_launch(args: argparse.Namespace) -> int:
    """`tether launch SCENARIO`: one agent process per robot plus a monitor (``sim.launch``)."""
    from rich.console import Console

    from agent.scenario import load_scenario
    from sim.launch import LaunchSettings, agent_summaries, launch
    from sim.report import print_summary

    scenario = load_scenario(args.scenario)
    settings = LaunchSettings(
        drop=args.drop, time_scale=args.time_scale, swarm=args.swarm, mcap_path=args.mcap,
        record=args.plot is not None, multicast=args.multicast, router=args.router, startup_s=args.startup, timeout_s=args.timeout,
        log_dir=args.log_dir, start_drives=not args.no_drives, show_progress=not args.quiet,
        foxglove_port=args.foxglove, insecure=args.insecure, cpu_latency_us=args.cpu_latency_us,
    )
    console = Console(stderr=True)
    outcome = launch(scenario, args.scenario, settings, console)
    if outcome.interrupted:
        return 130
    if args.json:
        _write_json(args.json, outcome.result)
    if not args.quiet:
        print_summary(outcome.result, title=f"tether launch: {scenario.name} ({len(scenario.robots)} agent processes)",
                      console=console)
        for line in agent_summaries(outcome.agents, settings.time_scale):
            console.print(line)
    if outcome.failure is not None:  # the result JSON is written; figures of a broken run are not drawn
        from agent.errors import RunFailed

        raise RunFailed(outcome.failure)
    if args.plot:
        from sim.figures import plot_recording

        for path in plot_recording(outcome.mcap_path, args.plot, args.scenario):
            if not args.quiet:
                console.print(f"figure: {path}")
    return goal_status(outcome.result)


# ------------------------------------------------------------------ tether plot


def run_plot(args: argparse.Namespace) -> int:
    """`tether plot FILE.mcap`: the simulator's figures from a recording; prints their paths."""
    from sim.figures import plot_recording

    for path in plot_recording(args.recording, args.out, args.scenario):
        print(path)
    return 0


# ------------------------------------------------------------------ tether bench


def bench_output_dir(repository: Path) -> Path:
    """Where `tether bench` writes by default: the repository's ``docs/`` when tether runs
    from a source checkout (``repository`` has pyproject.toml and docs/), else the current
    directory (never the installed package)."""
    if (repository / "pyproject.toml").is_file() and (repository / "docs").is_dir():
        return repository / "docs"
    return Path.cwd()


def run_bench(args: argparse.Namespace) -> int:
    """`tether bench SUITE` (``sim.bench``); unset ``--laws``/``--out``/``--figure`` take
    the suite's defaults (every law; benchmarks.md and figures/bench-controllers.png of
    :func:`bench_output_dir`)."""
    from agent.laws import law_names
    from sim import bench

    if args.laws is None:
        args.laws = ",".join(law_names())
    folder = bench_output_dir(bench.REPO)
    if args.out is None:
        args.out = folder / "benchmarks.md"
    if args.figure is None:
        args.figure = folder / "figures" / "bench-controllers.png"
    return bench.run(args)


# ------------------------------------------------------------------ tether drives


def parse_nodes(text: str) -> list[int]:
    """``--nodes``: '0,1' -> [0, 1]; InputError for anything else."""
    from agent.hal.odrive_protocol import MAX_NODE_ID

    try:
        nodes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise InputError(f"--nodes: expected comma-separated integers, got {text!r}") from None
    if not nodes or len(set(nodes)) != len(nodes) or \
            not all(0 <= node <= MAX_NODE_ID for node in nodes):
        raise InputError(f"--nodes: need distinct node ids 0..63, got {text!r}")
    return nodes


def run_drives(args: argparse.Namespace) -> int:
    """`tether drives`: simulated ODrive axes on a python-can bus until SIGINT/SIGTERM; fault
    injection by signal, reports on stderr (``sim.drives.serve``)."""
    from sim.drives import serve

    return serve(args)
