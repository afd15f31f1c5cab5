"""The few names most users need: load a model, describe images, track points.

    from cyclecorr.api import DescriptorModel, track
    model = DescriptorModel.load("runs/ccl/model.safetensors")
    result = track(model, reference_image, [[120, 80], [200, 95]], [image1, image2])
    result.points      # (T, N, 2) predicted (x, y) per target image, in that image's pixels
    result.variance    # (T, N) confidence: summed variance of the matching distribution, pixels^2
    result.found       # (T, N) bool: variance below ``max_variance`` (all True when not given)

Images may be numpy arrays (H, W, 3) uint8 or float in [0, 1], PIL images, or tensors (3, H, W) /
(1, 3, H, W) float in [0, 1]. Points are (x, y) pixels, (0, 0) the centre of the top-left pixel.

Input rules (each a ``ValueError`` / ``TypeError`` naming the argument, never a silent result):

* arrays follow the one value rule of ``cyclecorr.data.images.image_to_float`` (the data
  loaders, ``to_tensor`` and the foreground tools use it too): uint8 images are 0-255 (divided by
  255), uint16 0-65535, bool 0 / 1; float images (float16, float32, float64; numpy or torch) must
  lie in [0, 1] (a tolerance of 0.01 is clamped away); a float image with values up to 255 is
  refused rather than guessed: pass it as uint8 or divide by 255. Floats are converted to
  float32. Grey arrays are repeated to RGB, an alpha channel is dropped.
* images holding NaN or infinite values are refused (all-NaN images included);
* each side must be at least one descriptor cell (``model.stride`` pixels, 8);
* points must be finite and inside the image: x in [-0.5, W - 0.5], y in [-0.5, H - 0.5];
* ``target_images`` is a list (or other sequence) of images: one array or tensor passed alone
  is refused, wrap it in a list.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cyclecorr.data.images import check_unit_range, image_to_float, to_rgb_channels
from cyclecorr.geometry.homography import inside_image
from cyclecorr.models import DescriptorNet, load_any
from cyclecorr.ops.coarse_to_fine import argmax_match_coarse_to_fine
from cyclecorr.ops.correspondence import DEFAULT_TEMPERATURE, match_distribution, sample_descriptors


def _checked_float(t: torch.Tensor, name: str) -> torch.Tensor:
    """A float tensor image as float32 in [0, 1] by the rule of ``data.images.image_to_float``
    (refuses non-finite values and values outside [0, 1]; checked where the tensor lives)."""
    t = t.to(torch.float32)
    finite = torch.isfinite(t)
    nonfinite = int((~finite).sum()) if t.numel() else 0
    low, high = (float(t.min()), float(t.max())) if t.numel() and not nonfinite else (0.0, 0.0)
    check_unit_range(low, high, nonfinite, t.numel(), name)
    return t.clamp(0.0, 1.0)


def _pil_array(image: Any, name: str) -> np.ndarray:
    """A PIL image as a numpy array: 16-bit grayscale (``I;16*``, and ``I`` within 0-65535) as
    ``uint16`` and ``F`` as float32, so they are scaled like arrays of those types (PIL's own
    conversion to RGB clips them at 255, a white image); every other mode through RGB."""
    if image.mode.startswith("I;16"):
        return np.asarray(image).astype(np.uint16)
    if image.mode == "I":
        arr = np.asarray(image)
        if arr.size and (int(arr.min()) < 0 or int(arr.max()) > 65535):
            raise ValueError(f"{name}: a 32-bit integer PIL image (mode 'I') with values in [{int(arr.min())}, "
                             f"{int(arr.max())}], outside 0-65535; scale it to uint8 or a float array in [0, 1]")
        return arr.astype(np.uint16)
    if image.mode == "F":
        return np.asarray(image, dtype=np.float32)
    return np.asarray(image.convert("RGB"))


def as_image_tensor(image: Any, name: str = "image") -> torch.Tensor:
    """Convert a numpy array, PIL image or tensor to a ``(1, 3, H, W)`` float32 tensor in ``[0, 1]``
    (the rules are in the module docstring)."""
    if isinstance(image, torch.Tensor):
        t = image
        if t.ndim == 3:
            t = t.unsqueeze(0)
        if t.ndim != 4 or t.shape[0] != 1 or t.shape[1] != 3:
            raise ValueError(f"{name}: expected a tensor of shape (3, H, W) or (1, 3, H, W), got {tuple(image.shape)}")
        if t.dtype == torch.uint8:
            return t.float() / 255.0
        if not t.is_floating_point():
            raise ValueError(f"{name}: unsupported tensor dtype {t.dtype} (use uint8 0-255 or float in [0, 1])")
        return _checked_float(t, name)
    try:
        from PIL import Image

        if isinstance(image, Image.Image):
            image = _pil_array(image, name)
    except ImportError:  # pragma: no cover - PIL is a dependency
        pass
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array, PIL image or tensor, got {type(image).__name__}")
    arr = to_rgb_channels(image, name)
    return torch.from_numpy(np.ascontiguousarray(image_to_float(arr, name))).permute(2, 0, 1).unsqueeze(0).contiguous()


def check_points(points: Any, size: tuple[int, int], name: str = "reference_points") -> torch.Tensor:
    """``points`` as an ``(N, 2)`` float32 tensor of finite (x, y) pixels inside an image of
    ``size`` ``(H, W)``; ``ValueError`` naming ``name`` otherwise."""
    try:
        # detached: points that carry gradients (an upstream network's output) are only read here
        pts = torch.as_tensor(np.asarray(points.detach().cpu() if isinstance(points, torch.Tensor) else points,
                                         dtype=np.float32))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected (N, 2) numbers (x, y), got {type(points).__name__} ({err})") from None
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {tuple(pts.shape)}")
    finite = torch.isfinite(pts).all(dim=1)
    if not bool(finite.all()):
        raise ValueError(f"{name}: {int((~finite).sum())} point(s) with NaN or infinite coordinates, "
                         f"e.g. {pts[~finite][:3].tolist()}")
    h, w = size
    outside = ~inside_image(pts, (h, w))
    if outside.any():
        bad = pts[outside][:3].tolist()
        raise ValueError(f"{name}: {int(outside.sum())} point(s) outside the {w}x{h} image "
                         f"(x in [-0.5, {w - 0.5}], y in [-0.5, {h - 0.5}]), e.g. {bad}")
    return pts


def check_image_list(images: Any, name: str = "target_images") -> list[Any]:
    """``images`` as a list; one image (array, tensor, PIL image) passed alone is a ``TypeError``."""
    single = isinstance(images, (np.ndarray, torch.Tensor, str, bytes))
    try:
        from PIL import Image

        single = single or isinstance(images, Image.Image)
    except ImportError:  # pragma: no cover - PIL is a dependency
        pass
    if single or not hasattr(images, "__iter__"):
        raise TypeError(f"{name}: expected a list of images, got one {type(images).__name__}; wrap it: [image]")
    return list(images)


def _positive_number(value: Any, name: str, allow_zero: bool = False) -> float:
    """``value`` as a float when it is a finite number above 0 (or at least 0); ``ValueError``
    naming ``name`` otherwise (NaN compares false with everything and would pass a plain test)."""
    import numbers

    from cyclecorr.checks import check_range

    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    elif isinstance(value, np.ndarray) and value.size == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}: expected a number, got {type(value).__name__}")
    value = float(value)
    return float(check_range(value, name, low=0.0, low_open=not allow_zero))


def _check_size(x: torch.Tensor, stride: int, name: str = "image") -> None:
    h, w = x.shape[-2:]
    if h < stride or w < stride:
        raise ValueError(f"{name}: {w}x{h} pixels is smaller than one descriptor cell ({stride}x{stride} pixels)")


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
    def load(cls, path: str | Path, device: str | torch.device = "cpu", precision: str = "fp32") -> DescriptorModel:
        """Load a cyclecorr model: a ``model.safetensors``, a training run folder holding one, or a
        training ``.ckpt`` (``cyclecorr.models.load_any``)."""
        return cls(load_any(path, map_location="cpu"), device, precision)

    @property
    def stride(self) -> int:
        return self.net.stride

    @property
    def temperature(self) -> float:
        """The softmax temperature the network was trained with (stored in its model file;
        ``DEFAULT_TEMPERATURE`` 0.03 for a file that stores none): the matching distribution of
        :func:`track`, the viewer and the heatmaps uses it unless given another."""
        return float(getattr(self.net, "temperature", DEFAULT_TEMPERATURE))

    def matching_temperature(self, temperature: float | None = None) -> float:
        """``temperature`` checked (a positive number), or the model's own when None."""
        return self.temperature if temperature is None else _positive_number(temperature, "temperature")

    def _autocast(self):
        if self.precision == "fp32":
            return torch.autocast(self.device.type, enabled=False)
        return torch.autocast(self.device.type, dtype=PRECISIONS[self.precision])

    @torch.no_grad()
    def describe_coarse_with_size(self, images: Any) -> tuple[torch.Tensor, tuple[int, int]]:
        """Stride-8 unit descriptors ``(1, D, h, w)`` float32 of one image, and the image's size
        ``(H, W)`` in pixels (what upsampling the map back to the image needs)."""
        x = as_image_tensor(images).to(self.device)
        _check_size(x, self.stride)
        with self._autocast():
            desc = self.net(x)
        return desc.float(), tuple(x.shape[-2:])

    def describe_coarse(self, images: Any) -> tuple[torch.Tensor, tuple[int, int]]:
        """Deprecated name of :meth:`describe_coarse_with_size` (the same result). The evaluation
        describers' ``describe_coarse`` returns the stride as its second value, this one the image size."""
        import warnings

        warnings.warn("DescriptorModel.describe_coarse is deprecated: use describe_coarse_with_size "
                      "(same result: the stride-8 map and the image size (H, W))", DeprecationWarning, stacklevel=2)
        return self.describe_coarse_with_size(images)

    @torch.no_grad()
    def describe(self, images: Any, upsample: bool = True) -> torch.Tensor:
        """Unit descriptors at input resolution ``(B, D, H, W)`` float32 (or stride 8 with ``upsample=False``).

        ``images``: one image (any supported type) or a ``(B, 3, H, W)`` tensor."""
        if isinstance(images, torch.Tensor) and images.ndim == 4 and images.shape[0] != 1:
            if images.shape[0] == 0:
                raise ValueError(f"images: the batch is empty (shape {tuple(images.shape)}); pass at least one image")
            if images.shape[1] != 3:
                raise ValueError(f"images: expected a (B, 3, H, W) batch, got {tuple(images.shape)}")
            x = torch.cat([as_image_tensor(img, f"images[{i}]") for i, img in enumerate(images)])
        else:
            x = as_image_tensor(images, "images")
        _check_size(x, self.stride, "images")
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


