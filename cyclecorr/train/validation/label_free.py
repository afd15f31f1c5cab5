"""Label-free scores on fixed held-out triplets ``(A, A^, B)``: ``cycle``, ``mutual``, ``identical``,
``fg_to_fg`` and the ``*_fg`` scores (the package docstring says what each measures)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from cyclecorr.geometry.augment import PairAugmentation, sample_keypoints
from cyclecorr.models.modes import eval_mode
from cyclecorr.ops.correspondence import argmax_match, pixel_to_cell, sample_descriptors
from cyclecorr.train.selection import PointScores


@dataclass
class Triplets:
    """Fixed held-out triplets: ``A (V, 3, H, W)``, its augmented copy ``A^``, the index of B per A,
    points ``(V, N, 2)`` in A and their true places in A^, ``valid (V, N)``, ``foreground (V, N)``
    (None without masks) and the cell masks of B's foreground ``(V, h, w)`` (None without masks)."""

    images: torch.Tensor
    augmented: torch.Tensor
    partner: torch.Tensor
    points: torch.Tensor
    points_augmented: torch.Tensor
    valid: torch.Tensor
    foreground: torch.Tensor | None
    masks: torch.Tensor | None


def build_triplets(images: torch.Tensor, masks: torch.Tensor | None, augment_conf: dict[str, Any],
                   num_points: int, seed: int) -> Triplets:
    """Held-out triplets from ``images (V, 3, H, W)`` (V >= 2) and optional ``masks (V, 1, H, W)``:
    the augmentation and the points are drawn once, from ``seed``, so every validation of a run
    (and of a resumed run) scores the same triplets. With masks, half the points lie on the
    foreground (where there is one)."""
    if images.shape[0] < 2:
        raise ValueError(f"validation needs at least 2 held-out images, got {images.shape[0]}")
    view = PairAugmentation(augment_conf)(images, masks, seed=int(seed))
    generator = torch.Generator().manual_seed(int(seed) + 1)
    sample = sample_keypoints(
        view, num_points, generator=generator, foreground=masks,
        foreground_fraction=0.5 if masks is not None else 0.0,
    )
    v = images.shape[0]
    partner = (torch.arange(v) + 1) % v  # B: the next held-out image (always another image)
    return Triplets(images, view.image, partner, sample.points_a, sample.points_b, sample.valid,
                    sample.on_foreground if masks is not None else None, masks)


@torch.no_grad()
def describe_batches(model: torch.nn.Module, images: torch.Tensor, batch: int = 8) -> torch.Tensor:
    """``model`` over ``images`` in batches, on the model's device: ``(V, D, h, w)`` float32, CPU."""
    device = next(model.parameters()).device
    return torch.cat([model(images[i : i + batch].to(device)).float().cpu() for i in range(0, images.shape[0], batch)])


@torch.no_grad()
def label_free_points(model: torch.nn.Module, triplets: Triplets, radius: float) -> dict[str, PointScores]:
    """Per-point values (1 hit, 0 miss, NaN not scored) of the label-free scores of ``model`` (a
    ``DescriptorNet``; evaluated in eval mode, each layer's mode restored) on ``triplets``, each
    point's cluster its held-out image. Keys: ``LABEL_FREE_SCORES`` that apply (the ``fg`` ones
    need masks)."""
    with eval_mode(model):  # frozen BatchNorm stays frozen after it
        desc_a = describe_batches(model, triplets.images)
        desc_ahat = describe_batches(model, triplets.augmented)
    stride = int(getattr(model, "stride", 8))
    desc_b = desc_a[triplets.partner]
    query = sample_descriptors(desc_a, triplets.points, stride)  # V, N, D
    in_b, _ = argmax_match(query, desc_b, stride)  # V, N, 2 (cell centres of B)
    # The descriptor of B's matched cell itself (hard matching: no interpolation).
    cells = pixel_to_cell(in_b, stride).round().long()
    h, w = desc_b.shape[-2:]
    flat = desc_b.flatten(2)  # V, D, h*w
    index = (cells[..., 1].clamp(0, h - 1) * w + cells[..., 0].clamp(0, w - 1))  # V, N
    back_query = torch.gather(flat, 2, index.unsqueeze(1).expand(-1, flat.shape[1], -1)).transpose(1, 2)
    cycle_pred, _ = argmax_match(back_query, desc_ahat, stride)
    mutual_pred, _ = argmax_match(back_query, desc_a, stride)
    identical_pred, _ = argmax_match(query, desc_ahat, stride)

    valid = triplets.valid.bool()
    clusters = torch.arange(valid.shape[0]).unsqueeze(1).expand_as(valid).reshape(-1).numpy()

    def points(hit: torch.Tensor, where: torch.Tensor) -> PointScores:
        values = torch.where(where, hit.double(), torch.full_like(hit, float("nan"), dtype=torch.float64))
        return PointScores(values.reshape(-1).numpy(), clusters)

    hits = {
        "cycle": (cycle_pred - triplets.points_augmented).norm(dim=-1) <= radius,
        "mutual": (mutual_pred - triplets.points).norm(dim=-1) <= radius,
        "identical": (identical_pred - triplets.points_augmented).norm(dim=-1) <= radius,
    }
    out = {name: points(hit, valid) for name, hit in hits.items()}
    if triplets.foreground is not None and triplets.masks is not None:
        fg = triplets.foreground.bool() & valid
        for name, hit in hits.items():
            out[f"{name}_fg"] = points(hit, fg)
        cell_fg = torch.nn.functional.adaptive_max_pool2d(triplets.masks.float(), (h, w))[:, 0] > 0.5
        b_fg = cell_fg[triplets.partner].flatten(1)  # V, h*w
        out["fg_to_fg"] = points(torch.gather(b_fg, 1, index), fg)
    return out


def label_free_scores(model: torch.nn.Module, triplets: Triplets, radius: float) -> dict[str, float]:
    """The label-free scores of ``model`` on ``triplets``: the means of :func:`label_free_points`."""
    return {name: p.mean for name, p in label_free_points(model, triplets, radius).items()}
