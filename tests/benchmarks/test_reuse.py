"""benchmarks/reuse.py: finished work is reused only for the settings that made it."""

import importlib.util
import json
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))
spec = importlib.util.spec_from_file_location("reuse", BENCH / "reuse.py")
reuse = importlib.util.module_from_spec(spec)
spec.loader.exec_module(reuse)


def test_config_key_depends_on_values_not_on_key_order():
    assert reuse.config_key({"a": 1, "b": [1, 2]}) == reuse.config_key({"b": [1, 2], "a": 1})
    assert reuse.config_key({"a": 1}) != reuse.config_key({"a": 2})
    assert reuse.config_key({"p": Path("/x")}) == reuse.config_key({"p": "/x"})


def test_a_record_is_reused_only_for_its_key(tmp_path):
    done = tmp_path / "done.json"
    assert reuse.matching_record(done, "k1") is None  # missing
    done.write_text(json.dumps({"steps": 3}))  # written before keys existed
    assert reuse.matching_record(done, "k1") is None
    done.write_text(json.dumps({"key": "k1", "steps": 3}))
    assert reuse.matching_record(done, "k1") == {"key": "k1", "steps": 3}
    assert reuse.matching_record(done, "k2") is None
    done.write_text("{not json")
    assert reuse.matching_record(done, "k1") is None


def test_claim_sets_aside_a_folder_of_other_settings_and_keeps_one_of_the_same(tmp_path):
    run = tmp_path / "run"
    reuse.claim(run, "k1")
    (run / "last.ckpt").write_text("state of k1")
    reuse.claim(run, "k1")  # same settings: continue in place
    assert (run / "last.ckpt").read_text() == "state of k1" and not (tmp_path / "run.old-1").exists()
    reuse.claim(run, "k2")  # other settings: the old work is renamed, never deleted
    assert (tmp_path / "run.old-1" / "last.ckpt").read_text() == "state of k1"
    assert not (run / "last.ckpt").exists() and json.loads((run / "key.json").read_text()) == {"key": "k2"}
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "done.json").write_text("{}")  # a folder from before keys: set aside too
    reuse.claim(legacy, "k1")
    assert (tmp_path / "legacy.old-1" / "done.json").exists() and not (legacy / "done.json").exists()
    reuse.claim(run, "k3")
    assert (tmp_path / "run.old-2").is_dir()


def test_settings_changes_names_each_differing_leaf():
    old = {"data": {"num_workers": 0, "size": [240, 320]}, "optim": {"lr": 3e-4}}
    new = {"data": {"num_workers": 1, "size": [240, 320]}, "optim": {"lr": 3e-4}, "extra": {"w": 1}}
    assert reuse.settings_changes(old, new) == "data.num_workers: 0 -> 1, extra.w: (absent) -> 1"
    assert reuse.settings_changes(old, old) == ""
    many = reuse.settings_changes({f"k{i}": i for i in range(5)}, {}, limit=2)
    assert many == "k0: 0 -> (absent), k1: 1 -> (absent) and 3 more"


def test_claim_says_what_changed_when_it_sets_a_folder_aside(tmp_path, caplog):
    run = tmp_path / "run"
    reuse.claim(run, "k1")
    (run / "weights").write_text("k1")
    with caplog.at_level("WARNING"):
        reuse.claim(run, "k2", changes="data.num_workers: 0 -> 1")
    assert "made with other settings (data.num_workers: 0 -> 1)" in caplog.text and "run.old-1" in caplog.text


def test_only_the_combined_loss_gets_a_semantics_marker():
    assert reuse.with_loss_semantics({"a": 1}, "cycle") == {"a": 1}
    assert "loss_semantics" in reuse.with_loss_semantics({"a": 1}, "cycle+identical")


def test_fixed_camera_path_trains_a_set_again_when_its_settings_change(tmp_path, monkeypatch):
    import argparse

    spec = importlib.util.spec_from_file_location("fixed_camera_path", BENCH / "fixed_camera_path.py")
    fcp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fcp)
    calls = []

    def fake_cli(*args):
        calls.append(args[0])
        out = Path(args[2] if args[0] == "prepare" else args[list(args).index("--out") + 1])
        out.mkdir(parents=True, exist_ok=True)
        (out / ("prepare.json" if args[0] == "prepare" else "summary.json")).write_text("{}")

    monkeypatch.setattr(fcp, "cli", fake_cli)
    folder = tmp_path / "data" / "paper-0"
    folder.mkdir(parents=True)
    (folder / "done.json").write_text(json.dumps({"seed": 0, "frames": 150, "test": 40, "render": [240, 320], "val": 8}))
    a = argparse.Namespace(work=tmp_path, size=[120, 160], steps=80, every=20, runs=list(fcp.RUNS))
    fcp.train_runs(folder, a, [])
    assert calls.count("prepare") == 1 and calls.count("train") == len(fcp.RUNS)
    calls.clear()
    fcp.train_runs(folder, a, [])  # same settings: everything reused
    assert calls == []
    a.steps = 120  # other settings: the runs are set aside and trained again
    fcp.train_runs(folder, a, [])
    assert calls.count("train") == len(fcp.RUNS)
    assert (tmp_path / "runs" / "paper-0.old-1" / "iv" / "summary.json").is_file()


def test_renamed_configuration_keys_keep_the_key_of_their_former_names():
    """data.rgbd.gap_range / num_points and data.collage.num_points were data.rgbd.gaps / points and
    data.collage.points: the same settings, so work keyed before the rename is reused."""
    from cyclecorr.train.config import DEFAULT_CONF

    conf = json.loads(json.dumps(DEFAULT_CONF))
    former = json.loads(json.dumps(conf))
    former["data"]["rgbd"] = {"gaps": conf["data"]["rgbd"]["gap_range"], "points": conf["data"]["rgbd"]["num_points"]}
    former["data"]["collage"] = {("points" if k == "num_points" else k): v for k, v in conf["data"]["collage"].items()}
    assert reuse.config_key(reuse.with_former_key_names(conf)) == reuse.config_key(former)
    assert conf["data"]["rgbd"] == {"gap_range": [1, 10], "num_points": 500}  # a copy: conf is not changed
    assert reuse.with_former_key_names({"loss": {"name": "cycle"}}) == {"loss": {"name": "cycle"}}


def test_options_added_later_are_left_out_of_keys_only_at_their_neutral_value():
    """Runs keyed before ``joint_collage`` existed keep their keys; a run with it on gets another."""
    from cyclecorr.train.config import build_config, parse_override

    conf = build_config("cpu", [parse_override("loss.name=cycle")])
    assert conf["joint_collage"] == {"weight": 0.0}
    before = {k: v for k, v in conf.items() if k != "joint_collage"}  # a configuration of before
    assert reuse.config_key(reuse.keyed_conf(conf)) == reuse.config_key(reuse.keyed_conf(before))
    on = {**conf, "joint_collage": {"weight": 0.5}}
    assert reuse.config_key(reuse.keyed_conf(on)) != reuse.config_key(reuse.keyed_conf(conf))
