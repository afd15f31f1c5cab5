"""Matching heatmaps (the paper's uncertainty figure) and per-pixel confidence maps."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from cyclecorr.api import DescriptorModel, as_image_tensor, check_image_list, check_points  # noqa: E402
from cyclecorr.models import upsample_descriptors  # noqa: E402
from cyclecorr.ops.correspondence import match_distribution, sample_descriptors  # noqa: E402


def _to_numpy_image(t: torch.Tensor) -> np.ndarray:
    return t[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy()


def matching_heatmaps(
    model: DescriptorModel, reference_image: Any, points: Sequence[Sequence[float]], target_images: Sequence[Any],
    temperature: float | None = None,
) -> list[dict[str, Any]]:
    """For each target: the matching distribution of every point (upsampled to the target's
    pixels, ``(N, H, W)``), its expectation ``(N, 2)`` and summed variance ``(N,)`` in pixels^2.
    ``temperature``: None for the model's own (``model.temperature``)."""
    temperature = model.matching_temperature(temperature)
    ref = as_image_tensor(reference_image, "reference_image")
    pts = check_points(points, tuple(ref.shape[-2:]), "points").to(model.device)[None]
    target_images = check_image_list(target_images, "target_images")
    ref_coarse, size = model.describe_coarse_with_size(ref)
    queries = sample_descriptors(upsample_descriptors(ref_coarse, size, model.stride), pts, stride=1)
    out = []
    for i, target in enumerate(target_images):
        tgt = as_image_tensor(target, f"target_images[{i}]")
        coarse, (h, w) = model.describe_coarse_with_size(tgt)
        dist = match_distribution(queries, coarse, stride=model.stride, temperature=temperature)
        prob = F.interpolate(dist.prob, scale_factor=model.stride, mode="bilinear", align_corners=False)[..., :h, :w]
        out.append({"image": tgt, "prob": prob[0].cpu(), "mean": dist.mean[0].cpu(), "variance": dist.var[0].sum(-1).cpu()})
    return out


def plot_matching_heatmaps(
    model: DescriptorModel, reference_image: Any, points: Sequence[Sequence[float]], target_images: Sequence[Any],
    path: str | Path, temperature: float | None = None,
) -> Path:
    """A PNG: the reference with its points, then each target with the matching distribution of
    each point overlaid, the predicted point (cross) and a circle of one standard deviation."""
    ref = as_image_tensor(reference_image, "reference_image")
    maps = matching_heatmaps(model, ref, points, target_images, temperature)
    n = len(points)
    colors = plt.cm.tab10(np.arange(n) % 10)
    fig, axes = plt.subplots(n, len(maps) + 1, figsize=(3.2 * (len(maps) + 1), 2.6 * n), squeeze=False)
    for row, (x, y) in enumerate(points):
        ax = axes[row, 0]
        ax.imshow(_to_numpy_image(ref))
        ax.add_patch(plt.Circle((x, y), 6, fill=False, color=colors[row], lw=2))
        ax.set_title("reference" if row == 0 else "")
        for col, m in enumerate(maps, start=1):
            ax = axes[row, col]
            ax.imshow(_to_numpy_image(m["image"]))
            heat = m["prob"][row].numpy()
            ax.imshow(heat / max(heat.max(), 1e-12), cmap="jet", alpha=0.5)
            mx, my = m["mean"][row].tolist()
            std = float(m["variance"][row].sqrt())
            ax.plot(mx, my, "x", color="white", ms=8, mew=2)
            ax.add_patch(plt.Circle((mx, my), std, fill=False, color="white", lw=1, ls="--"))
            ax.set_title(f"target {col}: var {float(m['variance'][row]):.0f} px²", fontsize=8)
    for ax in axes.flat:
        ax.axis("off")
    fig.tight_layout()
    path = figure_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def confidence_map(model: DescriptorModel, image: Any, reference_image: Any,
                   temperature: float | None = None) -> torch.Tensor:
    """Per-pixel confidence of finding each pixel of ``image`` in ``reference_image``: the summed
    variance (pixels^2) of its matching distribution over the reference, ``(H, W)``; low means a
    distinctive, confidently matched pixel. Computed on the stride-8 map, upsampled; at the
    model's own temperature unless ``temperature`` is given."""
    temperature = model.matching_temperature(temperature)
    img = as_image_tensor(image, "image")
    coarse, (h, w) = model.describe_coarse_with_size(img)
    ref_coarse, _ = model.describe_coarse_with_size(reference_image)
    d, hh, ww = coarse.shape[1:]
    queries = coarse.reshape(1, d, hh * ww).transpose(1, 2)
    dist = match_distribution(queries, ref_coarse, stride=model.stride, temperature=temperature)
    var = dist.var.sum(-1).reshape(1, 1, hh, ww)
    return F.interpolate(var, scale_factor=model.stride, mode="bilinear", align_corners=False)[0, 0, :h, :w].cpu()


def figure_path(path: str | Path) -> Path:
    """The file a figure saved to ``path`` lands in: matplotlib adds ``.png`` to a name without a
    suffix, so callers name that file, not the one they were given."""
    path = Path(path)
    return path if path.suffix else path.with_name(path.name + ".png")
