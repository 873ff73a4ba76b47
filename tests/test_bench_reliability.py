"""bench/reliability.py's report: a run of some rows (``--only``) with ``--write`` replaces
those rows and keeps the others from the report's JSON, so the markdown and the JSON beside
it always describe the same measurements. The trials themselves run real agents and are the
suite's own business (docs/reliability.md); here each row's trial is a function returning
the metrics a trial returns, because what is under test is the report, not the trial."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "reliability.py"


def _module():
    spec = importlib.util.spec_from_file_location("bench_reliability", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_reliability"] = module
    spec.loader.exec_module(module)
    return module


def _trial(time_s: float):
    def run(workdir: Path) -> dict:
        return {"links_broken": 0, "obstacle_hits": 0, "collisions": 0, "converged": True,
                "rendezvous_time_s": time_s, "connected_throughout": True}
    return run


def test_merged_rows_replace_what_ran_keep_the_rest_in_suite_order_and_keep_unknown_rows():
    reliability = _module()
    old = [{"fault": "a", "trials": [1]}, {"fault": "retired", "trials": [2]}, {"fault": "b", "trials": [3]}]
    new = [{"fault": "b", "trials": [4]}, {"fault": "c", "trials": [5]}]
    merged = reliability.merged_rows(new, old, order=["c", "a", "b"])
    assert merged == [{"fault": "c", "trials": [5]}, {"fault": "a", "trials": [1]}, {"fault": "b", "trials": [4]},
                      {"fault": "retired", "trials": [2]}]


def test_load_rows_of_a_missing_or_broken_json_is_empty(tmp_path):
    reliability = _module()
    assert reliability.load_rows(tmp_path / "none.json") == []
    (tmp_path / "broken.json").write_text("{not json")
    assert reliability.load_rows(tmp_path / "broken.json") == []
    (tmp_path / "odd.json").write_text(json.dumps({"rows": [{"fault": "a"}, 3, {"no": "name"}]}))
    assert reliability.load_rows(tmp_path / "odd.json") == [{"fault": "a"}]


def test_a_run_of_some_rows_writes_them_over_the_earlier_report_and_keeps_the_others(tmp_path, monkeypatch):
    reliability = _module()
    suite = [("fault-free (loopback)", "0", _trial(8.9)), ("slow agent", "0", _trial(9.5)),
             ("kernel loss 10 %", "10 %", _trial(9.1))]
    monkeypatch.setattr(reliability, "rows", lambda netns_ok: suite)
    report = tmp_path / "reliability.md"
    assert reliability.main(["--write", str(report), "--fuzz", "5"]) == 0
    suite[1:] = [("slow agent", "0", _trial(12.0)), ("kernel loss 10 %", "10 %", _trial(7.7))]
    assert reliability.main(["--write", str(report), "--fuzz", "5", "--only", "kernel loss", "--trials", "2"]) == 0
    rows = json.loads(report.with_suffix(".json").read_text())["rows"]
    assert [row["fault"] for row in rows] == ["fault-free (loopback)", "slow agent", "kernel loss 10 %"]
    assert [t["rendezvous_time_s"] for t in rows[1]["trials"]] == [9.5]  # not run again: kept
    assert [t["rendezvous_time_s"] for t in rows[2]["trials"]] == [7.7, 7.7]  # run again, two trials
    text = report.read_text()
    assert "| slow agent | 1 |" in text and "| kernel loss 10 % | 2 |" in text
    assert "(fault-free: 8.9)" in text  # the reference row came from the kept rows
