"""Every command over the hostile corpus (conftest.py): a bad thing ends in one clear line naming
it and a non-zero exit, or it is skipped, named and counted; never a traceback."""

from __future__ import annotations

import json
import os

import pytest


def one_error(err: str, command: str, *names: str) -> None:
    """``err`` is one ``cyclecorr COMMAND: error:`` line naming each of ``names``."""
    lines = [line for line in err.splitlines() if line.startswith(f"cyclecorr {command}: error:")]
    assert len(lines) == 1, err
    for name in names:
        assert name in lines[0], (name, lines[0])


# --------------------------------------------------------------------------------- configs
@pytest.mark.parametrize(
    "name, problem",
    [
        ("malformed.yaml", "line 3, column 1: malformed YAML"),
        ("tabs.yaml", "line 2, column 1: malformed YAML"),
        ("binary.yaml", "cannot read the config file"),
        ("type.yaml", "trainer.batch_size: expected int, got 'four'"),
        ("list_for_mapping.yaml", "config loss: expected mapping, got ['cycle']"),
        ("mapping_for_list.yaml", "data.size: expected list, got a mapping"),
        ("unknown.yaml", "did you mean 'trainer.batch_size'"),
        ("top_list.yaml", "must hold a mapping"),
        ("range.yaml", "loss.quantile: 2 is out of range; must be in (0, 1]"),
    ],
)
def test_bad_config_files(hostile, cli, name, problem):
    code, _, err = cli("train", "--config", hostile["configs"] / name, "--print-config")
    assert code == 1
    one_error(err, "train", name, problem)


def test_good_config_with_exponent_float(hostile, cli):
    code, out, _ = cli("train", "--config", hostile["configs"] / "good.yaml", "--print-config")
    assert code == 0 and "lr: 0.0003" in out


# ----------------------------------------------------------------------------- checkpoints
BAD_CHECKPOINTS = {
    "truncated.safetensors": "not a safetensors file, or truncated",
    "empty.safetensors": "is empty",
    "random.safetensors": "not a safetensors file, or truncated",
    "truncated.ckpt": "truncated or not a torch checkpoint",
    "empty.ckpt": "is empty",
    "random.ckpt": "weights-only load refuses it",
    "code.ckpt": "holds Python objects or code",
    "pickle.ckpt": "weights-only load refuses it",
    "no_weights.ckpt": "has no 'state_dict'",
}


@pytest.mark.parametrize("name", sorted(BAD_CHECKPOINTS))
def test_train_init_with_a_bad_checkpoint_fails_before_any_work(hostile, cli, tmp_path, monkeypatch, name):
    import cyclecorr.commands.train as train_command

    scans = []
    scan = train_command.scan_training_images
    monkeypatch.setattr(train_command, "scan_training_images", lambda conf: scans.append(conf) or scan(conf))
    code, _, err = cli("train", "--data", hostile["images"], "--init", hostile["ckpt"] / name, "--out", tmp_path / "run")
    assert code == 1
    one_error(err, "train", name, BAD_CHECKPOINTS[name])
    assert scans == []  # the images were never read
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())  # nothing written


@pytest.mark.parametrize("name", sorted(BAD_CHECKPOINTS))
def test_evaluate_with_a_bad_checkpoint(hostile, cli, tmp_path, name):
    code, out, err = cli("evaluate", "--data", hostile["coco"], "--format", "coco", "--method",
                         hostile["ckpt"] / name, "--out", tmp_path / "ev", "--no-progress", "--quiet")
    assert code == 1
    one_error(err, "evaluate", "no method can be evaluated", name, BAD_CHECKPOINTS[name])
    assert not (tmp_path / "ev" / "results.json").exists()


