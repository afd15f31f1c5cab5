"""benchmarks/common.py: paired intervals, README sections and the keyed training run."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))
spec = importlib.util.spec_from_file_location("common", BENCH / "common.py")
common = importlib.util.module_from_spec(spec)
spec.loader.exec_module(common)


def test_paired_is_the_normal_interval_of_the_per_keypoint_difference():
    # differences 1..5 (x - y, not y - x): mean 3, 1.96 standard errors sqrt(2.5 / 5)
    m, h = common.paired([1.0, 3.0, 5.0, 7.0, 9.0], [0.0, 1.0, 2.0, 3.0, 4.0])
    assert m == 3.0 and h == pytest.approx(1.96 * np.sqrt(2.5 / 5), rel=1e-12)  # 1.3859293
    assert common.verdict(m, h) == "+3.000 ± 1.386 (better)"
    m, h = common.paired([0.0, 1.0, 2.0, 3.0, 4.0], [1.0, 3.0, 5.0, 7.0, 9.0])
    assert common.verdict(m, h) == "-3.000 ± 1.386 (worse)"


def test_seed_interval_is_the_t_interval_over_the_seeds():
    # 1..5: mean 3, sample sd sqrt(2.5), se sqrt(2.5 / 5); t(0.975, 4 degrees of freedom) = 2.7764451 (tables)
    m, h = common.seed_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    assert m == 3.0
    assert h == pytest.approx(2.7764451051977987 * np.sqrt(2.5 / 5), rel=1e-9)  # 1.9632432
    # two seeds: t(0.975, 1) = 12.7062047
    m, h = common.seed_interval([0.1, 0.3])
    assert m == pytest.approx(0.2) and h == pytest.approx(12.706204736174707 * np.sqrt(0.02 / 2), rel=1e-9)
    assert np.isnan(common.seed_interval([0.1])[1])


def test_verdict_names_a_difference_only_when_the_interval_excludes_zero():
    assert common.verdict(0.001, 0.01).endswith("(not distinguishable)")
    assert common.verdict(0.011, 0.01).endswith("(better)")
    assert common.verdict(-0.05, 0.01).endswith("(worse)")
    assert common.verdict(0.02, float("nan")) == "+0.020"  # one seed: no interval


def test_readme_section_is_replaced_between_its_markers_only(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# T\n\nbefore\n<!-- a:begin -->\nold\n<!-- a:end -->\nafter\n")
    common.update_readme("<!-- a:begin -->", "<!-- a:end -->", "new\nlines", readme)
    assert readme.read_text() == "# T\n\nbefore\n<!-- a:begin -->\nnew\nlines\n<!-- a:end -->\nafter\n"
    common.update_readme("<!-- b:begin -->", "<!-- b:end -->", "B", readme)  # missing: appended
    text = readme.read_text()
    assert text.endswith("after\n\n<!-- b:begin -->\nB\n<!-- b:end -->\n") and "new\nlines" in text
    # an end marker only before the begin marker is not a section: appended, nothing else touched
    assert common.replace_between("<!-- c:end --> x <!-- c:begin -->", "<!-- c:begin -->", "<!-- c:end -->", "y") \
        == "<!-- c:end --> x <!-- c:begin -->\n\n<!-- c:begin -->\ny\n<!-- c:end -->\n"


def test_train_keyed_trains_once_per_key_and_sets_other_settings_aside(tmp_path, monkeypatch, caplog):
    """Training itself is replaced by a recorder: what is tested is when a run is trained, reused,
    continued or set aside."""
    import json

    import cyclecorr.train.run as run

    calls = []

    def fake_train(conf, resume=None, extra_callbacks=None, dataset=None):
        out = Path(conf["out"])
        calls.append((out.name, conf["trainer"]["max_steps"]))
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)
        (out / "checkpoints" / "last.ckpt").write_text(str(conf["trainer"]["max_steps"]))
        (out / "model.safetensors").write_text("weights")
        (out / "summary.json").write_text(json.dumps({"steps": conf["trainer"]["max_steps"]}))
        return out / "model.safetensors"

    monkeypatch.setattr(run, "train", fake_train)
    monkeypatch.setattr(run, "resolve_resume", lambda out, mode: (
        (out / "checkpoints" / "last.ckpt", int((out / "checkpoints" / "last.ckpt").read_text()))
        if (out / "checkpoints" / "last.ckpt").exists() else (None, 0)))
    conf = {"out": str(tmp_path / "r"), "trainer": {"max_steps": 5}}

    record = common.train_keyed(conf, "k1", label="R", describe=lambda d: {"extra": d.name})
    assert calls == [("r", 5)] and record["steps"] == 5 and record["label"] == "R" and record["extra"] == "r"
    assert json.loads((tmp_path / "r" / "done.json").read_text())["key"] == "k1"
    assert common.train_keyed(conf, "k1") ["steps"] == 5 and len(calls) == 1  # same key: reused
    conf10 = {**conf, "trainer": {"max_steps": 10}}
    common.train_keyed(conf10, "k1")  # same settings, longer: continued in place
    assert calls[-1] == ("r", 10) and not (tmp_path / "r.old-1").exists()
    (tmp_path / "r" / "config.yaml").write_text("trainer:\n  max_steps: 10\nloss: {name: identical}\n")
    with caplog.at_level("WARNING"):  # other settings: set aside (saying what changed), trained again
        common.train_keyed({**conf10, "loss": {"name": "cycle"}}, "k2", keep_checkpoints=False)
    assert "loss.name: identical -> cycle" in caplog.text
    assert (tmp_path / "r.old-1" / "done.json").is_file() and calls[-1] == ("r", 10) and len(calls) == 3
    assert not list((tmp_path / "r" / "checkpoints").glob("*.ckpt"))
