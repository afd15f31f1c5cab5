"""benchmarks/paper_regime.py: its rows, its paired intervals and what it would train again."""

import argparse
import importlib.util
from pathlib import Path

import numpy as np
import pytest

spec = importlib.util.spec_from_file_location(
    "paper_regime", Path(__file__).resolve().parents[2] / "benchmarks" / "paper_regime.py"
)
paper = importlib.util.module_from_spec(spec)
spec.loader.exec_module(paper)


def args(**kw) -> argparse.Namespace:
    base = {"steps": 300, "seeds": [0, 1], "plain": False, "supervised": False, "extra": None, "max_pairs": 100}
    return argparse.Namespace(**{**base, **kw})


def result(errors) -> dict:
    errors = np.asarray(errors, dtype=float)
    per = {k: float(v.mean()) for k, v in paper.per_keypoint({"errors": errors, "diagonals": [400.0] * len(errors)}).items()}
    return {"metrics": per, "errors": errors.tolist(), "diagonals": [400.0] * len(errors)}


def test_rows_start_from_iv_and_extra_rows_parse():
    specs = paper.run_specs(args(extra=["CCL + anchor=cycle:anchor.weight=0.5,teacher.ema=0.99"]), seed=0)
    assert specs["iv"][2] is None and specs["iv"][3] == 300
    assert [specs[k][2] for k in ("iv2", "ccl", "cclv")] == ["iv", "iv", "iv"]  # the control starts like CCL
    assert specs["start"][3] == 0
    extra = specs["x-ccl-anchor"]
    assert extra[1] == "cycle" and extra[2] == "iv" and extra[4] == ["anchor.weight=0.5", "teacher.ema=0.99"]
    assert "plain-iv" in paper.run_specs(args(plain=True), seed=0) and "plain-iv" not in paper.run_specs(args(plain=True), seed=1)


def test_report_lists_rows_with_their_seed_counts_and_compares_ccl_with_the_control():
    rng = np.random.default_rng(1)
    e = rng.uniform(0, 60, 200)
    results = {0: {"iv2": result(e), "ccl": result(e * 0.7), "iv": result(e)}, 1: {"iv2": result(e), "ccl": result(e * 0.8)}}
    labels = {k: v[0] for k, v in paper.RUNS.items()}
    text = paper.report(results, labels, args())
    assert "| CCL from IV (S + S) | 2 |" in text and "| IV (S) | 1 |" in text
    assert "| CCL from IV (S + S) − IV continued (S + S) | all |" in text  # two seeds: an interval over seeds
    assert "PCA start" not in text.split("Paired")[0]  # rows without results are left out


def test_supervised_rows_start_from_iv_on_the_first_seed_only():
    specs = paper.run_specs(args(supervised=True), seed=0)
    assert specs["gt"][1:4] == ("distributional", "iv", 300) and specs["gt"][4] == ["data.kind=correspondences"]
    assert specs["collage"][4] == ["data.kind=collage"]
    assert "gt" not in paper.run_specs(args(supervised=True), seed=1)
    assert "gt" not in paper.run_specs(args(), seed=0)


def test_report_compares_labels_with_the_control_and_with_ccl():
    rng = np.random.default_rng(2)
    e = rng.uniform(0, 60, 200)
    results = {0: {"iv2": result(e), "ccl": result(e * 0.8), "gt": result(e * 0.5)}}
    labels = {**{k: v[0] for k, v in paper.RUNS.items()}, **{k: v[0] for k, v in paper.SUPERVISED.items()}}
    text = paper.report(results, labels, args())
    assert "| GT-supervised from IV (S + S) − IV continued (S + S) | 0 |" in text
    assert "| GT-supervised from IV (S + S) − CCL from IV (S + S) | 0 |" in text


def test_processes_merge_their_rows_into_the_file_row_by_row():
    saved = {0: {"iv": "file", "gt": "other process"}, 1: {"iv": "file"}}
    mine = {0: {"iv": "mine", "x-opt": "mine"}, 1: {"iv": "stale copy"}}
    merged = paper.merge_rows(saved, mine, seeds=[0])
    assert merged[0] == {"iv": "mine", "gt": "other process", "x-opt": "mine"}  # nothing of the other process is lost
    assert merged[1] == {"iv": "file"}  # seeds this process does not work on stay as the file has them


