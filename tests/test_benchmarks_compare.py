"""benchmarks/compare.py: the README section logic, and the smallest configuration end to end."""

from __future__ import annotations

import importlib.util
import json
import resource
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "compare.py"


def load_compare():
    spec = importlib.util.spec_from_file_location("benchmarks_compare", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_readme_section_replaced_between_markers_only(tmp_path):
    compare = load_compare()
    readme = tmp_path / "README.md"
    compare.update_readme(readme, "sim", "### Sim\nfirst")  # creates the file with both marker pairs
    text = readme.read_text()
    assert compare.SPEED_BEGIN in text and compare.SPEED_END in text and compare.BEGIN in text
    # another script fills the speed section; our edits must leave it and everything else alone
    text = text.replace(compare.SPEED_END, "speed table\n" + compare.SPEED_END) + "\nfooter\n"
    readme.write_text(text)
    compare.update_readme(readme, "static", "### Static\nS")
    compare.update_readme(readme, "sim", "### Sim\nsecond")
    out = readme.read_text()
    assert out.count("### Sim") == 1 and "second" in out and "first" not in out
    assert "### Static" in out and "speed table" in out and out.rstrip().endswith("footer")
    inside = out.split(compare.BEGIN, 1)[1].split(compare.END, 1)[0]
    assert "### Sim" in inside and "### Static" in inside and "speed table" not in inside


def test_failure_modes_classifies_each_wrong_match(tmp_path):
    """One keypoint per category: correct, at its old position, on the same / another object's box,
    on the background."""
    import numpy as np

    from cyclecorr.eval.datasets.base import PairRecord

    compare = load_compare()
    coco = {"annotations": [{"image_id": 2, "category_id": 1, "bbox": [100, 100, 30, 30]},
                            {"image_id": 2, "category_id": 3, "bbox": [10, 150, 20, 20]}]}
    ann = tmp_path / "annotations.json"
    ann.write_text(json.dumps(coco))
    source = np.array([[20.0, 20.0]] * 5)
    target = np.array([[110.0, 110.0]] * 5)  # the object moved ~127 px
    predicted = np.array([[112.0, 111.0], [21.0, 19.0], [128.0, 128.0], [15.0, 160.0], [60.0, 60.0]])

    class Dataset:
        pairs = [PairRecord("1", "2", source, target, object_id="1")]

    class Result:
        method = "m"
        pairs = [{"pair_index": 0}]
        predictions = [predicted]
        errors = [np.linalg.norm(predicted - target, axis=1)]

    table = compare.failure_modes([Result()], Dataset(), ann)
    assert table.splitlines()[-1] == "| m | 0.200 | 0.200 | 0.200 | 0.200 | 0.200 |"


def test_run_key_is_independent_of_the_section_folder(tmp_path):
    """A run copied into another results section with equal settings is reused; different initial
    weights (another run's key) or settings give another key."""
    compare = load_compare()
    one, two = tmp_path / "one", tmp_path / "two"

    def conf(section, init=None, lr=3e-4):
        return {"data": {"root": str(section / "data" / "train")}, "optim": {"lr": lr},
                "out": str(section / "runs" / "ccl"), "init": init}

    assert compare.run_key(conf(one), one) == compare.run_key(conf(two), two)
    assert compare.run_key(conf(one), one) != compare.run_key(conf(one, lr=1e-4), one)
    for section, key in ((one, "aaa"), (two, "bbb")):
        (section / "runs" / "iv").mkdir(parents=True)
        (section / "runs" / "iv" / "done.json").write_text(json.dumps({"key": key}))
    init_one, init_two = (str(s / "runs" / "iv" / "model.safetensors") for s in (one, two))
    assert compare.run_key(conf(one, init_one), one) != compare.run_key(conf(two, init_two), two)
    (two / "runs" / "iv" / "done.json").write_text(json.dumps({"key": "aaa"}))
    assert compare.run_key(conf(one, init_one), one) == compare.run_key(conf(two, init_two), two)
    # cycle+identical changed meaning in the code (lambda on the paper's sums): its runs get new keys,
    # the other losses keep theirs.

    def with_loss(name):
        return {**conf(one), "loss": {"name": name}}

    import hashlib

    plain = {k: v for k, v in with_loss("cycle").items() if k != "out"}
    text = json.dumps(plain, sort_keys=True, default=str).replace(str(one), "<section>")
    assert compare.run_key(with_loss("cycle"), one) == hashlib.sha1(text.encode()).hexdigest()[:12]
    combined = {k: v for k, v in with_loss("cycle+identical").items() if k != "out"}
    text = json.dumps(combined, sort_keys=True, default=str).replace(str(one), "<section>")
    assert compare.run_key(with_loss("cycle+identical"), one) != hashlib.sha1(text.encode()).hexdigest()[:12]


def test_smoke_end_to_end(tmp_path):
    pytest.importorskip("pybullet")
    compare = load_compare()
    before = resource.getrusage(resource.RUSAGE_SELF)
    readme = tmp_path / "README.md"
    assert compare.main(["smoke", "--results", str(tmp_path / "results"), "--readme", str(readme)]) == 0
    after = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    summary = json.loads((tmp_path / "results" / "smoke" / "summary.json").read_text())
    assert set(summary["methods"]) == {"ImageNet features (untrained)", "identical view", "CCL"}
    for name, m in summary["methods"].items():
        pcks = [m[f"pck@{k}"]["mean"] for k in (3, 5, 10, 25, 50)]
        assert all(0.0 <= p <= 1.0 for p in pcks), name
        assert pcks == sorted(pcks), f"{name}: PCK must grow with the threshold, got {pcks}"
        assert 0.0 <= m["auc"]["mean"] <= 1.0 and m["norm_error"]["mean"] >= 0.0
    # CCL starts from the IV weights (fresh optimizer), as the paper's two phases
    assert summary["runs"]["CCL"]["init"] == summary["runs"]["identical view"]["model"]
    text = readme.read_text()
    assert "<!-- compare:section smoke -->" in text and "benchmarks/compare.py smoke" in text
    assert "| ImageNet features (untrained) |" in text
    assert cpu < 60, f"the smoke configuration took {cpu:.0f} s of CPU"


def test_smoke_with_global_sets_adds_the_untrained_pca_row(tmp_path):
    """--set applies to every training; head_init=pca adds the untrained PCA-head row;
    --train-scenes splits the unordered frames over several scenes."""
    pytest.importorskip("pybullet")
    compare = load_compare()
    args = ["smoke", "--results", str(tmp_path / "results"), "--no-readme",
            "--set", "model.head_init=pca", "--set", "model.freeze_batchnorm=true", "--train-scenes", "2"]
    assert compare.main(args) == 0
    summary = json.loads((tmp_path / "results" / "smoke" / "summary.json").read_text())
    assert "ImageNet features, PCA head to 64-D (untrained)" in summary["methods"]
    train = Path(summary["sets"]["train"]["out"])
    assert {p.name.split("-")[0] for p in train.glob("*.png")} == {"scene0", "scene1"}
    for run in ("identical view", "CCL"):
        config = (Path(summary["runs"][run]["model"]).parent / "config.yaml").read_text()
        assert "head_init: pca" in config and "freeze_batchnorm: true" in config


def test_configs_are_override_lists_merged_strictly_by_build_config():
    """compare.py merges nothing itself: each training is a list of override mappings that
    ``build_config`` merges in turn, so one mapping may add keys the others lack (all known to the
    defaults), later ones win, and an unknown key is an error naming it."""
    from cyclecorr.conf import ConfigKeyError
    from cyclecorr.train.config import build_config

    compare = load_compare()
    a = compare.parser().parse_args(["smoke", "--set", "data.size=[64, 96]", "--set", "optim.lr=1e-4"])
    overrides = [*compare.base_overrides(a, 3), compare.unordered(Path("frames"), "cycle", "iv.safetensors")]
    assert overrides[1:3] == [{"data": {"size": [64, 96]}}, {"optim": {"lr": 1e-4}}]  # --set, read like train --set
    conf = build_config("cpu", overrides)
    assert conf["data"]["size"] == [64, 96] and conf["data"]["root"] == "frames" and conf["data"]["num_workers"] == 0
    assert conf["optim"]["lr"] == 1e-4 and conf["trainer"]["max_steps"] == 3 and conf["init"] == "iv.safetensors"
    label, steps, over = compare.parse_variant("tau 0.1:loss.temperature=0.1,steps=5,loss.name=cycle+identical")
    assert (label, steps) == ("tau 0.1", 5)
    assert build_config("cpu", overrides + over)["loss"] == {**conf["loss"], "temperature": 0.1, "name": "cycle+identical"}
    bad = compare.parser().parse_args(["smoke", "--set", "model.head_int=pca"])
    with pytest.raises(ConfigKeyError, match="unknown configuration key 'model.head_int'.*did you mean 'model.head_init'"):
        build_config("cpu", compare.base_overrides(bad, 3))
    with pytest.raises(ConfigKeyError, match="unknown configuration key 'loss.tau'"):
        build_config("cpu", overrides + compare.parse_variant("x:loss.tau=0.1")[2])
    with pytest.raises(ValueError, match="--variant 'loss.temperature' must look like key.sub=value"):
        compare.parse_variant("x:loss.temperature")


def test_run_key_of_renamed_keys_is_the_key_under_their_former_names(tmp_path):
    """data.rgbd.gap_range / num_points and data.collage.num_points were data.rgbd.gaps / points
    and data.collage.points: a run finished before the rename keeps its key (and is reused)."""
    import hashlib

    compare = load_compare()
    new = {"data": {"root": "x", "rgbd": {"gap_range": [1, 10], "num_points": 500},
                    "collage": {"num_points": 500, "backgrounds": None}}, "out": "o"}
    former = {"data": {"root": "x", "rgbd": {"gaps": [1, 10], "points": 500},
                       "collage": {"points": 500, "backgrounds": None}}}
    text = json.dumps(former, sort_keys=True, default=str)
    assert compare.run_key(new, tmp_path) == hashlib.sha1(text.encode()).hexdigest()[:12]
    assert new["data"]["rgbd"] == {"gap_range": [1, 10], "num_points": 500}  # the configuration is not changed
