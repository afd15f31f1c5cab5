"""A model file carries the softmax temperature it was trained with; tracking, the viewer and the
heatmaps match at it, and a file without one (written before it was stored) gets 0.03."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cyclecorr.api import DescriptorModel, track
from cyclecorr.models import create_model, load_any, read_checkpoint_info, save_model
from cyclecorr.ops.correspondence import DEFAULT_TEMPERATURE


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return create_model("timm:mobilenetv3_small_050", dim=8, pretrained=False).eval()


def _images():
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    return ref, [np.roll(ref, 5, axis=1), ref[::-1].copy()]


POINTS = [[10.0, 12.0], [40.0, 30.0], [55.0, 8.0]]


def _old_file(net, path):
    """A model file as written before the temperature was stored: no ``temperature`` entry."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    save_model(net, path)
    with safe_open(str(path), framework="pt") as f:
        metadata = {k: v for k, v in f.metadata().items() if k != "temperature"}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, str(path), metadata=metadata)
    info = json.loads(path.with_suffix(".json").read_text())
    info.pop("temperature")
    path.with_suffix(".json").write_text(json.dumps(info))


def test_a_model_trained_at_another_temperature_is_tracked_at_it(net, tmp_path):
    net.temperature = 0.1
    try:
        path = save_model(net, tmp_path / "model.safetensors")
    finally:
        net.temperature = DEFAULT_TEMPERATURE
    assert read_checkpoint_info(path)["temperature"] == 0.1
    assert json.loads(path.with_suffix(".json").read_text())["temperature"] == 0.1
    model = DescriptorModel.load(path)
    assert model.temperature == 0.1
    ref, targets = _images()
    res = track(model, ref, POINTS, targets)
    at_01 = track(model, ref, POINTS, targets, temperature=0.1)
    at_003 = track(model, ref, POINTS, targets, temperature=0.03)
    assert torch.equal(res.variance, at_01.variance)
    assert not torch.allclose(res.variance, at_003.variance)  # the confidence follows the temperature


def test_an_old_model_file_without_a_temperature_gets_the_default(net, tmp_path):
    path = tmp_path / "old.safetensors"
    _old_file(net, path)
    assert read_checkpoint_info(path)["temperature"] == DEFAULT_TEMPERATURE == 0.03
    model = DescriptorModel.load(path)
    assert model.temperature == 0.03
    ref, targets = _images()
    assert torch.equal(track(model, ref, POINTS, targets).variance,
                       track(model, ref, POINTS, targets, temperature=0.03).variance)


def test_viewer_and_heatmaps_use_the_model_temperature(net, tmp_path):
    from cyclecorr.viz.heatmap import confidence_map, matching_heatmaps
    from cyclecorr.viz.viewer import ViewerState

    net.temperature = 0.2
    try:
        model = DescriptorModel.load(save_model(net, tmp_path / "m.safetensors"))
    finally:
        net.temperature = DEFAULT_TEMPERATURE
    ref, targets = _images()
    assert ViewerState(model, [ref, *targets]).temperature == 0.2
    assert ViewerState(model, [ref, *targets], temperature=0.05).temperature == 0.05
    assert torch.equal(confidence_map(model, targets[0], ref), confidence_map(model, targets[0], ref, 0.2))
    own = matching_heatmaps(model, ref, POINTS, targets)[0]["variance"]
    assert torch.equal(own, matching_heatmaps(model, ref, POINTS, targets, 0.2)[0]["variance"])
    assert not torch.allclose(own, matching_heatmaps(model, ref, POINTS, targets, 0.03)[0]["variance"])


def test_training_stores_loss_temperature_in_the_model_and_its_checkpoint(tmp_path):
    from cyclecorr.train.config import build_config, parse_override
    from cyclecorr.train.module import DescriptorTrainer

    conf = build_config("cpu", [parse_override(o) for o in (
        "model.backbone=timm:mobilenetv3_small_050", "model.pretrained=false", "model.dim=8", "loss.temperature=0.1")])
    module = DescriptorTrainer(conf)
    assert module.model.temperature == 0.1
    assert read_checkpoint_info(save_model(module.model, tmp_path / "model.safetensors"))["temperature"] == 0.1
    # a training checkpoint (.ckpt) gives its loss.temperature to the loaded network
    state = {f"model.{k}": v for k, v in module.model.state_dict().items()}
    torch.save({"state_dict": state, "hyper_parameters": {"conf": conf}}, tmp_path / "last.ckpt")
    assert load_any(tmp_path / "last.ckpt").temperature == 0.1