def test_evaluate_skips_a_bad_checkpoint_and_evaluates_the_others(hostile, cli, tmp_path):
    code, out, _ = cli("evaluate", "--data", hostile["coco"], "--format", "coco", "--method", hostile["model"],
                       "--method", hostile["ckpt"] / "truncated.safetensors", "--out", tmp_path, "--no-progress",
                       "--quiet")
    assert code == 3  # some method failed
    report = json.loads((tmp_path / "results.json").read_text())
    assert list(report["failed_methods"]) == [str(hostile["ckpt"] / "truncated.safetensors")]
    # the good model was evaluated, as it is on its own
    code, _, _ = cli("evaluate", "--data", hostile["coco"], "--format", "coco", "--method", hostile["model"],
                     "--out", tmp_path / "alone", "--no-progress", "--quiet")
    assert code == 0
    (alone,) = json.loads((tmp_path / "alone" / "results.json").read_text())["methods"]
    (good,) = report["methods"]
    assert good["method"] == alone["method"] == hostile["model"].stem
    assert good["metrics"]["num_pairs"] > 0 and good["metrics"]["num_keypoints"] > 0
    assert good["metrics"] == alone["metrics"]


@pytest.mark.parametrize("command", ["viz", "view"])
def test_model_loaders_name_the_bad_file(hostile, cli, tmp_path, command):
    image = hostile["images"] / "good0.png"
    argv = (["viz", "pca", "--model", hostile["ckpt"] / "random.safetensors", image, "--out", tmp_path]
            if command == "viz" else
            ["view", "--model", hostile["ckpt"] / "random.safetensors", image, image, "--port", "0"])
    code, _, err = cli(*argv)
    assert code == 1
    one_error(err, command, "random.safetensors", "not a safetensors file")


# --------------------------------------------------------------------------------- outputs
def _output_argv(hostile, command: str, out) -> list:
    image = hostile["images"] / "good0.png"
    return {
        "train": ["train", "--data", hostile["images"], "--out", out],
        "evaluate": ["evaluate", "--data", hostile["coco"], "--format", "coco", "--method", hostile["model"],
                     "--out", out, "--no-progress"],
        "prepare": ["prepare", hostile["images"], out],
        "viz heatmap": ["viz", "heatmap", "--model", hostile["model"], "--reference", image, "--points", "5,5",
                        "--targets", image, "--out", out],
        "viz pca": ["viz", "pca", "--model", hostile["model"], image, "--out", out],
    }[command]


COMMANDS = ["train", "evaluate", "prepare", "viz heatmap", "viz pca"]


@pytest.mark.parametrize("command", COMMANDS)
def test_output_below_a_file(hostile, cli, command):
    code, _, err = cli(*_output_argv(hostile, command, hostile["file"] / "sub" / "out.png"))
    assert code == 1
    one_error(err, command.split()[0], str(hostile["file"]), "is a file, not a folder")


@pytest.mark.parametrize("command", [c for c in COMMANDS if c != "viz heatmap"])
def test_output_folder_that_is_a_file(hostile, cli, command):
    code, _, err = cli(*_output_argv(hostile, command, hostile["file"]))
    assert code == 1
    one_error(err, command.split()[0], str(hostile["file"]), "is an existing file, not a folder")


def test_output_file_that_is_a_folder(hostile, cli, tmp_path):
    code, _, err = cli(*_output_argv(hostile, "viz heatmap", tmp_path))
    assert code == 1
    one_error(err, "viz", str(tmp_path), "is an existing folder, not a file")


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permission bits")
@pytest.mark.parametrize("command", ["train", "evaluate", "viz pca"])
def test_output_in_a_read_only_folder(hostile, cli, tmp_path, command):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        code, _, err = cli(*_output_argv(hostile, command, locked / "out"))
    finally:
        locked.chmod(0o700)
    assert code == 1
    one_error(err, command.split()[0], "cannot write", str(locked))


# ----------------------------------------------------------------------------- datasets
@pytest.mark.parametrize(
    "name, problem",
    [
        ("truncated.json", "malformed JSON"),
        ("empty.json", "malformed JSON"),
        ("list.json", "expected a JSON object"),
        ("no_images.json", "missing list 'images'"),
    ],
)
def test_malformed_coco_files(hostile, cli, tmp_path, name, problem):
    code, _, err = cli("evaluate", "--data", hostile["coco_bad"] / name, "--format", "coco", "--method",
                       hostile["model"], "--out", tmp_path, "--no-progress", "--quiet")
    assert code == 1
    one_error(err, "evaluate", name, problem)


