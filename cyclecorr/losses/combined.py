"""Combined loss ``L = L_cycle + lambda * L_identical`` (the paper uses lambda = 0.1)."""

from __future__ import annotations

import torch
from torch import nn

from cyclecorr.losses.base import LossOutput
from cyclecorr.losses.cycle import CycleLoss
from cyclecorr.losses.identical import IdenticalViewLoss
from cyclecorr.utils import merge_conf


class CombinedLoss(nn.Module):
    default_conf = {
        "weight_identical": 0.1,
        "cycle": CycleLoss.default_conf,
        "identical": IdenticalViewLoss.default_conf,
    }
    required_data_keys = CycleLoss.required_data_keys

    def __init__(self, conf: dict | None = None, stride: int = 8):
        super().__init__()
        self.conf = merge_conf(self.default_conf, conf)
        self.cycle = CycleLoss(self.conf["cycle"], stride)
        self.identical = IdenticalViewLoss(self.conf["identical"], stride)

    def forward(self, data: dict[str, torch.Tensor]) -> LossOutput:
        cycle = self.cycle(data)
        identical = self.identical(data)
        loss = cycle.loss + self.conf["weight_identical"] * identical.loss
        diagnostics = {f"cycle/{k}": v for k, v in cycle.diagnostics.items()}
        diagnostics.update({f"identical/{k}": v for k, v in identical.diagnostics.items()})
        return LossOutput(loss, diagnostics, cycle.per_point)
