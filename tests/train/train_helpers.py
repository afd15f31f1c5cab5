"""Helpers of the training tests: a tiny training config, a start model."""

from __future__ import annotations

import csv
from pathlib import Path

import lightning.pytorch as pl
import torch

from cyclecorr.models import create_model, save_model
from cyclecorr.train.config import build_config, parse_override


def conf_for(data: Path, out: Path, *sets: str) -> dict:
    overrides = [
        "data.size=[64, 80]", "data.num_workers=0", "trainer.batch_size=2", "trainer.batches_per_epoch=6",
        "trainer.epochs=1", "trainer.log_every=1", "trainer.progress_bar=false", "trainer.checkpoint_every=2",
        "sampling.num_points=64", "validation.points=64", "optim.lr=1.0e-3", "loss.name=identical",
        "validation.every=0",
    ] + list(sets)
    conf = build_config("cpu", [parse_override(o) for o in overrides])
    conf["data"]["root"], conf["out"] = str(data), str(out)
    return conf


def start_model(path: Path) -> Path:
    torch.manual_seed(0)
    return save_model(create_model("efficientnet_lite0", dim=64, pretrained=True), path)




def read_metrics(out: Path) -> list[dict[str, str]]:
    """Every row the CSV logger wrote, over all (re)starts of the run in ``out``."""
    rows = []
    for path in sorted((out / "csv").glob("version_*/metrics.csv")):
        with open(path) as f:
            rows += list(csv.DictReader(f))
    return rows


class Crash(pl.Callback):
    """Raises ``RuntimeError(message)`` before step ``at_step``: a killed run."""

    def __init__(self, at_step: int, message: str = "simulated crash"):
        self.at_step, self.message = at_step, message

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        if trainer.global_step == self.at_step:
            raise RuntimeError(self.message)