def reference_descriptors(coarse: torch.Tensor, points: torch.Tensor, stride: int) -> torch.Tensor:
    """Unit descriptors ``(B, N, D)`` at ``points (B, N, 2)`` (pixels) of a stride-``stride`` map
    ``coarse (B, D, h, w)``: bilinear sampling of the coarse map, equal to the upsampled map's value."""
    return sample_descriptors(coarse, points.to(coarse.device), stride=stride)


@torch.no_grad()
def match_queries(queries: torch.Tensor, coarse: torch.Tensor, size: tuple[int, int], stride: int,
                  temperature: float = DEFAULT_TEMPERATURE) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All ``queries (B, N, D)`` matched in one target at once: ``best (B, N, 2)`` the nearest
    neighbour over the full-resolution descriptor image (exact, without building it), ``variance
    (B, N)`` the summed variance of the softmax distribution on the stride-8 map (pixels^2, the
    confidence) and ``score (B, N)`` the best match's cosine similarity. ``track`` is this per target."""
    best, score = argmax_match_coarse_to_fine(queries, coarse, size, stride)
    dist = match_distribution(queries, coarse, stride=stride, temperature=temperature)
    return best, dist.var.sum(-1), score


def track(
    model: DescriptorModel,
    reference_image: Any,
    reference_points: Sequence[Sequence[float]] | np.ndarray | torch.Tensor,
    target_images: Sequence[Any],
    temperature: float | None = None,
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
        temperature: softmax temperature for the confidence; None (the default): the one the
            model was trained with (``model.temperature``, 0.03 for older model files).
        max_variance: points with a larger variance are flagged ``found=False``.
    """
    temperature = model.matching_temperature(temperature)
    if max_variance is not None:
        max_variance = _positive_number(max_variance, "max_variance", allow_zero=True)
    ref = as_image_tensor(reference_image, "reference_image")
    _check_size(ref, model.stride, "reference_image")
    target_images = check_image_list(target_images, "target_images")
    pts = check_points(reference_points, tuple(ref.shape[-2:]), "reference_points")
    pts = pts.to(model.device).unsqueeze(0)
    ref_coarse, _ = model.describe_coarse_with_size(ref)
    # Bilinear sampling of the stride-8 map equals the upsampled map's value at the point.
    queries = reference_descriptors(ref_coarse, pts, model.stride)
    results = []
    for i, target in enumerate(target_images):  # one forward per target image, never per point
        tgt = as_image_tensor(target, f"target_images[{i}]")
        _check_size(tgt, model.stride, f"target_images[{i}]")
        coarse, size = model.describe_coarse_with_size(tgt)
        best, variance, score = match_queries(queries, coarse, size, model.stride, temperature)
        results.append((best[0], variance[0], score[0]))
    if not results:
        empty = torch.zeros(0, pts.shape[1])
        return TrackResult(torch.zeros(0, pts.shape[1], 2), empty, empty, empty.bool())
    points, variance, score = (torch.stack(t).cpu() for t in zip(*results))
    found = variance <= max_variance if max_variance is not None else torch.ones_like(variance, dtype=torch.bool)
    return TrackResult(points, variance, score, found)
