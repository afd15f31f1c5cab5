"""Non-finite and absurd values: NaN and infinities, seeds and sizes out of range, option values
outside their documented range, weights with NaN or infinite values, duplicate YAML keys and YAML
aliases. Each is one error line naming the key, option or file; nothing runs on such a value."""

from __future__ import annotations

import math
import time

import pytest
import torch
from test_hostile_inputs import one_error

from cyclecorr.checks import check_range, in_range
from cyclecorr.conf import load_yaml


# ----------------------------------------------------------------------- the range helper
@pytest.mark.parametrize("value, bounds, ok", [
    (0.5, (0, 1), True), (0, (0, 1), True), (1, (0, 1), True), (0, (0, None, True), False),
    (math.nan, (None, None), False), (math.inf, (0, None), False), (-math.inf, (None, 0), False),
    (True, (0, 1), False), ("1", (0, 1), False), (2, (0, 1), False), (2**32 - 1, (0, 2**32 - 1), True),
    (10**400, (0, None), True), (10**400, (0, 2**32 - 1), False),
])
def test_in_range(value, bounds, ok):
    assert in_range(value, *bounds) is ok


def test_check_range_names_the_value_and_the_range():
    assert check_range(0.5, "x", 0, 1) == 0.5
    with pytest.raises(ValueError, match=r"--hfov: nan is out of range; must be a finite number in \(0, 180\)"):
        check_range(math.nan, "--hfov", 0, 180, low_open=True, high_open=True)


# ------------------------------------------------------------------------------ configs
@pytest.mark.parametrize("argv, names", [
    (["--lr", "inf"], ["--lr", "optim.lr", "inf is not a finite number"]),
    (["--lr", "nan"], ["--lr", "optim.lr", "nan is not a finite number"]),
    (["--set", "loss.temperature=.inf"], ["loss.temperature", "inf is not a finite number"]),
    (["--set", "loss.temperature=.nan"], ["loss.temperature", "nan is not a finite number"]),
    (["--set", "loss.quantile=.nan"], ["loss.quantile", "nan is not a finite number", "(0, 1]"]),
    (["--set", "augment.affine.degrees=-.inf"], ["augment.affine.degrees", "-inf is not a finite number"]),
    (["--foreground-fraction", "nan"], ["--foreground-fraction", "sampling.foreground_fraction"]),
    (["--set", "trainer.seed=-1"], ["trainer.seed", "-1 is out of range", "[0, 4294967295]"]),
    (["--set", "trainer.seed=4294967296"], ["trainer.seed", "4294967296 is out of range"]),
    (["--set", "trainer.seed=1" + "0" * 400], ["trainer.seed", "is out of range"]),
    (["--size", "8", "8"], ["--size", "data.size", "at least 32 pixels", "descriptor cells of 8 pixels"]),
    (["--size", "24", "640"], ["--size", "data.size", "at least 32 pixels"]),
])
def test_non_finite_and_absurd_config_values(cli, argv, names):
    code, _, err = cli("train", *argv, "--print-config")
    assert code == 1
    one_error(err, "train", *names)


def test_the_smallest_training_size_is_accepted(cli):
    code, out, _ = cli("train", "--size", "32", "32", "--set", "trainer.seed=4294967295", "--print-config")
    assert code == 0 and "- 32" in out


@pytest.mark.parametrize("body, names", [
    ("loss: {temperature: .inf}\n", ["loss.temperature", "inf is not a finite number"]),
    ("loss: {quantile: .nan}\n", ["loss.quantile", "nan is not a finite number"]),
    ("optim:\n  lr: 1.0e-4\n  lr: 3.0e-4\n", ["line 3, column 3", "duplicate key 'lr'"]),
    ("optim: {lr: 1.0e-4}\noptim: {weight_decay: 0}\n", ["line 2, column 1", "duplicate key 'optim'"]),
    ("trainer: {batch_size: 4, batch_size: 8}\n", ["duplicate key 'batch_size'"]),
    ("base: &b {lr: 1.0e-4}\noptim: *b\n", ["line 2", "aliases (*b) are not allowed"]),
])
def test_bad_yaml_config_files(cli, tmp_path, body, names):
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    code, _, err = cli("train", "--config", path, "--print-config")
    assert code == 1
    one_error(err, "train", "bad.yaml", *names)


def test_duplicate_keys_in_a_set_value(cli):
    code, _, err = cli("train", "--set", "optim={lr: 1, lr: 2}", "--print-config")
    assert code == 1
    one_error(err, "train", "--set optim=", "duplicate key 'lr'")


def test_an_alias_bomb_is_refused_at_once():
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 12)]
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"bomb\.yaml, line 2, .*aliases \(\*a0\) are not allowed"):
        load_yaml("\n".join(lines) + "\n", "bomb.yaml")
    assert time.perf_counter() - start < 5


def test_yaml_without_aliases_or_duplicates_still_reads():
    assert load_yaml("a: {b: 1, c: [1, 2]}\nd: 3e-4\n", "x") == {"a": {"b": 1, "c": [1, 2]}, "d": 3e-4}


