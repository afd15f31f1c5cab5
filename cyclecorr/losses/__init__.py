"""Losses, one per file, each built on ``cyclecorr.ops``; a registry maps CLI names to classes."""

from cyclecorr.losses.base import LossOutput
from cyclecorr.losses.combined import CombinedLoss
from cyclecorr.losses.cycle import CycleLoss, quantile_keep_mask
from cyclecorr.losses.distributional import DistributionalLoss, distributional_errors
from cyclecorr.losses.identical import IdenticalViewLoss
from cyclecorr.names import Registry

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


def uses_image_b(name: str) -> bool:
    """Whether the loss registered as ``name`` reads B's descriptors (``desc_b`` among its
    ``required_data_keys``): the step describes B only for those."""
    return "desc_b" in getattr(LOSSES.get(name), "required_data_keys", ())


def teacher_losses() -> list[str]:
    """The registered losses whose cycle matches through B, the ones a mean teacher of B
    (``teacher.ema``) can serve: they read B's descriptors and train on augmented views of
    unordered images (not on given correspondences)."""
    return [name for name in LOSSES.list() if uses_image_b(name) and not needs_correspondences(name)]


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
    "teacher_losses",
    "uses_image_b",
    "distributional_errors",
    "quantile_keep_mask",
]
