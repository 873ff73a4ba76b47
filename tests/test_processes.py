"""sim.processes: stopping a child (SIGTERM, then SIGKILL after the grace) with real processes."""
from __future__ import annotations

import subprocess
import sys
import time

from sim.processes import ProcessGroup, stop_process


def _sleeper(on_sigterm: str) -> subprocess.Popen:
    """A Python child that handles SIGTERM with ``on_sigterm`` (a handler expression), then
    sleeps a minute; returned once its handler is in place."""
    code = ("import signal, sys, time\n"
            f"signal.signal(signal.SIGTERM, {on_sigterm})\n"
            "print('ready', flush=True)\n"
            "time.sleep(60)")
    process = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "ready"
    return process


def test_a_process_that_exits_on_sigterm_is_stopped_by_it():
    process = _sleeper("lambda *_: sys.exit(7)")
    assert stop_process(process, 10.0) == 7  # its own exit status: SIGTERM, not SIGKILL


def test_a_process_that_ignores_sigterm_is_killed_after_the_grace():
    process = _sleeper("signal.SIG_IGN")
    started = time.monotonic()
    assert stop_process(process, 0.5) == -9  # SIGKILL
    assert 0.5 <= time.monotonic() - started < 5.0


def test_a_finished_process_keeps_its_status(tmp_path):
    group = ProcessGroup()
    child = group.start("done", [sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "done.log")
    child.process.wait(10)
    assert group.stop(child) == 3
    assert child.log_file.closed
