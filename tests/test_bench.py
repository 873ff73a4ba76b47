"""`tether bench controllers` (sim/bench.py): a small run produces the table with the right
columns, writes only its own section of the markdown file, and the scene suite is what the
issue asks for. No timing asserts: timings are reported in the table, not tested."""
from __future__ import annotations

import argparse
import json

import numpy as np

from agent.cli import build_parser, main
from sim import bench
from agent.scenario import parse_scenario


def _args(tmp_path, **overrides) -> argparse.Namespace:
    argv = ["controllers", "--scenes", "7", "--laws", "fast,consensus", "--out", str(tmp_path / "benchmarks.md"),
            "--figure", str(tmp_path / "figures" / "controllers.png"), "--json", str(tmp_path / "runs.json"), "--traps", "1"]
    for key, value in overrides.items():
        argv += [f"--{key}", str(value)]
    return build_parser().parse_args(["bench", *argv])


def test_small_run_writes_table_section_and_figure(tmp_path, capsys):
    out = tmp_path / "benchmarks.md"
    out.write_text(
        "# Benchmarks\n\n<!-- bench:sim-scale -->\nother suite's table\n<!-- /bench:sim-scale -->\n\n"
        "<!-- bench:controllers -->\nstale\n<!-- /bench:controllers -->\n\ntrailing text\n",
        encoding="utf-8",
    )
    assert bench.run(_args(tmp_path)) == 0
    printed = capsys.readouterr().out
    for column in ("law", "guard", "success", "broken link", "obstacle hit", "collision", "median T/T*", "p90 T/T*",
                   "reversals", "max accel", *bench.FAMILIES):
        assert column in printed
    text = out.read_text(encoding="utf-8")
    assert "other suite's table" in text and "trailing text" in text and "stale" not in text
    assert text.count(bench.MARKER_BEGIN) == 1 and text.count(bench.MARKER_END) == 1
    section = text.split(bench.MARKER_BEGIN)[1].split(bench.MARKER_END)[0]
    header = "| " + " | ".join(bench.COLUMNS) + " |"
    assert section.count(header) == 3  # today's scenes, trap scenes (one of each family), loss-free point scenes
    assert section.count("| " + " | ".join(bench.FAMILY_COLUMNS) + " |") == 1
    rows = [line for line in section.splitlines() if line.startswith("| fast") or line.startswith("| consensus")]
    assert len(rows) == 16  # 2 laws x guard off/on x (3 tables + the families)
    assert sum(len(row.strip("|").split("|")) == len(bench.COLUMNS) for row in rows) == 12
    assert sum(len(row.strip("|").split("|")) == len(bench.FAMILY_COLUMNS) for row in rows) == 4
    assert (tmp_path / "figures" / "controllers.png").stat().st_size > 1000
    runs = json.loads((tmp_path / "runs.json").read_text())
    assert len(runs) == (7 + len(bench.FAMILIES)) * 2 * 2
    guarded = [r for r in runs if r["guard"]]
    assert not any(r["broken"] or r["obstacle_hit"] or r["collision"] for r in guarded)
    assert all(r["max_speed_mps"] <= 1.2 + 1e-9 for r in runs)
    # guarded commands change by at most max_accel (2 m/s^2) between ticks and never reverse
    assert all(r["max_command_accel_mps2"] <= 2.0 + 1e-6 and r["command_reversals"] == 0 for r in guarded)
    # T* counts the acceleration limit: d / V + V / (2 a)
    assert all(r["lower_bound_s"] > 0.25 for r in runs)


def test_cli_entry_point_runs_the_suite(tmp_path):
    code = main(["bench", "controllers", "--scenes", "2", "--traps", "0", "--laws", "fast", "--no-write"])
    assert code == 0
    assert main(["bench", "controllers", "--traps", "-1", "--no-write"]) == 2


