"""The few names most users need: load a model, describe images, track points.

    from cyclecorr.api import DescriptorModel, track
    model = DescriptorModel.load("runs/ccl/model.safetensors")
    result = track(model, reference_image, [[120, 80], [200, 95]], [image1, image2])
    result.points      # (T, N, 2) predicted (x, y) per target image, in that image's pixels
    result.variance    # (T, N) confidence: summed variance of the matching distribution, pixels^2
    result.found       # (T, N) bool: variance below ``max_variance`` (all True when not given)

Images may be numpy arrays (H, W, 3) uint8 or float in [0, 1], PIL images, or tensors (3, H, W) /
(1, 3, H, W) float in [0, 1]. Points are (x, y) pixels, (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from cyclecorr.models import DescriptorNet, load_any
from cyclecorr.ops.coarse_to_fine import argmax_match_coarse_to_fine
from cyclecorr.ops.correspondence import match_distribution, sample_descriptors


def as_image_tensor(image: Any, name: str = "image") -> torch.Tensor:
    """Convert a numpy array, PIL image or tensor to a ``(1, 3, H, W)`` float tensor in ``[0, 1]``."""
    if isinstance(image, torch.Tensor):
        t = image
        if t.ndim == 3:
            t = t.unsqueeze(0)
        if t.ndim != 4 or t.shape[0] != 1 or t.shape[1] != 3:
            raise ValueError(f"{name}: expected a tensor of shape (3, H, W) or (1, 3, H, W), got {tuple(image.shape)}")
        if not t.is_floating_point():
            t = t.float() / 255.0
        return t
    try:
        from PIL import Image

        if isinstance(image, Image.Image):
            image = np.asarray(image.convert("RGB"))
    except ImportError:  # pragma: no cover - PIL is a dependency
        pass
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array, PIL image or tensor, got {type(image).__name__}")
    arr = image
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
        raise ValueError(f"{name}: expected an (H, W, 3) RGB array, got shape {arr.shape}")
    arr = arr[..., :3]
    if arr.dtype == np.uint8:
        out = torch.from_numpy(np.array(arr, dtype=np.float32)) / 255.0
    elif arr.dtype == np.uint16:
        out = torch.from_numpy(arr.astype(np.float32)) / 65535.0
    elif np.issubdtype(arr.dtype, np.floating):
        out = torch.from_numpy(arr.astype(np.float32))
    else:
        raise ValueError(f"{name}: unsupported dtype {arr.dtype}")
    return out.permute(2, 0, 1).unsqueeze(0).contiguous()


PRECISIONS = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}


def check_precision(precision: str, device: str | torch.device) -> None:
    """``ValueError`` unless ``precision`` (``fp32``, ``fp16``, ``bf16``) can run on ``device``.

    fp16 / bf16 run the network under ``torch.autocast``; torch disables autocast (with a
    warning) for a dtype a device does not support, which would silently compute in float32:
    that is turned into an error naming the device, the dtype and the torch version.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be fp32, fp16 or bf16, got {precision!r}")
    if precision == "fp32":
        return
    device = torch.device(device)
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            with torch.autocast(device.type, dtype=PRECISIONS[precision]):
                pass
        except RuntimeError as err:
            raise ValueError(f"precision {precision}: torch {torch.__version__} has no autocast on {device.type} ({err})") from err
    disabled = [str(w.message) for w in caught if "autocast" in str(w.message).lower()]
    if disabled:
        raise ValueError(
            f"precision {precision} is not supported on {device.type} by torch {torch.__version__} "
            f"(autocast would be disabled: {disabled[0].splitlines()[0]}); use fp32"
            + (" or bf16" if precision == "fp16" else "")
        )


