"""What every loss returns: a scalar and a dictionary of diagnostics."""

from __future__ import annotations

from typing import NamedTuple

import torch


class LossOutput(NamedTuple):
    """``loss``: scalar tensor to minimise. ``diagnostics``: detached float scalars for logging
    (mean errors in input pixels, kept fraction, mean variances, ...)."""

    loss: torch.Tensor
    diagnostics: dict[str, float]
    per_point: dict[str, torch.Tensor] | None = None  # detached (B, N) tensors, e.g. kept mask


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask`` is true; 0 (keeping the graph) when nothing is selected."""
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


def reduce_errors(errors: torch.Tensor, mask: torch.Tensor, reduction: str) -> torch.Tensor:
    """``mean`` over selected points (independent of N, the default) or ``sum`` (the paper's
    equations) of ``errors`` where ``mask`` holds."""
    if reduction == "mean":
        return masked_mean(errors, mask)
    if reduction == "sum":
        return (errors * mask.to(errors.dtype)).sum()
    raise ValueError(f"unknown reduction {reduction!r}; choose 'mean' or 'sum'")


def check_data_keys(loss, data: dict) -> None:
    """Raise ``KeyError`` listing the ``required_data_keys`` of ``loss`` missing from ``data``."""
    missing = [k for k in loss.required_data_keys if k not in data]
    if missing:
        raise KeyError(f"{type(loss).__name__} needs data keys {missing}")