def test_trap_families_are_seeded_valid_and_what_they_say():
    from sim.traps import FAMILIES, family_of, trap_suite

    scenes = trap_suite(6, seed=0)
    assert [family_of(s["name"]) for s in scenes] == [f for f in FAMILIES for _ in range(6)]
    assert json.dumps(trap_suite(6, seed=0)) == json.dumps(scenes)
    for scene in scenes:
        parse_scenario(scene, scene["name"])  # valid and connected
        q = np.array([r["position"] for r in scene["robots"]])
        obstacles = [(np.array(o["center"]), o["radius"]) for o in scene["obstacles"]]
        family = family_of(scene["name"])
        if family == "link":  # some obstacle within 0.1 m of the segment between two consecutive robots
            assert any(any(_segment_distance(c, q[k], q[k + 1]) <= 0.1 + 1e-9 for k in range(len(q) - 1))
                       for c, _ in obstacles)
        elif family == "ring":  # evenly spaced round the one obstacle
            (centre, _), = obstacles
            radii = np.linalg.norm(q - centre, axis=1)
            assert np.allclose(radii, radii[0])
        elif family == "wall":  # robots on both sides of the wall's line
            axis = obstacles[-1][0] - obstacles[0][0]
            normal = np.array([-axis[1], axis[0]])
            side = (q - obstacles[0][0]) @ normal
            assert np.any(side > 0) and np.any(side < 0)
        else:
            assert scene["swarm"]["robot_radius"] == 0.25 and not obstacles


def _segment_distance(point, a, b):
    t = np.clip((point - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return float(np.linalg.norm(point - (a + t * (b - a))))


def test_suite_covers_the_issue_s_scene_space():
    scenes = bench.scene_suite(64, seed=0)
    assert len(scenes) == 64
    names = [s["name"] for s in scenes]
    assert "paper9" in names and "paper3" in names
    randoms = [s for s in scenes if s["name"].startswith("random")]
    counts = [len(s["robots"]) for s in randoms]
    assert min(counts) >= 5 and max(counts) <= 25
    assert {len(s["obstacles"]) for s in randoms} <= set(range(5))
    assert {s["sim"]["dt"] for s in randoms} == {0.1, 0.2, 0.3}
    assert {s["sim"]["packet_loss"] for s in randoms} <= {0.0, 0.1, 0.3, 0.5}
    assert {s["swarm"]["robot_radius"] for s in randoms} == {0.0, 0.25}
    for scene in scenes:
        parse_scenario(scene, scene["name"])  # valid and connected
    # Seeded: the same suite every time.
    assert json.dumps(bench.scene_suite(64, seed=0)) == json.dumps(scenes)


def test_summary_counts_and_time_ratios():
    runs = [
        dict(law="fast", guard=True, success=True, broken=False, obstacle_hit=False, collision=False, time_ratio=1.0, max_speed_mps=1.0),
        dict(law="fast", guard=True, success=True, broken=False, obstacle_hit=False, collision=False, time_ratio=3.0, max_speed_mps=0.5),
        dict(law="fast", guard=True, success=False, broken=True, obstacle_hit=True, collision=False, time_ratio=None, max_speed_mps=0.9),
    ]
    (row,) = bench.summarise(runs)
    assert row["success"] == 2 and row["broken link"] == 1 and row["obstacle hit"] == 1 and row["collision"] == 0
    assert row["median T/T*"] == 2.0
    assert np.isclose(row["p90 T/T*"], 2.8)
    assert row["max speed [m/s]"] == 1.0


def test_body_rendezvous_radius_from_body_size():
    assert bench.body_rendezvous_radius(9, 0.25) == 1.0
    assert bench.body_rendezvous_radius(25, 0.25) > bench.body_rendezvous_radius(9, 0.25)


def test_only_runs_the_named_scenes_and_writes_nothing(tmp_path, capsys):
    args = _args(tmp_path, only="paper3,ring00", guard="on")
    assert bench.run(args) == 0
    runs = json.loads((tmp_path / "runs.json").read_text())
    assert sorted((r["scenario"], r["law"], r["guard"]) for r in runs) == [
        ("paper3", "consensus", True), ("paper3", "fast", True), ("ring00", "consensus", True), ("ring00", "fast", True)]
    assert not (tmp_path / "benchmarks.md").exists() and not (tmp_path / "figures" / "controllers.png").exists()
    printed = capsys.readouterr().out
    assert "paper3 fast guard on: success" in printed
    assert main(["bench", "controllers", "--scenes", "7", "--traps", "0", "--only", "random77", "--no-write"]) == 2
