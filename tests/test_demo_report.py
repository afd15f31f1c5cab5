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


ROLES = {"baseline": "ImageNet", "start": "start", "IV written": "IV written (step 2 of 4)", "IV last": "IV last",
         "CCL + IV written": "CCL + IV written (its start)", "CCL + IV last": "CCL + IV last"}


def test_findings_are_written_from_the_numbers():
    good, bad = [1.0, 2.0, 1.5, 3.0], [40.0, 45.0, 30.0, 49.0]
    errors = {"baseline": good, "start": bad, "IV written": good, "IV last": bad, "CCL + IV written": good,
              "CCL + IV last": [1.0, 2.0, 1.5, 3.5]}
    results = [_result(ROLES[role], e) for role, e in errors.items()]
    heat = [{"model": "IV", "variance_present": 4.0, "variance_absent": 9.0},
            {"model": "IV", "variance_present": 9.0, "variance_absent": 4.0}]
    lines = report.findings(results, heat, tiny_conf(), ROLES)
    assert lines[0].startswith("On 2 cross-scene pairs of the test set (4 keypoints), the best AUC@[1..50] is")
    assert any(line.startswith("IV written (step 2 of 4) is better than start: AUC difference +") for line in lines)
    assert any(line.startswith("IV written (step 2 of 4) is better than IV last") for line in lines)
    assert ("CCL + IV written (its start) is the same model as IV written (step 2 of 4) (validation kept its start)."
            in lines)
    assert any(line.startswith("CCL + IV written (its start) is not distinguishable from ImageNet: AUC difference "
                               "+0.000 [+0.000, +0.000]") for line in lines)
    assert any(line.startswith("start is worse than ImageNet") for line in lines)
    assert any(line.startswith("So training gave a measured gain over the untrained start, and the run wrote it: IV written")
               for line in lines)
    assert "for 1 of 2 query point(s)" in lines[-1]
    # a gain in the last step that validation did not keep: said so, with what the validation saw
    missed = {**errors, "IV written": bad, "CCL + IV written": bad}
    runs = {"IV": {"summary": {"score": "fg_to_fg", "start": 0.9, "last": {"step": 4, "value": 0.8},
                               "written": "start"}}}
    lines = report.findings([_result(ROLES[role], e) for role, e in missed.items()], [], tiny_conf(), ROLES, runs)
    assert "So no written model is measurably above the untrained start in this run." in lines
    assert any(line.startswith("Training did give a measured gain, CCL + IV last over the untrained start, but "
                               "CCL + IV's validation did not select it") for line in lines)
    assert not any(line.startswith("Training did give a measured gain, IV last") for line in lines)  # not above
    # no gain: said so
    flat = [_result(ROLES[role], good) for role in errors]
    assert any(line.startswith("So no written model is measurably above the untrained start")
               for line in report.findings(flat, [], tiny_conf(), ROLES))


def test_a_written_start_is_evaluated_once():
    rows = {"start": ("start", Path("s")), "IV written (its start)": ("IV written", Path("a")),
            "IV last": ("IV last", Path("b")), "C written (its start)": ("C written", Path("c")),
            "C last": ("C last", Path("d"))}
    runs = {"IV": {"summary": {"written": "start"}}, "C": {"summary": {"written": "start"}}}
    assert report.same_weights(runs, rows) == {"IV written (its start)": "start", "C written (its start)": "start"}
    runs["IV"]["summary"]["written"] = "step 2"
    assert report.same_weights(runs, rows) == {"C written (its start)": "IV written (its start)"}
    runs["C"]["summary"]["written"] = "step 4"
    assert report.same_weights(runs, rows) == {}
    # a third run from IV (not from the run before it): its start is IV's written model
    rows.update({"K written (its start)": ("K written", Path("e")), "K last": ("K last", Path("f"))})
    runs["K"] = {"summary": {"written": "start"}, "start_from": "IV"}
    assert report.same_weights(runs, rows) == {"K written (its start)": "IV written (its start)"}
    assert report.start_role(runs, "K") == "IV written" and report.start_role(runs, "IV") == "start"
    runs["K"]["summary"]["written"] = "last"  # no validation: its written model is its last step
    assert report.same_weights(runs, rows) == {"K written (its start)": "K last"}


def test_paired_comparison_is_the_library_interval_clustered_by_pair():
    from cyclecorr.eval.metrics import paired_difference

    a, b = _result("a", [1.0, 9.0, 20.0, 3.0]), _result("b", [2.0, 30.0, 25.0, 3.0])
    mean, low, high = report.compare(a, b)
    expected = paired_difference(keypoint_auc(np.concatenate(a.errors)), keypoint_auc(np.concatenate(b.errors)),
                                 np.array([0, 0, 1, 1]))
    assert (mean, low, high) == expected and low < mean < high
    assert report.compare(a, _result("c", [1.0, 2.0, 3.0])) is None  # not the same keypoints


def test_selection_is_said_in_words():
    summary = {"score": "fg_to_fg", "confidence": 0.95, "written": "step 2", "sentence": "training improved it",
               "start": 0.5, "best": {"step": 2, "value": 0.7}, "last": {"step": 4, "value": 0.6},
               "history": [{"step": 0, "fg_to_fg": 0.5, "decision": {"replace": True, "reason": "first model"}},
                           {"step": 2, "fg_to_fg": 0.7, "decision": {"replace": True, "reason": "gain +0.2 clears"}},
                           {"step": 4, "fg_to_fg": 0.6, "decision": {"replace": False, "reason": "gain -0.1 within"}}]}
    (line, decisions) = report.selection_lines({"IV": {"summary": summary}})
    assert line.startswith("- **IV** wrote step 2 by fg_to_fg") and "training improved it" in line
    assert decisions == ("  Decisions: step 0 0.500: kept (first model); step 2 0.700: replaced the kept model "
                         "(gain +0.2 clears); step 4 0.600: kept step 2 (gain -0.1 within).")
    results = [_result(ROLES[r], [1.0, 2.0, 3.0, 4.0]) for r in ("start", "IV written", "IV last")]
    lines = report.validation_lines({"IV": {"summary": summary}}, results, ROLES)
    row = next(x for x in lines if x.startswith("| IV |"))
    assert row.count("|") == 10 and "| step 2 |" in row


def test_configs_and_summary_files(tmp_path):
    conf = tiny_conf({"out": str(tmp_path)})
    configs = report.write_configs(tmp_path, conf, {"identical-view training": ("identical", {"loss": {"name": "identical"}}),
                                                    "CCL training": ("ccl", {"loss": {"name": "cycle"}})})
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
