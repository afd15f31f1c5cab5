"""Distributional loss: L2 error of the spatial expectation of the matching distribution.

For query points ``k_A`` in image A with known correspondences ``k_B`` in image B:
``L = sum_i || E_P[x, y | d(k_A^i), D_B] - k_B^i ||_2`` (``reduction="sum"``), or the mean over
valid points (``reduction="mean"``, the default, so the scale does not depend on N).
"""

from __future__ import annotations

import torch
from torch import nn

from cyclecorr.checks import check_shape
from cyclecorr.conf import merge_conf
from cyclecorr.losses.base import LossOutput, check_data_keys, masked_mean, reduce_errors
from cyclecorr.ops.correspondence import DEFAULT_TEMPERATURE, match_distribution, sample_descriptors


def distributional_errors(
    desc_a: torch.Tensor,
    desc_b: torch.Tensor,
    points_a: torch.Tensor,
    points_b: torch.Tensor,
    stride: int,
    temperature: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-point errors of predicting ``points_b`` from the descriptors at ``points_a``.

    Args:
        desc_a, desc_b: ``(B, D, h, w)`` unit descriptor maps of stride ``stride``.
        points_a, points_b: ``(B, N, 2)`` corresponding points in input pixels.

    Returns:
        errors ``(B, N)`` in input pixels and variances ``(B, N, 2)`` in pixels squared.
    """
    check_shape("points_a", points_a, (desc_a.shape[0], None, 2))
    check_shape("points_b", points_b, tuple(points_a.shape))
    queries = sample_descriptors(desc_a, points_a, stride)
    dist = match_distribution(queries, desc_b, stride, temperature)
    errors = (dist.mean - points_b.to(dist.mean.dtype)).norm(dim=-1)
    return errors, dist.var


class DistributionalLoss(nn.Module):
    """Supervised loss on given correspondences (ground truth, or synthetic ones for the identical
    view)."""

    default_conf = {"temperature": DEFAULT_TEMPERATURE, "reduction": "mean"}
    required_data_keys = ("desc_a", "desc_b", "points_a", "points_b", "valid")

    def __init__(self, conf: dict | None = None, stride: int = 8):
        super().__init__()
        self.conf = merge_conf(self.default_conf, conf)
        self.stride = stride

    def forward(self, data: dict[str, torch.Tensor]) -> LossOutput:
        check_data_keys(self, data)
        return self.compute(data["desc_a"], data["desc_b"], data["points_a"], data["points_b"], data["valid"])

    def compute(self, desc_a, desc_b, points_a, points_b, valid) -> LossOutput:
        """The loss from A's points to their known locations in B (shapes as in
        ``distributional_errors``; ``valid`` ``(B, N)`` bool)."""
        valid = valid.bool()
        errors, var = distributional_errors(desc_a, desc_b, points_a, points_b, self.stride, self.conf["temperature"])
        loss = reduce_errors(errors, valid, self.conf["reduction"])
        with torch.no_grad():
            diagnostics = {
                "error": float(masked_mean(errors, valid)),
                "variance": float(masked_mean(var.sum(-1) / self.stride**2, valid)),
                "valid_fraction": float(valid.float().mean()),
            }
        per_point = {"errors": errors.detach(), "variance": (var.sum(-1) / self.stride**2).detach(), "keep": valid}
        return LossOutput(loss, diagnostics, per_point)
