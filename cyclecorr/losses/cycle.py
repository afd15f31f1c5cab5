"""Cycle-Correspondence Loss (CCL).

For each sampled point ``k_A^i`` of image A:

1. match its descriptor over image B: distribution ``P_B``, variance ``chi_B,i``;
2. take the expected descriptor ``d_i = normalize(sum_xy P_B(x, y) D_B[x, y])``;
3. match ``d_i`` over A^ (a differently augmented copy of A): prediction ``k*_A^,i`` (spatial
   expectation), variance ``chi_A^,i``;
4. error ``l_i = || k*_A^,i - k_A^,i ||_2`` against the known location ``k_A^,i`` of the point in A^.

The summed variances ``X_i = chi_B,i + chi_A^,i`` (``chi = sigma_x^2 + sigma_y^2``) are detached
from the graph (otherwise the model would learn to be uncertain instead of correct). Quantile drop
keeps, per image, the ``ceil(q * N_valid)`` points with the smallest ``X_i``; variance scaling
weights each kept error by ``1 / (1 + X_i)``. ``X`` is measured in ``variance_unit`` (stride cells
squared by default; see docs/conventions.md and METHOD_NOTES item 1).

``reduction="mean"`` (default) divides the weighted sum by the number of kept points;
``"sum"`` is the paper's equation as written.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cyclecorr.losses.base import LossOutput, check_data_keys, masked_mean, reduce_errors
from cyclecorr.ops.correspondence import (
    VARIANCE_UNITS,
    expected_descriptor,
    match_distribution,
    sample_descriptors,
    variance_in_unit,
)
from cyclecorr.utils import check_shape, merge_conf


def quantile_keep_mask(x: torch.Tensor, valid: torch.Tensor, quantile: float) -> torch.Tensor:
    """Keep, per row, the ``ceil(quantile * n_valid)`` valid entries with the smallest ``x``.

    Args:
        x: ``(B, N)`` scores (lower is better).
        valid: ``(B, N)`` bool.
        quantile: fraction in ``(0, 1]``.

    Returns:
        ``(B, N)`` bool mask.
    """
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    n = x.shape[1]
    order = x.masked_fill(~valid, math.inf).argsort(dim=1)
    ranks = torch.empty_like(order)
    ranks.scatter_(1, order, torch.arange(n, device=x.device).expand_as(order))
    # Round before ceil so that e.g. 0.35 * 100 = 35.000000000000004 keeps 35, not 36.
    k = torch.ceil(torch.round(quantile * valid.sum(dim=1).double(), decimals=6)).long()
    return (ranks < k.unsqueeze(1)) & valid


class CycleLoss(nn.Module):
    default_conf = {
        "temperature": 0.03,
        "quantile": 0.35,
        "quantile_drop": True,
        "variance_scaling": True,
        "variance_unit": "cells",
        "reduction": "mean",
    }
    required_data_keys = ("desc_a", "desc_b", "desc_ahat", "points_a", "points_ahat", "valid")

    def __init__(self, conf: dict | None = None, stride: int = 8):
        super().__init__()
        self.conf = merge_conf(self.default_conf, conf)
        if self.conf["variance_unit"] not in VARIANCE_UNITS:
            raise ValueError(f"variance_unit must be one of {VARIANCE_UNITS}, got {self.conf['variance_unit']!r}")
        self.stride = stride

    def forward(self, data: dict[str, torch.Tensor]) -> LossOutput:
        """``data``: ``desc_a``, ``desc_b``, ``desc_ahat`` ``(B, D, h, w)`` unit maps of stride
        ``self.stride``; ``points_a``, ``points_ahat`` ``(B, N, 2)`` input pixels; ``valid``
        ``(B, N)`` bool; optional ``image_size`` ``(H, W)`` (for ``variance_unit="normalized"``)."""
        check_data_keys(self, data)
        conf, s = self.conf, self.stride
        desc_a, desc_b, desc_ahat = data["desc_a"], data["desc_b"], data["desc_ahat"]
        points_a, points_ahat, valid = data["points_a"], data["points_ahat"], data["valid"].bool()
        check_shape("points_a", points_a, (desc_a.shape[0], None, 2))
        check_shape("points_ahat", points_ahat, tuple(points_a.shape))
        check_shape("valid", valid, tuple(points_a.shape[:2]))
        image_size = tuple(data.get("image_size", (desc_a.shape[-2] * s, desc_a.shape[-1] * s)))

        queries = sample_descriptors(desc_a, points_a, s)
        to_b = match_distribution(queries, desc_b, s, conf["temperature"])
        expected = expected_descriptor(to_b.prob, desc_b)
        to_ahat = match_distribution(expected, desc_ahat, s, conf["temperature"])
        errors = (to_ahat.mean - points_ahat.to(to_ahat.mean.dtype)).norm(dim=-1)

        with torch.no_grad():  # the variances only select and weight; never a gradient path
            chi_b = variance_in_unit(to_b.var, conf["variance_unit"], s, image_size).sum(-1)
            chi_ahat = variance_in_unit(to_ahat.var, conf["variance_unit"], s, image_size).sum(-1)
            x = (chi_b + chi_ahat).detach()
            keep = quantile_keep_mask(x, valid, conf["quantile"]) if conf["quantile_drop"] else valid
            weights = 1.0 / (1.0 + x) if conf["variance_scaling"] else torch.ones_like(x)

        loss = reduce_errors(weights * errors, keep, conf["reduction"])

        with torch.no_grad():
            n_valid = valid.sum().clamp(min=1)
            diagnostics = {
                "error": float(masked_mean(errors, keep)),
                "error_all": float(masked_mean(errors, valid)),
                "kept_fraction": float(keep.sum() / n_valid),
                "variance": float(masked_mean(x, valid)),
                "variance_kept": float(masked_mean(x, keep)),
                "variance_b": float(masked_mean(chi_b, valid)),
                "variance_ahat": float(masked_mean(chi_ahat, valid)),
                "weight": float(masked_mean(weights, keep)),
            }
        per_point = {"errors": errors.detach(), "variance": x, "keep": keep, "weights": weights}
        return LossOutput(loss, diagnostics, per_point)