# ------------------------------------------------------------------------------ options
@pytest.mark.parametrize("command, argv, option", [
    ("prepare", ["--resize", "-5"], "--resize"),
    ("prepare", ["--resize", "0"], "--resize"),
    ("prepare", ["--blur-threshold", "nan"], "--blur-threshold"),
    ("prepare", ["--blur-threshold", "-1"], "--blur-threshold"),
    ("prepare", ["--duplicate-threshold", "2"], "--duplicate-threshold"),
    ("prepare", ["--duplicate-threshold", "inf"], "--duplicate-threshold"),
    ("prepare", ["--stride", "0"], "--stride"),
    ("sim", ["--hfov", "0"], "--hfov"),
    ("sim", ["--hfov", "nan"], "--hfov"),
    ("sim", ["--hfov", "500"], "--hfov"),
    ("sim", ["--jitter", "nan"], "--jitter"),
    ("sim", ["--jitter", "-0.1"], "--jitter"),
    ("grasp", ["--depth-scale", "nan"], "--depth-scale"),
    ("grasp", ["--depth-scale", "0"], "--depth-scale"),
])
def test_option_values_outside_their_range(hostile, cli, tmp_path, command, argv, option):
    positional = {"prepare": [hostile["images"], tmp_path / "out"], "sim": ["unordered", "--out", tmp_path / "out"],
                  "grasp": ["--model", hostile["model"], "--reference", tmp_path / "ref.json", "--image",
                            hostile["images"] / "good0.png", "--out", tmp_path / "out"]}[command]
    code, _, err = cli(command, *positional, *argv)
    assert code == 2
    one_error(err, command, option, "out of range; must be a finite number")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------ weights
@pytest.fixture(scope="module", params=["nan", "inf"])
def broken_weights(request, hostile, tmp_path_factory):
    """A cyclecorr model and a training checkpoint whose head holds one NaN (or infinite) weight."""
    from cyclecorr.models import load_model, save_model

    net = load_model(hostile["model"])
    name = next(k for k, v in net.state_dict().items() if k.startswith("head") and v.is_floating_point())
    with torch.no_grad():
        net.state_dict()[name].view(-1)[0] = float(request.param)
    folder = tmp_path_factory.mktemp(f"broken_{request.param}")
    model = save_model(net, folder / f"{request.param}.safetensors")
    ckpt = folder / f"{request.param}.ckpt"
    torch.save({"state_dict": {f"model.{k}": v for k, v in net.state_dict().items()}, "global_step": 2,
                "hyper_parameters": {"conf": {"model": dict(net.config)}}}, ckpt)
    return {"model": model, "ckpt": ckpt, "tensor": name}


@pytest.mark.parametrize("which", ["model", "ckpt"])
def test_train_init_refuses_non_finite_weights_before_the_data_scan(broken_weights, cli, tmp_path, which):
    path = broken_weights[which]
    code, _, err = cli("train", "--data", tmp_path / "no-such-folder", "--out", tmp_path / "run", "--init", path)
    assert code == 1
    one_error(err, "train", path.name, "NaN or infinite", broken_weights["tensor"])


def test_train_resume_refuses_non_finite_weights(broken_weights, cli, tmp_path):
    path = broken_weights["ckpt"]
    code, _, err = cli("train", "--data", tmp_path / "no-such-folder", "--out", tmp_path / "run", "--resume", path,
                       "--backbone", "timm:mobilenetv3_small_050", "--set", "model.dim=8")
    assert code == 1
    one_error(err, "train", path.name, "NaN or infinite")


@pytest.mark.parametrize("which", ["model", "ckpt"])
def test_evaluate_refuses_non_finite_weights(broken_weights, hostile, cli, tmp_path, which):
    path = broken_weights[which]
    code, _, err = cli("evaluate", "--data", hostile["coco"], "--format", "coco", "--method", path,
                       "--out", tmp_path / "ev", "--no-progress", "--quiet")
    assert code == 1
    one_error(err, "evaluate", "no method can be evaluated", path.name, "NaN or infinite")


@pytest.mark.parametrize("which", ["model", "ckpt"])
def test_descriptor_model_load_refuses_non_finite_weights(broken_weights, which):
    from cyclecorr.api import DescriptorModel

    path = broken_weights[which]
    with pytest.raises(ValueError, match=rf"{path.name}: weights with NaN or infinite values \((model\.)?{broken_weights['tensor']}"):
        DescriptorModel.load(path)


def test_backbone_weights_files_must_be_finite(tmp_path):
    from safetensors.torch import save_file

    from cyclecorr.models.weights import read_weights_file

    path = tmp_path / "backbone.safetensors"
    save_file({"conv.weight": torch.tensor([1.0, math.nan]), "bn.num_batches_tracked": torch.tensor(3)}, str(path))
    with pytest.raises(ValueError, match=r"backbone\.safetensors: weights with NaN or infinite values \(conv\.weight\)"):
        read_weights_file(path)
