"""Errors of every class a user can cause end in one line naming the file or key and a non-zero
exit, never in a traceback: system errors (OSError), Lightning's configuration errors, models of
another architecture, images too large to decode, devices, output paths, run files, closed pipes."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys

import pytest
import torch
from PIL import Image
from test_hostile_inputs import one_error


# ------------------------------------------------------------------------------- OSError
@pytest.mark.parametrize("error, names", [
    (OSError("could not write the training checkpoint runs/x/checkpoints/last.ckpt"), ["last.ckpt"]),
    (OSError(errno.ENOSPC, "No space left on device", "runs/x/model.safetensors"),
     ["runs/x/model.safetensors", "No space left on device", "free some space"]),
    (PermissionError(errno.EACCES, "Permission denied", "runs/x/config.yaml"),
     ["runs/x/config.yaml", "Permission denied", "permissions"]),
])
def test_system_errors_are_one_line(hostile, cli, tmp_path, monkeypatch, error, names):
    def fail(*args, **kwargs):
        raise error

    monkeypatch.setattr("cyclecorr.train.run.train", fail)
    code, _, err = cli("train", "--data", hostile["images"], "--out", tmp_path / "run", "--recipe", "none",
                       "--set", "model.pretrained=false")
    assert code == 1
    one_error(err, "train", *names)


def test_out_of_device_memory_is_one_line(hostile, cli, tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB\nmore details")

    monkeypatch.setattr("cyclecorr.train.run.train", fail)
    code, _, err = cli("train", "--data", hostile["images"], "--out", tmp_path / "run", "--recipe", "none")
    assert code == 1
    one_error(err, "train", "out of device memory", "Tried to allocate 2.00 GiB", "--batch-size")


def test_other_runtime_errors_keep_their_traceback(hostile, tmp_path, monkeypatch):
    from cyclecorr.cli import main

    def fail(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr("cyclecorr.train.run.train", fail)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["train", "--data", str(hostile["images"]), "--out", str(tmp_path / "run"), "--recipe", "none"])


# ----------------------------------------------------------------------- Lightning settings
@pytest.mark.parametrize("argv, names", [
    (["--devices", "0"], ["--devices", "trainer.devices", "0"]),
    (["--devices", "abc"], ["--devices", "trainer.devices", "abc"]),
    (["--accelerator", "bogus"], ["--accelerator", "trainer.accelerator", "bogus"]),
    (["--strategy", "bogus"], ["--strategy", "trainer.strategy", "bogus"]),
    pytest.param(["--accelerator", "gpu"], ["--accelerator", "trainer.accelerator", "gpu"],
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")),
])
def test_lightning_settings_fail_before_the_data_scan(cli, tmp_path, argv, names):
    # the data folder does not exist: an error about it would mean the data was read first
    code, _, err = cli("train", "--data", tmp_path / "no-such-folder", "--out", tmp_path / "run", *argv)
    assert code == 1
    one_error(err, "train", *names)


# ---------------------------------------------------------------- models of another network
def _training_ckpt(path, net, model_conf):
    torch.save({"state_dict": {f"model.{k}": v for k, v in net.state_dict().items()}, "global_step": 2,
                "hyper_parameters": {"conf": {"model": model_conf}}}, path)
    return path


SMALL = ["--backbone", "timm:mobilenetv3_small_050", "--set", "model.pretrained=false",
         "--set", "model.head.hidden_dim=8"]


@pytest.mark.parametrize("sets, names", [
    (["--set", "model.dim=16"], ["model.dim is 8 there but 16 here"]),
    (["--backbone", "efficientnet_lite0"], ["model.backbone is 'timm:mobilenetv3_small_050' there"]),
    (["--set", "model.head.hidden_dim=0", "--set", "model.dim=8"], ["model.head"]),
])
@pytest.mark.parametrize("how", ["init", "resume"])
def test_a_model_of_another_network_fails_before_the_data_scan(hostile, cli, tmp_path, sets, names, how):
    from cyclecorr.models import load_model

    net = load_model(hostile["model"])
    if how == "init":
        source, option = hostile["model"], ["--init", hostile["model"]]
    else:
        source = _training_ckpt(tmp_path / "other.ckpt", net, dict(net.config))
        option = ["--resume", source]
    code, _, err = cli("train", "--data", tmp_path / "no-such-folder", "--out", tmp_path / "run", *SMALL,
                       "--set", "model.dim=8", *sets, *option)
    assert code == 1
    one_error(err, "train", source.name, *names)


def test_a_checkpoint_without_its_configuration_is_named_when_it_does_not_fit(hostile, tmp_path):
    from cyclecorr.models import load_model
    from cyclecorr.train.config import build_config, parse_override
    from cyclecorr.train.module import DescriptorTrainer
    from cyclecorr.train.run import check_model_fits, load_initial_weights

    bare = tmp_path / "bare.ckpt"
    torch.save({"state_dict": {f"model.{k}": v for k, v in load_model(hostile["model"]).state_dict().items()}}, bare)
    conf = build_config("cpu", [parse_override(o) for o in (
        "model.backbone=timm:mobilenetv3_small_050", "model.pretrained=false", "model.dim=16",
        "model.head.hidden_dim=8")])
    check_model_fits(conf, bare, "init")  # nothing to compare before loading
    with pytest.raises(ValueError, match=r"bare\.ckpt: does not fit the model of this run .*other shapes"):
        load_initial_weights(DescriptorTrainer(conf), str(bare))


def test_resuming_a_checkpoint_without_its_configuration_names_it(hostile, cli, tmp_path):
    from cyclecorr.models import load_model

    bare = tmp_path / "bare.ckpt"
    torch.save({"state_dict": {f"model.{k}": v for k, v in load_model(hostile["model"]).state_dict().items()},
                "global_step": 1}, bare)
    code, _, err = cli("train", "--data", hostile["images"], "--out", tmp_path / "run", "--recipe", "none",
                       "--resume", bare, "--size", "32", "32", "--val-fraction", "0", "--steps", "3",
                       "--set", "data.num_workers=0", *SMALL, "--set", "model.dim=16")
    assert code == 1
    one_error(err, "train", "bare.ckpt", "does not fit this run's network", "other shapes")


# ---------------------------------------------------------------------- decompression bombs
def test_a_decompression_bomb_is_skipped_by_the_training_scan(hostile, bomb, tmp_path):
    from cyclecorr.data.folder import UnorderedImageDataset

    folder = tmp_path / "images"
    folder.mkdir()
    for name in ("good0.png", "good1.png"):
        (folder / name).write_bytes((hostile["images"] / name).read_bytes())
    (folder / "bomb.png").write_bytes(bomb.read_bytes())
    data = UnorderedImageDataset(folder, size=(32, 32), verify=True)
    assert len(data.paths) == 2 and [os.path.basename(p) for p in data.skipped] == ["bomb.png"]


def test_a_decompression_bomb_given_by_name_is_one_line(hostile, bomb, cli, tmp_path):
    code, _, err = cli("viz", "pca", "--model", hostile["model"], bomb, "--out", tmp_path)
    assert code == 1
    one_error(err, "viz", "bomb.png", "cannot read image")


def test_a_decompression_bomb_raised_anywhere_is_one_line(hostile, cli, tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise Image.DecompressionBombError("Image size (999999999 pixels) exceeds limit")

    monkeypatch.setattr("cyclecorr.train.run.train", fail)
    code, _, err = cli("train", "--data", hostile["images"], "--out", tmp_path / "run", "--recipe", "none")
    assert code == 1
    one_error(err, "train", "too large to decode", "999999999")


# ------------------------------------------------------------------------------- devices
@pytest.mark.parametrize("command", ["viz", "view", "grasp", "evaluate"])
@pytest.mark.parametrize("device, problem", [
    ("bogus", "not a device"),
    pytest.param("cuda", "no cuda device", marks=pytest.mark.skipif(torch.cuda.is_available(), reason="has CUDA")),
])
def test_bad_device(hostile, cli, tmp_path, command, device, problem):
    image = hostile["images"] / "good0.png"
    reference = tmp_path / "reference.json"
    reference.write_text(json.dumps({"image": str(image), "objects": [{"name": "a", "points": [[5, 5], [20, 20]]}]}))
    argv = {"viz": ["viz", "pca", "--model", hostile["model"], image, "--out", tmp_path / "pca"],
            "view": ["view", "--model", hostile["model"], image, image, "--port", "0"],
            "grasp": ["grasp", "--model", hostile["model"], "--reference", reference, "--image", image],
            "evaluate": ["evaluate", "--data", hostile["coco"], "--format", "coco", "--method", hostile["model"],
                         "--out", tmp_path / "ev", "--no-progress", "--quiet"]}[command]
    code, _, err = cli(*argv, "--device", device)
    assert code == 1
    one_error(err, command, f"--device {device}", problem)


# ------------------------------------------------------------------------------- outputs
def _never(*args, **kwargs):
    raise AssertionError("the output is checked before the model is loaded")


@pytest.mark.parametrize("where, problem", [
    ("folder", "is an existing folder, not a file"),
    ("below_file", "a_file is an existing file, not a folder"),
    pytest.param("read_only", "cannot write",
                 marks=pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permission bits")),
])
def test_export_out_is_checked_before_the_work(hostile, cli, tmp_path, monkeypatch, where, problem):
    monkeypatch.setattr("cyclecorr.models.load_any", _never)
    locked = tmp_path / "locked"
    locked.mkdir()
    out = {"folder": tmp_path, "below_file": hostile["file"] / "model.onnx", "read_only": locked / "model.onnx"}[where]
    locked.chmod(0o500)
    try:
        code, _, err = cli("export", hostile["model"], "--format", "onnx", "--out", out)
    finally:
        locked.chmod(0o700)
    assert code == 1
    one_error(err, "export", problem)


def test_grasp_out_is_checked_before_the_work(hostile, cli, tmp_path, monkeypatch):
    monkeypatch.setattr("cyclecorr.api.DescriptorModel.load", _never)
    image = hostile["images"] / "good0.png"
    reference = tmp_path / "reference.json"
    reference.write_text(json.dumps({"image": str(image), "objects": [{"name": "a", "points": [[5, 5], [20, 20]]}]}))
    code, _, err = cli("grasp", "--model", hostile["model"], "--reference", reference, "--image", image,
                       "--out", tmp_path)
    assert code == 1
    one_error(err, "grasp", str(tmp_path), "is an existing folder, not a file")


def test_sim_out_that_is_a_file(hostile, cli):
    pytest.importorskip("pybullet")
    code, _, err = cli("sim", "unordered", "--out", hostile["file"], "--num", "1", "--no-progress")
    assert code == 1
    one_error(err, "sim", str(hostile["file"]), "is an existing file, not a folder")


# ----------------------------------------------------------------------------- run files
@pytest.mark.parametrize("body, problem", [
    ("[1, 2]", "expected a JSON object"),
    ('{"validation": "a.png"}', "'validation' must be a list"),
    ("{not json", "cannot read the run's validation split"),
])
def test_a_broken_split_file_fails_before_the_data_scan(cli, tmp_path, body, problem):
    run = tmp_path / "run"
    run.mkdir()
    (run / "split.json").write_text(body)
    code, _, err = cli("train", "--data", tmp_path / "no-such-folder", "--out", run)
    assert code == 1
    one_error(err, "train", "split.json", problem)


# ---------------------------------------------------------------------------- closed pipe
def test_list_into_a_closed_pipe_exits_quietly():
    code = "import sys; from cyclecorr.cli import main; sys.exit(main(['list']))"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the command writes (``cyclecorr list | head -0``)
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 0, err
    assert err == ""


def test_list_into_head_keeps_the_first_line():
    code = "import sys; from cyclecorr.cli import main; sys.exit(main(['list']))"
    out = subprocess.run(f"{sys.executable} -c \"{code}\" | head -1", shell=True, capture_output=True, text=True,
                         timeout=120)
    assert len(out.stdout.splitlines()) == 1 and "Traceback" not in out.stderr and out.stderr == ""
