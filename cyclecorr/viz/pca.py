"""Descriptor images as RGB: a PCA from D dimensions to 3, fitted over a set of images so that
the same colour means the same descriptor in every image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class DescriptorPCA:
    """``mean`` ``(D,)``, ``components`` ``(3, D)``, and per-channel ``low`` / ``high`` ``(3,)``
    (1st / 99th percentiles of the projections, mapped to 0 / 255)."""

    mean: torch.Tensor
    components: torch.Tensor
    low: torch.Tensor
    high: torch.Tensor

    def project(self, desc: torch.Tensor) -> torch.Tensor:
        """``(D, H, W)`` -> ``(3, H, W)`` projections."""
        d, h, w = desc.shape
        flat = desc.reshape(d, -1).T.float() - self.mean
        return (flat @ self.components.T).T.reshape(3, h, w)

    def to_rgb(self, desc: torch.Tensor) -> np.ndarray:
        """``(D, H, W)`` (or ``(1, D, H, W)``) descriptors -> ``(H, W, 3)`` uint8 image."""
        if desc.ndim == 4:
            desc = desc[0]
        proj = self.project(desc.detach().cpu())
        scaled = (proj - self.low[:, None, None]) / (self.high - self.low).clamp(min=1e-6)[:, None, None]
        return (scaled.clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()


def fit_pca(descriptors: list[torch.Tensor], max_samples: int = 100_000, seed: int = 0) -> DescriptorPCA:
    """Fit the 3-component PCA on descriptors ``(D, H, W)`` (or ``(1, D, H, W)``) of several images,
    using at most ``max_samples`` randomly chosen pixels in total."""
    if not descriptors:
        raise ValueError("fit_pca needs at least one descriptor image")
    g = torch.Generator().manual_seed(seed)
    per_image = max(1, max_samples // len(descriptors))
    samples = []
    for desc in descriptors:
        desc = desc[0] if desc.ndim == 4 else desc
        flat = desc.detach().cpu().float().reshape(desc.shape[0], -1).T
        idx = torch.randperm(flat.shape[0], generator=g)[:per_image]
        samples.append(flat[idx])
    x = torch.cat(samples)
    mean = x.mean(0)
    # Principal directions from the SVD of the centred samples.
    _, _, vh = torch.linalg.svd(x - mean, full_matrices=False)
    comps = vh[:3]
    if comps.shape[0] < 3:  # D < 3: pad with zeros so the image still has three channels
        comps = torch.cat([comps, torch.zeros(3 - comps.shape[0], comps.shape[1])])
    proj = (x - mean) @ comps.T
    low, high = torch.quantile(proj, 0.01, dim=0), torch.quantile(proj, 0.99, dim=0)
    return DescriptorPCA(mean, comps, low, high)
