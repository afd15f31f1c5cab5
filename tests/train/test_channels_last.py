"""trainer.channels_last (on in the cpu preset): the same step, the same saved model."""

from __future__ import annotations

import warnings

import torch

from cyclecorr.models import load_model, save_model
from cyclecorr.train.config import build_config
from cyclecorr.train.module import DescriptorTrainer


def module(channels_last: bool) -> DescriptorTrainer:
    conf = build_config("cpu", [{"data": {"size": [64, 80]}, "sampling": {"num_points": 64},
                                 "trainer": {"channels_last": channels_last}}])
    torch.manual_seed(0)
    m = DescriptorTrainer(conf)
    m.train()
    return m


def test_channels_last_gives_the_same_loss_and_a_standard_model_file(tmp_path):
    assert build_config("cpu")["trainer"]["channels_last"] is True
    g = torch.Generator().manual_seed(1)
    batch = {"image_a": torch.rand(2, 3, 64, 80, generator=g), "image_b": torch.rand(2, 3, 64, 80, generator=g)}
    plain, fast = module(False), module(True)
    conv = next(p for p in fast.model.parameters() if p.ndim == 4)
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log without a Trainer
        a, b = plain.training_step(batch, 0), fast.training_step(batch, 0)
    assert torch.allclose(a, b, rtol=1e-3), (float(a), float(b))
    path = save_model(fast.model, tmp_path / "model.safetensors")
    loaded = load_model(path).state_dict()
    for key, value in fast.model.state_dict().items():  # the same values, in the standard order
        assert torch.equal(loaded[key], value) and loaded[key].is_contiguous(), key