def test_coco_with_broken_images_skips_names_and_counts_them(hostile, cli, tmp_path):
    code, out, _ = cli("evaluate", "--data", hostile["coco"], "--format", "coco", "--method", hostile["model"],
                       "--out", tmp_path, "--no-progress", "--quiet")
    assert code == 0
    assert "missing image file: 1" in out and "unreadable image file: 1" in out
    report = json.loads((tmp_path / "results.json").read_text())
    text = json.dumps(report)
    assert "truncated.png" in text and "missing.png" in text


def test_coco_whose_annotations_are_all_broken(hostile, cli, tmp_path):
    doc = json.loads(hostile["coco"].read_text())
    for ann in doc["annotations"]:
        ann["keypoints"] = "oops"
    bad = hostile["coco"].parent / "all_bad_keypoints.json"
    bad.write_text(json.dumps(doc))
    code, _, err = cli("evaluate", "--data", bad, "--format", "coco", "--method", hostile["model"],
                       "--out", tmp_path, "--no-progress", "--quiet")
    assert code == 1
    one_error(err, "evaluate", "all_bad_keypoints.json", "no usable pair", "malformed keypoints")


def test_correspondence_pairs_skip_bad_entries(hostile, cli, tmp_path):
    code, out, _ = cli("evaluate", "--data", hostile["corr"], "--format", "pairs", "--method", hostile["model"],
                       "--out", tmp_path, "--no-progress", "--quiet")
    assert code == 0
    for reason in ("malformed correspondence file: 1", "missing image file: 1", "unreadable image file: 1"):
        assert reason in out
    assert "bad.txt" in (tmp_path / "results.json").read_text()


@pytest.mark.parametrize(
    "name, problem",
    [
        ("three_fields.txt", "three_fields.txt:1: expected two image paths, got 3 fields"),
        ("missing_image.txt", "listed image not found"),
        ("empty.txt", "empty.txt: no pairs listed"),
        ("same.txt", "lists the same image twice"),
    ],
)
def test_training_pair_lists(hostile, name, problem):
    from cyclecorr.data.folder import UnorderedImageDataset

    with pytest.raises((ValueError, FileNotFoundError), match=problem.replace(".", r"\.")):
        UnorderedImageDataset(hostile["images"], size=(32, 32), pairs=hostile["pairs"] / name)


def test_training_folder_with_broken_images_skips_and_counts(hostile, caplog):
    from cyclecorr.data.folder import UnorderedImageDataset

    data = UnorderedImageDataset(hostile["images"], size=(32, 32), verify=True)
    assert len(data.paths) == 3 and len(data.skipped) == 4
    assert {os.path.basename(p) for p in data.skipped} == {"empty.png", "truncated.png", "random.jpg", "text.jpg"}


def test_prepare_skips_and_counts_unreadable_images(hostile, cli, tmp_path):
    code, out, _ = cli("prepare", hostile["images"], tmp_path / "frames")
    assert code == 0 and "unreadable 4" in out
    assert len(list((tmp_path / "frames" / "images").iterdir())) == 3


# --------------------------------------------------------------------------------- viz
@pytest.mark.parametrize(
    "point, problem",
    [("500,1", "outside the 64x48 image"), ("-3,1", "outside the 64x48 image"),
     ("nan,1", "must be finite"), ("1,inf", "must be finite"), ("1;2", "must look like X,Y")],
)
def test_viz_heatmap_points(hostile, cli, tmp_path, point, problem):
    image = hostile["images"] / "good0.png"
    code, _, err = cli("viz", "heatmap", "--model", hostile["model"], "--reference", image, f"--points={point}",
                       "--targets", image, "--out", tmp_path / "h.png")
    assert code in (1, 2) and problem in err
    assert not (tmp_path / "h.png").exists()


@pytest.mark.parametrize("name", ["empty.png", "truncated.png", "random.jpg", "text.jpg"])
def test_viz_with_a_broken_image_names_it(hostile, cli, tmp_path, name):
    code, _, err = cli("viz", "pca", "--model", hostile["model"], hostile["images"] / name, "--out", tmp_path)
    assert code == 1
    one_error(err, "viz", name, "cannot read image")
