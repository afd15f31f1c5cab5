"""Losses, one per file, each built on ``cyclecorr.ops``; a registry maps CLI names to classes."""

from cyclecorr.losses.base import LossOutput
from cyclecorr.losses.combined import CombinedLoss
from cyclecorr.losses.cycle import CycleLoss, quantile_keep_mask
from cyclecorr.losses.distributional import DistributionalLoss, distributional_errors
from cyclecorr.losses.identical import IdenticalViewLoss
from cyclecorr.utils import Registry

LOSSES = Registry("loss")
LOSSES.register("identical", IdenticalViewLoss)
LOSSES.register("cycle", CycleLoss)
LOSSES.register("cycle+identical", CombinedLoss)
LOSSES.register("distributional", DistributionalLoss)


def list_losses() -> list[str]:
    return LOSSES.list()


def needs_correspondences(name: str) -> bool:
    """Whether the loss registered as ``name`` trains on given correspondences (it reads
    ``points_b``) rather than on augmented views of unordered images."""
    return "points_b" in getattr(LOSSES.get(name), "required_data_keys", ())


def create_loss(name: str, conf: dict | None = None, stride: int = 8):
    """Build the loss registered as ``name`` (``list_losses()``)."""
    return LOSSES.get(name)(conf, stride)


__all__ = [
    "LOSSES",
    "CombinedLoss",
    "CycleLoss",
    "DistributionalLoss",
    "IdenticalViewLoss",
    "LossOutput",
    "create_loss",
    "list_losses",
    "needs_correspondences",
    "distributional_errors",
    "quantile_keep_mask",
]
