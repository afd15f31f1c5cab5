"""``load_any``: one resolver for every model path a command takes (file, run folder, training .ckpt)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cyclecorr.api import DescriptorModel
from cyclecorr.cli import main
from cyclecorr.models import create_model, load_any, model_name, resolve_model_path, save_model


def lightning_checkpoint(net, path, conf_model=None):
    """A file shaped like the ``checkpoints/*.ckpt`` of ``cyclecorr train`` (Lightning): the trainer
    module's ``state_dict`` (``model.*``, and the loss's own entries) and ``hyper_parameters.conf``."""
    conf_model = conf_model or {"backbone": net.config["backbone"], "dim": net.config["dim"], "pretrained": True,
                                "weights": None, "head_init": "random", "frozen_fraction": 0.0}
    state = {f"model.{k}": v.clone() for k, v in net.state_dict().items()}
    state["loss.some_buffer"] = torch.zeros(1)
    ckpt = {"epoch": 0, "global_step": 2, "pytorch-lightning_version": "2.6.6", "state_dict": state,
            "optimizer_states": [], "lr_schedulers": [], "hparams_name": "kwargs",
            "hyper_parameters": {"conf": {"model": conf_model, "loss": {"name": "cycle"}}}}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, path)
    return path


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """``runs/ccl`` as training leaves it: model.safetensors and checkpoints/last.ckpt of the same net."""
    torch.manual_seed(0)
    net = create_model("efficientnet_lite0", dim=16, pretrained=False).eval()
    run = tmp_path_factory.mktemp("runs") / "ccl"
    save_model(net, run)
    lightning_checkpoint(net, run / "checkpoints" / "last.ckpt")
    return run, net


def same_weights(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_every_form_gives_the_same_model(run_folder):
    run, net = run_folder
    for path in (run, run / "model.safetensors", run / "checkpoints" / "last.ckpt", str(run)):
        model = load_any(path)
        assert same_weights(model, net), path
        assert not model.training
        assert model_name(path) == "ccl"
    assert resolve_model_path(run) == ("safetensors", run / "model.safetensors")
    assert resolve_model_path(run / "checkpoints" / "last.ckpt")[0] == "ckpt"


def test_run_folder_before_the_first_export(tmp_path, run_folder):
    _, net = run_folder
    run = tmp_path / "early"
    lightning_checkpoint(net, run / "checkpoints" / "last.ckpt")
    assert resolve_model_path(run) == ("ckpt", run / "checkpoints" / "last.ckpt")
    assert same_weights(load_any(run), net)


def test_bad_paths_and_files(tmp_path, run_folder):
    _, net = run_folder
    with pytest.raises(FileNotFoundError, match="model not found"):
        load_any(tmp_path / "missing.safetensors")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="folder without model.safetensors"):
        load_any(tmp_path / "empty")
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.ckpt: .*corrupted, not a torch checkpoint"):
        load_any(junk)
    bare = tmp_path / "bare.ckpt"
    torch.save({"state_dict": {"model.x": torch.zeros(1)}}, bare)
    with pytest.raises(ValueError, match="without hyper_parameters conf.model"):
        load_any(bare)
    other = lightning_checkpoint(net, tmp_path / "other.ckpt", {"backbone": "efficientnet_lite0", "dim": 32})
    with pytest.raises(ValueError, match="tensors of other shapes"):
        load_any(other)


def test_api_and_commands_take_a_training_checkpoint(run_folder, tmp_path, capsys):
    run, net = run_folder
    ckpt = run / "checkpoints" / "last.ckpt"
    image = np.random.default_rng(0).integers(0, 255, (40, 56, 3), dtype=np.uint8)
    with torch.no_grad():
        expected = net.describe(torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255)
    for path in (ckpt, run):
        got = DescriptorModel.load(path).describe(image)
        assert torch.allclose(got, expected, atol=1e-6)
    from PIL import Image

    Image.fromarray(image).save(tmp_path / "a.png")
    assert main(["viz", "pca", "--model", str(ckpt), str(tmp_path / "a.png"), "--out", str(tmp_path / "pca")]) == 0
    assert (tmp_path / "pca" / "a_pca.png").is_file()
    assert main(["viz", "pca", "--model", str(tmp_path / "nope"), str(tmp_path / "a.png")]) == 1
    assert "model not found" in capsys.readouterr().err
