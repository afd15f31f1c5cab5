"""The demo's report on its own: sentences and files written from given numbers, no simulation or training."""

from __future__ import annotations

import ast
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import yaml

import cyclecorr.demo.report as report
from cyclecorr.demo import tiny_conf
from cyclecorr.demo.pipeline import Timer
from cyclecorr.eval.metrics import keypoint_auc


def _result(method: str, errors: list[float]) -> SimpleNamespace:
    e = np.asarray(errors, np.float64)
    keypoints = {"auc": {"mean": float(keypoint_auc(e).mean())}, "pck@10": {"mean": float((e <= 10).mean())}}
    return SimpleNamespace(method=method, errors=[e[:2], e[2:]], pairs=[{"name": "p0"}, {"name": "p1"}],
                           metrics={"num_pairs": 2, "num_keypoints": len(e), "keypoints": keypoints})


def test_findings_are_written_from_the_numbers():
    base = _result("ImageNet", [1.0, 2.0, 1.5, 3.0])
    iv = _result("IV", [40.0, 45.0, 30.0, 49.0])
    ccl = _result("CCL", [1.0, 2.0, 1.5, 3.0])  # the same errors as the baseline: no difference
    heat = [{"model": "IV", "variance_present": 4.0, "variance_absent": 9.0},
            {"model": "IV", "variance_present": 9.0, "variance_absent": 4.0}]
    lines = report.findings([base, iv, ccl], heat, tiny_conf())
    assert lines[0].startswith("On 2 cross-scene pairs (4 keypoints), the best AUC@[1..50] is")
    assert any(line.startswith("CCL is better than IV: AUC difference +") for line in lines)
    assert any(line.startswith("CCL is not distinguishable from ImageNet: AUC difference +0.000") for line in lines)
    assert any(line.startswith("IV is worse than ImageNet") for line in lines)
    assert "for 1 of 2 query point(s)" in lines[-1]


def test_configs_and_summary_files(tmp_path):
    conf = tiny_conf({"out": str(tmp_path)})
    configs = report.write_configs(tmp_path, conf, {"loss": {"name": "identical"}}, {"loss": {"name": "cycle"}})
    assert [p.name for p in configs.values()] == ["demo.yaml", "identical.yaml", "ccl.yaml"]
    assert yaml.safe_load(configs["CCL training"].read_text()) == {"loss": {"name": "cycle"}}
    assert yaml.safe_load(configs["demo"].read_text())["train"] == conf["train"]
    timer = Timer()
    with timer.stage("evaluation"):
        pass
    runs = {"CCL": {"summary": {"written": "start"}}}
    path = report.write_summary(tmp_path, tmp_path / "report.md", conf, timer, {"bench": tmp_path / "b"},
                                [_result("CCL", [1.0, 2.0, 3.0, 4.0])], [], runs)
    summary = json.loads(path.read_text())
    assert summary["data"] == {"bench": str(tmp_path / "b")} and summary["validation"] == {"CCL": {"written": "start"}}
    assert set(summary["metrics"]["CCL"]) == {"auc", "pck@10"} and set(summary["timings"]) == {"evaluation"}


def test_the_report_only_reads():
    """The report trains, simulates and benchmarks nothing: it imports none of the modules that do."""
    tree = ast.parse(Path(report.__file__).read_text(encoding="utf-8"))
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    parts = {m.split(".")[1] for m in imported if m.startswith("cyclecorr.")}
    assert not parts & {"train", "sim"}, sorted(imported)
    assert not imported & {"cyclecorr.eval", "cyclecorr.eval.benchmark", "cyclecorr.eval.methods"}, sorted(imported)
