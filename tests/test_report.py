"""The docs' tables are generated from the committed result files (benchmarks/report.py)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks import report  # noqa: E402
from benchmarks import results  # noqa: E402
from benchmarks.results import machine_info, read_result, write_result  # noqa: E402


def test_committed_docs_match_committed_results():
    assert report.main(["--check"]) == 0, "a docs table differs from benchmarks/results/*.json: run `make report`"


def test_every_result_file_has_its_provenance():
    for path in sorted((ROOT / "benchmarks" / "results").glob("*.json")):
        record = json.loads(path.read_text())
        assert set(record) >= {"name", "command", "date", "machine", "versions", "results"}, path.name
        assert record["name"] == path.stem
        assert {"cpu", "cores", "torch_threads"} <= set(record["machine"]), path.name
        assert "torch" in record["versions"], path.name


def test_render_fills_blocks_and_rejects_unknown_names(tmp_path, monkeypatch):
    monkeypatch.setitem(report.TABLES, "demo", lambda: "| a |\n|---|\n| 1 |\n")
    text = "before\n<!-- report:demo -->\nstale\n<!-- /report:demo -->\nafter\n"
    assert report.render(text) == "before\n<!-- report:demo -->\n| a |\n|---|\n| 1 |\n<!-- /report:demo -->\nafter\n"
    with pytest.raises(ValueError, match="unknown report block 'nope'"):
        report.render("<!-- report:nope -->\n<!-- /report:nope -->")


def test_result_round_trip_and_errors(tmp_path):
    path = write_result("probe", {"x": 1.5}, directory=tmp_path)
    assert path == tmp_path / "probe.json"
    record = read_result("probe", directory=tmp_path)
    assert record["results"] == {"x": 1.5} and record["name"] == "probe"
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    if head.returncode == 0:  # a checkout: the result names the commit it was measured with
        assert record["code"]["commit"] == head.stdout.strip() and isinstance(record["code"]["modified"], bool)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        read_result("missing", directory=tmp_path)
    with pytest.raises(ValueError, match="name must be a plain file stem"):
        write_result("../escape", {}, directory=tmp_path)


@pytest.mark.parametrize("value, text", [(1234.5, "1,234"), (0.95, "0.950"), (3e-7, "3.00e-07"), (12, "12"),
                                         (True, "yes"), (None, "n/a")])
def test_number_format(value, text):
    assert report.fmt(value) == text


def test_experiment_tables_leave_out_result_files_that_hold_no_runs(tmp_path, monkeypatch):
    # ball_in_cup_anatomy.json (benchmarks/ball_in_cup_anatomy.py) shares the experiments' prefix but holds no runs
    run = {"method": "PoWER", "batch": 1, "seed": 0, "sigma_q": 0.1, "imitation_success_rate": 0.0,
           "success_rate": 0.92, "episodes": 200, "wall_s": 60.0}
    write_result("ball_in_cup_power", {"script": "train/ball_in_cup.py", "runs": [run]}, directory=tmp_path)
    write_result("ball_in_cup_anatomy", {"sources": {"ball_in_cup_power": {}}}, directory=tmp_path)
    monkeypatch.setattr(report, "RESULTS_DIR", tmp_path)
    monkeypatch.setattr(report, "read_result", lambda name: read_result(name, directory=tmp_path))
    text = report.ball_in_cup_table()
    assert "| PoWER (1 per update) | 0 | 0.100 | default | 0 % | 92 % | none | not reached | 200 | 60.0 |" in text
    assert "`ball_in_cup_power.json`" in text and "anatomy" not in text
    with pytest.raises(FileNotFoundError, match="tball_"):
        report.tball_table()


def test_result_names_the_checkout_at_the_start_of_the_measurement(tmp_path, monkeypatch):
    # a long run in a shared working tree: the tree is committed to between machine_info() and write_result()
    checkouts = iter([{"commit": "a" * 40, "modified": False}, {"commit": "b" * 40, "modified": True}])
    monkeypatch.setattr(results, "code_version", lambda: next(checkouts))
    start = machine_info()
    record = read_result("probe", directory=write_result("probe", {}, start=start, directory=tmp_path).parent)
    assert record["code"] == {"commit": "a" * 40, "modified": False}  # the code that was measured
    assert record["code_end"] == {"commit": "b" * 40, "modified": True} and "code" not in record["machine"]
    monkeypatch.setattr(results, "code_version", lambda: {"commit": "c" * 40, "modified": False})
    record = read_result("probe", directory=write_result("probe", {}, start=machine_info(), directory=tmp_path).parent)
    assert record["code"] == {"commit": "c" * 40, "modified": False} and "code_end" not in record
    record = read_result("probe", directory=write_result("probe", {}, directory=tmp_path).parent)  # no start
    assert record["code"] == {"commit": "c" * 40, "modified": False} and "code_end" not in record


def test_provenance_of_a_merged_result_names_the_runs_that_measured_it(tmp_path, monkeypatch):
    part = {"name": "learning_reach", "command": "learning.py --tasks reach --threads 1 --json", "date": "D1",
            "machine": {"cpu": "CPU", "cores": 2, "torch_threads": 1, "load_1min_start": 0.5, "load_1min_end": 2.0}}
    write_result("merged", {"parts": [part, {**part, "name": "learning_via_point", "date": "D2"}]}, directory=tmp_path)
    write_result("single", {"x": 1.0}, directory=tmp_path)
    monkeypatch.setattr(report, "read_result", lambda name: read_result(name, directory=tmp_path))
    merged, single = report.provenance("merged"), report.provenance("single")
    assert "`learning_reach.json`: `learning.py --tasks reach --threads 1 --json`, D1, CPU (2 cores, 1 torch threads), " \
           "load 0.5 -> 2.0" in merged and "`learning_via_point.json`" in merged and ", D2, " in merged
    record = read_result("single", directory=tmp_path)
    assert single.startswith(f"<sub>`single.json`: `{record['command']}`, {record['date']}, ")
