"""bench/sim_step_ab.py run as the script it is: the same tree as reference ends in the same
state (exit 0), a tree whose guard projects fewer rounds does not (exit 1), a reference that is
not a tree is bad input (exit 2). No timing asserts: its ratios go to docs/benchmarks.md."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "sim_step_ab.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_the_same_code_ends_in_the_same_state():
    completed = run("--reference", str(ROOT), "--pairs", "1", "--steps", "4")
    assert completed.returncode == 0, completed.stderr[-2000:]
    assert "final states equal: True" in completed.stdout


def test_a_changed_guard_is_told_apart(tmp_path):
    for name in ("agent", "sim"):
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    guard_sets = tmp_path / "agent" / "guard_sets.py"
    text = guard_sets.read_text()
    assert "\nPROJECTION_ROUNDS = 6\n" in text
    guard_sets.write_text(text.replace("\nPROJECTION_ROUNDS = 6\n", "\nPROJECTION_ROUNDS = 1\n"))
    completed = run("--reference", str(tmp_path), "--pairs", "1", "--steps", "30")
    assert completed.returncode == 1, (completed.stdout, completed.stderr[-2000:])
    assert "final states equal: False" in completed.stdout


def test_a_reference_without_the_packages_is_bad_input(tmp_path):
    completed = run("--reference", str(tmp_path))
    assert completed.returncode == 2
    assert f"--reference: {tmp_path} has no agent/ and no sim/ package" in completed.stderr