def test_quick_run_keeps_curves_and_reuses_only_runs_of_the_same_settings(tmp_path):
    """--quick end to end: kept models at --keep-steps evaluated into curves, checkpoints kept; run
    again, nothing is trained; with a longer IV, IV continues from its last checkpoint and every run
    started from it is trained again (its start changed), its old folder set aside."""
    import json

    out = tmp_path / "q"
    base = ["--quick", "--name", str(out), "--seeds", "0", "--no-readme", "--steps", "1", "--keep-steps", "1"]
    assert paper.main(base) == 0
    runs = out / "seed0" / "runs"
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["results"]["0"]
    assert {"imagenet", "start", "iv", "iv2", "ccl", "cclv"} <= set(rows)
    assert set(rows["iv"]["curve"]) == {"1"} and set(rows["iv"]["curve"]["1"]) == set(paper.CURVE_COLUMNS)
    assert (runs / "iv" / "kept" / "step=1.safetensors").is_file()
    assert (runs / "iv" / "checkpoints" / "last.ckpt").is_file()  # kept: a longer --steps continues
    assert json.loads((runs / "iv" / "done.json").read_text())["key"] == json.loads((runs / "iv" / "key.json").read_text())["key"]
    assert "Test curves" in (out / "table.md").read_text()
    stamps = {n: (runs / n / "done.json").stat().st_mtime_ns for n in ("iv", "iv2", "ccl", "cclv")}

    assert paper.main(base) == 0  # same settings: every row reused
    assert {n: (runs / n / "done.json").stat().st_mtime_ns for n in stamps} == stamps
    assert not list(runs.glob("*.old-*"))

    longer = base[:-4] + ["--steps", "2", "--keep-steps", "1", "2"]
    assert paper.main(longer) == 0
    assert not (runs / "iv.old-1").exists()  # same settings, longer: continued in place
    assert json.loads((runs / "iv" / "done.json").read_text())["steps"] == 2
    assert (runs / "iv" / "kept" / "step=2.safetensors").is_file()
    for n in ("iv2", "ccl", "cclv"):  # they started from the 1-step IV: other settings now
        assert (runs / f"{n}.old-1" / "done.json").is_file()
        assert json.loads((runs / n / "done.json").read_text())["steps"] == 2
    rows = json.loads((out / "summary.json").read_text())["results"]["0"]
    assert set(rows["ccl"]["curve"]) == {"1", "2"}
    assert rows["iv"]["key"] != summary["results"]["0"]["iv"]["key"]


def test_extra_rows_start_from_the_run_they_name_and_continued_steps_set_every_continuation():
    a = args(supervised=True, continued_steps=900,
             extra=["Collage then CCL=cycle+identical@collage", "Then more=distributional:data.kind=collage@x-collage-then-ccl"])
    specs = paper.run_specs(a, seed=0)
    assert specs["x-collage-then-ccl"][1:5] == ("cycle+identical", "collage", 900, [])
    assert specs["x-then-more"][1:5] == ("distributional", "x-collage-then-ccl", 900, ["data.kind=collage"])
    assert specs["iv"][3] == 300 and specs["start"][3] == 0  # only runs started from another are longer
    assert all(specs[k][3] == 900 for k in ("iv2", "ccl", "cclv", "gt", "collage"))
    assert specs["iv2"][0] == "IV continued (S + 900)"
    assert paper.run_specs(args(), seed=0)["iv2"][0] == "IV continued (S + S)"
    with pytest.raises(SystemExit, match="no run 'nowhere'"):
        paper.run_specs(args(extra=["Lost=cycle@nowhere"]), seed=0)
    with pytest.raises(SystemExit, match="expected LABEL=LOSS"):
        paper.parse_extra("no loss given")
    assert paper.parse_extra("A=cycle:anchor.weight=0.5") == ("A", "cycle", ["anchor.weight=0.5"], "iv")


def test_report_adds_the_comparisons_asked_for():
    rng = np.random.default_rng(1)
    base = rng.uniform(0, 60, 200)
    rows = {"x-a": result(base * 0.5), "x-b": result(base)}
    labels = {"x-a": "A", "x-b": "B"}
    plain = paper.report({0: rows}, labels, args(seeds=[0]))
    assert "| A − B |" not in plain
    asked = paper.report({0: rows}, labels, args(seeds=[0], compare=["x-a:x-b", "x-a:missing"]))
    line = next(x for x in asked.splitlines() if x.startswith("| A − B | 0 |"))
    assert "(better)" in line.split("|")[3]
