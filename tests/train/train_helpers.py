"""Helpers of the training tests: a tiny training config, a start model."""

from __future__ import annotations

from pathlib import Path

import torch

from cyclecorr.models import create_model, save_model
from cyclecorr.train.config import build_config, parse_override


def conf_for(data: Path, out: Path, *sets: str) -> dict:
    overrides = [
        "data.size=[64, 80]", "data.num_workers=0", "trainer.batch_size=2", "trainer.batches_per_epoch=6",
        "trainer.epochs=1", "trainer.log_every=1", "trainer.progress_bar=false", "trainer.checkpoint_every=2",
        "sampling.num_points=64", "validation.points=64", "optim.lr=1.0e-3", "loss.name=identical",
    ] + list(sets)
    conf = build_config("cpu", [parse_override(o) for o in overrides])
    conf["data"]["root"], conf["out"] = str(data), str(out)
    return conf


def start_model(path: Path) -> Path:
    torch.manual_seed(0)
    return save_model(create_model("efficientnet_lite0", dim=64, pretrained=True), path)


