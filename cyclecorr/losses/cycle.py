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
squared by default; see docs/conventions.md and docs/method.md, Pitfalls).

Foreground cycle (static backgrounds; ``docs/foreground.md``): when ``data`` holds
``foreground_b`` (B's foreground mask at the stride cells) and ``on_foreground`` (which points of A
lie on A's foreground), step 1 of a foreground point only sees B's foreground cells. A fixed camera
otherwise lets the cycle close through B's *background* at the object's old position (the same
static pixels sit there in A^), which rewards descriptors of scene position instead of the object.
Background points and images whose B shows no foreground keep the whole of B.

``reduction="mean"`` (default) divides the weighted sum by the number of kept points;
``"sum"`` is the paper's equation as written.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cyclecorr.checks import check_shape
from cyclecorr.conf import merge_conf
from cyclecorr.losses.base import LossOutput, check_data_keys, masked_mean, reduce_errors
from cyclecorr.ops.correspondence import (
    DEFAULT_TEMPERATURE,
    check_variance_unit,
    expected_descriptor,
    match_distribution,
    sample_descriptors,
    variance_in_unit,
)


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


def foreground_cycle_cells(data: dict[str, torch.Tensor], desc_b: torch.Tensor) -> torch.Tensor | None:
    """``(B, N, h, w)`` bool cells of B that each point may match in step 1, or ``None`` (all).

    Foreground points of A (``data["on_foreground"]``) get B's foreground cells
    (``data["foreground_b"]``), every other point all cells."""
    fg_b = data.get("foreground_b")
    if fg_b is None:
        return None
    on_fg = data.get("on_foreground")
    if on_fg is None:
        raise KeyError("CycleLoss: foreground_b needs on_foreground (which points of A lie on A's foreground)")
    b, _, h, w = desc_b.shape
    check_shape("foreground_b", fg_b, (b, h, w))
    check_shape("on_foreground", on_fg, tuple(data["points_a"].shape[:2]))
    return fg_b.bool()[:, None] | ~on_fg.bool()[:, :, None, None]


class CycleLoss(nn.Module):
    default_conf = {
        "temperature": DEFAULT_TEMPERATURE,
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
        check_variance_unit(self.conf["variance_unit"])  # before any work (variance_in_unit checks it too)
        self.stride = stride

    def forward(self, data: dict[str, torch.Tensor]) -> LossOutput:
        """``data``: ``desc_a``, ``desc_b``, ``desc_ahat`` ``(B, D, h, w)`` unit maps of stride
        ``self.stride``; ``points_a``, ``points_ahat`` ``(B, N, 2)`` input pixels; ``valid``
        ``(B, N)`` bool; optional ``image_size`` ``(H, W)`` (for ``variance_unit="normalized"``);
        optional ``foreground_b`` ``(B, h, w)`` bool with ``on_foreground`` ``(B, N)`` bool (the
        foreground cycle, see the module docstring)."""
        check_data_keys(self, data)
        conf, s = self.conf, self.stride
        desc_a, desc_b, desc_ahat = data["desc_a"], data["desc_b"], data["desc_ahat"]
        points_a, points_ahat, valid = data["points_a"], data["points_ahat"], data["valid"].bool()
        check_shape("points_a", points_a, (desc_a.shape[0], None, 2))
        check_shape("points_ahat", points_ahat, tuple(points_a.shape))
        check_shape("valid", valid, tuple(points_a.shape[:2]))
        image_size = tuple(data.get("image_size", (desc_a.shape[-2] * s, desc_a.shape[-1] * s)))

        allowed = foreground_cycle_cells(data, desc_b)
        queries = sample_descriptors(desc_a, points_a, s)
        to_b = match_distribution(queries, desc_b, s, conf["temperature"], allowed)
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
            if allowed is not None:
                restricted = data["on_foreground"].bool() & data["foreground_b"].flatten(1).any(1, keepdim=True)
                diagnostics["restricted_fraction"] = float(masked_mean(restricted.float(), valid))
        per_point = {"errors": errors.detach(), "variance": x, "keep": keep, "weights": weights}
        return LossOutput(loss, diagnostics, per_point)
