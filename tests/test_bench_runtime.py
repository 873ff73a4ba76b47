"""bench/runtime.py on 2 real agents for a few seconds, run as the script it is: every column
of its row is measured (a None means that measurement broke), and the markdown has one line
per row. No timing asserts: the numbers go to docs/benchmarks.md, not into a test."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.swarm]

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "runtime.py"


def test_a_small_case_measures_every_column(tmp_path):
    completed = subprocess.run([sys.executable, str(SCRIPT), "--agents", "2", "--seconds", "2",
                                "--keep-logs", str(tmp_path), "--cpu-latency", "0"], capture_output=True, text=True, timeout=180)
    assert completed.returncode == 0, completed.stderr[-3000:]
    lines = completed.stdout.splitlines()
    rows = [json.loads(line) for line in lines if line.startswith("{")]
    assert len(rows) == 1, completed.stdout
    row = rows[0]
    missing = [key for key, value in row.items() if value is None]
    assert not missing, (missing, row)
    assert row["agents"] == 2
    assert 0.0 < row["latency_p50_ms"] <= row["latency_p99_ms"]
    assert row["cpu_main_ms_per_tick"] > 0.0 and row["cpu_zenoh_ms_per_tick"] >= 0.0
    assert row["rss_mb_per_agent"] > 10.0
    table = lines[lines.index(next(line for line in lines if line.startswith("| agents |"))):]
    header, body = [cell.strip() for cell in table[0].split("|")[1:-1]], [cell.strip() for cell in table[2].split("|")[1:-1]]
    assert len(body) == len(header) > 10 and body[0] == "2", table[:3]
    assert "-" not in body, table[:3]  # a column not measured shows as "-"
    logs = list(tmp_path.glob("*.log"))
    assert logs, "the agents' logs are kept with --keep-logs"
    # --cpu-latency 0: every agent held the PM QoS request (or, not root, said it could not)
    assert row["cpu_latency"] == "0 us"
    wanted = "cpu_latency" if os.access("/dev/cpu_dma_latency", os.W_OK) else "cpu_latency_unavailable"
    events = {log.name: [json.loads(line).get("event") for line in log.read_text().splitlines() if line.startswith("{")]
              for log in logs if "router" not in log.name}
    assert len(events) >= 3 and all(wanted in found for found in events.values()), events
