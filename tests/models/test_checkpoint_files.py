"""Broken checkpoint files: each a CheckpointError (a ValueError) naming the file and the problem."""

from __future__ import annotations

import os
import pickle

import pytest
import torch
from safetensors.torch import save_file

from cyclecorr.models import create_model, save_model
from cyclecorr.models.checkpoint import (
    CheckpointError,
    check_model_file,
    check_weights_file,
    load_model,
    load_network_weights,
    read_training_checkpoint,
)


class _RunsCode:
    """Unpickling this would call a function: a weights-only load must refuse it."""

    def __reduce__(self):
        return (os.getcwd, ())


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    net = create_model("timm:mobilenetv3_small_050", dim=8, pretrained=False, head={"hidden_dim": 8})
    good = save_model(net, d / "good.safetensors")
    torch.save({"state_dict": {f"model.{k}": v for k, v in net.state_dict().items()}}, d / "good.ckpt")
    blob = good.read_bytes()
    (d / "truncated.safetensors").write_bytes(blob[: len(blob) // 2])
    (d / "empty.safetensors").write_bytes(b"")
    (d / "random.safetensors").write_bytes(os.urandom(2048))
    save_file({"w": torch.zeros(2)}, str(d / "foreign.safetensors"))  # no cyclecorr metadata
    ckpt = (d / "good.ckpt").read_bytes()
    (d / "truncated.ckpt").write_bytes(ckpt[: len(ckpt) // 2])
    (d / "empty.ckpt").write_bytes(b"")
    (d / "random.ckpt").write_bytes(os.urandom(2048))
    torch.save({"state_dict": {"model.w": torch.zeros(1)}, "x": _RunsCode()}, d / "code.ckpt")
    with open(d / "pickle.ckpt", "wb") as f:
        pickle.dump({"state_dict": _RunsCode()}, f)
    torch.save({"epoch": 1}, d / "nostate.ckpt")
    torch.save({"state_dict": {"other.w": torch.zeros(1)}}, d / "nomodel.ckpt")
    return d


def test_good_files_pass(files):
    assert check_weights_file(files / "good.safetensors") == "model"
    assert check_weights_file(files / "good.ckpt") == "training"
    assert check_model_file(files / "good.safetensors")["format"] == "cyclecorr-descriptor"
    state = load_network_weights(files / "good.ckpt")
    assert state.keys() == load_network_weights(files / "good.safetensors").keys()


@pytest.mark.parametrize(
    "name, problem",
    [
        ("truncated.safetensors", "not a safetensors file, or truncated"),
        ("empty.safetensors", "is empty"),
        ("random.safetensors", "not a safetensors file, or truncated"),
        ("foreign.safetensors", "without cyclecorr metadata"),
        ("truncated.ckpt", "truncated or not a torch checkpoint"),
        ("empty.ckpt", "is empty"),
        ("random.ckpt", "weights-only load refuses it"),
        ("code.ckpt", "holds Python objects or code (posix.getcwd)"),
        ("pickle.ckpt", "weights-only load refuses it"),
        ("nostate.ckpt", "has no 'state_dict'"),
        ("nomodel.ckpt", "no model.* weights"),
    ],
)
def test_broken_files_name_the_file_and_the_problem(files, name, problem):
    with pytest.raises(CheckpointError) as info:
        check_weights_file(files / name)
    assert str(info.value).startswith(str(files / name)) and problem in str(info.value)
    assert isinstance(info.value, ValueError)


def test_model_loader_refuses_training_checkpoints_and_broken_files(files):
    with pytest.raises(CheckpointError, match="training checkpoint.*model.safetensors"):
        load_model(files / "good.ckpt")
    for name in ("truncated.safetensors", "empty.safetensors", "random.safetensors"):
        with pytest.raises(CheckpointError, match=name):
            load_model(files / name)
    with pytest.raises(CheckpointError, match="weights-only"):
        read_training_checkpoint(files / "pickle.ckpt")
    with pytest.raises(FileNotFoundError):
        read_training_checkpoint(files / "missing.ckpt")
