"""Losses, one per file, each built on ``cyclecorr.ops``; a registry maps CLI names to classes."""

from cyclecorr.losses.base import LossOutput
from cyclecorr.losses.combined import CombinedLoss
from cyclecorr.losses.cycle import CycleLoss, quantile_keep_mask
from cyclecorr.losses.distributional import DistributionalLoss, distributional_errors
from cyclecorr.losses.identical import IdenticalViewLoss

LOSSES = {
    "identical": IdenticalViewLoss,
    "cycle": CycleLoss,
    "cycle+identical": CombinedLoss,
    "distributional": DistributionalLoss,
}


def create_loss(name: str, conf: dict | None = None, stride: int = 8):
    """Build the loss registered as ``name`` (one of ``LOSSES``)."""
    if name not in LOSSES:
        raise ValueError(f"unknown loss {name!r}; choose one of {sorted(LOSSES)}")
    return LOSSES[name](conf, stride)


__all__ = [
    "LOSSES",
    "CombinedLoss",
    "CycleLoss",
    "DistributionalLoss",
    "IdenticalViewLoss",
    "LossOutput",
    "create_loss",
    "distributional_errors",
    "quantile_keep_mask",
]