class DescriptorModel:
    """A descriptor network ready for inference: eval mode, no gradients, chosen device and
    precision.

    ``precision``: ``"fp32"``, or ``"fp16"`` / ``"bf16"``: the network runs under
    ``torch.autocast`` with that dtype, on GPU and on CPU (CPU autocast supports both in the torch
    versions cyclecorr pins; it saves memory, it is rarely faster there). A precision the device
    does not support is a ``ValueError``. Whatever the precision, descriptors are returned as
    float32 unit vectors (normalised in float32).
    """

    def __init__(self, net: DescriptorNet, device: str | torch.device = "cpu", precision: str = "fp32"):
        check_precision(precision, device)
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.precision = precision

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu", precision: str = "fp32") -> "DescriptorModel":
        """Load a cyclecorr model: a ``model.safetensors``, a training run folder holding one, or a
        training ``.ckpt`` (``cyclecorr.models.load_any``)."""
        return cls(load_any(path, map_location="cpu"), device, precision)

    @property
    def stride(self) -> int:
        return self.net.stride

    def _autocast(self):
        if self.precision == "fp32":
            return torch.autocast(self.device.type, enabled=False)
        return torch.autocast(self.device.type, dtype=PRECISIONS[self.precision])

    @torch.no_grad()
    def describe_coarse(self, images: Any) -> tuple[torch.Tensor, tuple[int, int]]:
        """Stride-8 unit descriptors ``(1, D, h, w)`` float32 of one image, and its size ``(H, W)``."""
        x = as_image_tensor(images).to(self.device)
        with self._autocast():
            desc = self.net(x)
        return desc.float(), tuple(x.shape[-2:])

    @torch.no_grad()
    def describe(self, images: Any, upsample: bool = True) -> torch.Tensor:
        """Unit descriptors at input resolution ``(B, D, H, W)`` float32 (or stride 8 with ``upsample=False``).

        ``images``: one image (any supported type) or a ``(B, 3, H, W)`` tensor."""
        x = images if isinstance(images, torch.Tensor) and images.ndim == 4 else as_image_tensor(images)
        x = x.to(self.device)
        with self._autocast():
            desc = self.net.describe(x, upsample=upsample)
        return desc.float()


@dataclass
class TrackResult:
    """``points`` ``(T, N, 2)``: best match per target (argmax at full resolution);
    ``variance`` ``(T, N)``: summed variance ``sigma_x^2 + sigma_y^2`` of the matching
    distribution (stride-8 map, tau), in pixels squared; ``score`` ``(T, N)``: cosine similarity
    of the best match; ``found`` ``(T, N)``: ``variance <= max_variance``."""

    points: torch.Tensor
    variance: torch.Tensor
    score: torch.Tensor
    found: torch.Tensor


def track(
    model: DescriptorModel,
    reference_image: Any,
    reference_points: Sequence[Sequence[float]] | np.ndarray | torch.Tensor,
    target_images: Sequence[Any],
    temperature: float = 0.03,
    max_variance: float | None = None,
) -> TrackResult:
    """Find points of a reference image in target images.

    Each image is described once; all points of a target are matched in one batched operation.
    The prediction is the nearest neighbour over the full-resolution descriptor image; the
    confidence is the variance of the softmax distribution over the stride-8 map (as in training).

    Args:
        model: a :class:`DescriptorModel`.
        reference_image: the image the points are annotated in.
        reference_points: ``(N, 2)`` (x, y) pixels inside the reference image.
        target_images: images to search (sizes may differ).
        temperature: softmax temperature for the confidence.
        max_variance: points with a larger variance are flagged ``found=False``.
    """
    ref = as_image_tensor(reference_image, "reference_image")
    h, w = ref.shape[-2:]
    pts = torch.as_tensor(np.asarray(reference_points, dtype=np.float32) if not isinstance(reference_points, torch.Tensor) else reference_points, dtype=torch.float32)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"reference_points: expected shape (N, 2), got {tuple(pts.shape)}")
    outside = (pts[:, 0] < -0.5) | (pts[:, 0] > w - 0.5) | (pts[:, 1] < -0.5) | (pts[:, 1] > h - 0.5)
    if outside.any():
        bad = pts[outside][:3].tolist()
        raise ValueError(f"reference_points: {int(outside.sum())} point(s) outside the {w}x{h} reference image, e.g. {bad}")
    pts = pts.to(model.device).unsqueeze(0)
    ref_coarse, _ = model.describe_coarse(ref)
    # Bilinear sampling of the stride-8 map equals the upsampled map's value at the point.
    queries = sample_descriptors(ref_coarse, pts, stride=model.stride)
    results = []
    for i, target in enumerate(target_images):  # one forward per target image, never per point
        tgt = as_image_tensor(target, f"target_images[{i}]")
        coarse, size = model.describe_coarse(tgt)
        # exact nearest neighbour over the full-resolution map without building it
        best, score = argmax_match_coarse_to_fine(queries, coarse, size, model.stride)
        dist = match_distribution(queries, coarse, stride=model.stride, temperature=temperature)
        results.append((best[0], dist.var[0].sum(-1), score[0]))
    if not results:
        empty = torch.zeros(0, pts.shape[1])
        return TrackResult(torch.zeros(0, pts.shape[1], 2), empty, empty, empty.bool())
    points, variance, score = (torch.stack(t).cpu() for t in zip(*results))
    found = variance <= max_variance if max_variance is not None else torch.ones_like(variance, dtype=torch.bool)
    return TrackResult(points, variance, score, found)
