"""Export a descriptor model to ONNX or TorchScript for deployment without cyclecorr.

Both exports take images ``(B, 3, H, W)`` float RGB in ``[0, 1]`` (normalisation is inside the
graph) and return the unit descriptors ``(B, D, ceil(H/8), ceil(W/8))``, or ``(B, D, H, W)`` with
``upsample=True``. Batch size and image size stay free (``dynamic=True`` for ONNX).

The graphs are traced on one example input. That stays exact for other sizes because the model
does its size arithmetic with integer operations the tracer records, pads every input to a
multiple of its deepest stride (so TensorFlow-style "same" paddings are the same for every size)
and upsamples by fixed integer factors. The tests check this against PyTorch at several sizes.

The model configuration is stored with the export: ONNX ``metadata_props`` and the TorchScript
extra file ``cyclecorr.json``.
"""

from __future__ import annotations

import copy
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from cyclecorr.models.modes import eval_mode

EXPORT_FORMAT = "cyclecorr-descriptor-export"
INPUT_NAME = "images"
OUTPUT_NAME = "descriptors"


class _Describer(nn.Module):
    """``images -> model.describe(images, upsample)`` as a plain module (the export's entry point).

    With ``half=True`` the weights are float16: the float32 input is cast to float16 inside the
    graph and the descriptors back to float32, so callers see the same interface."""

    def __init__(self, model: nn.Module, upsample: bool, half: bool = False) -> None:
        super().__init__()
        self.model = model.half() if half else model
        self.upsample = upsample
        self.half = half

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if self.half:
            return self.model.describe(images.half(), upsample=self.upsample).float()
        return self.model.describe(images, upsample=self.upsample)


def _prepare(model: nn.Module, upsample: bool, image_size: tuple[int, int], batch: int, half: bool = False):
    """An eval-mode copy wrapped for export (the caller's model keeps its mode), and an example input."""
    if not hasattr(model, "describe") or not isinstance(getattr(model, "config", None), dict):
        raise TypeError(f"export: expected a DescriptorNet, got {type(model).__name__}")
    h, w = (int(s) for s in image_size)
    if h < 1 or w < 1 or batch < 1:
        raise ValueError(f"export: bad example size batch={batch}, image_size={image_size}")
    device = next(model.parameters()).device
    wrapper = _Describer(copy.deepcopy(model), upsample, half).eval()
    example = torch.rand(batch, 3, h, w, device=device)
    return wrapper, example


def _info(model: nn.Module, upsample: bool, half: bool = False) -> dict[str, Any]:
    from cyclecorr import __version__

    return {
        "format": EXPORT_FORMAT,
        "cyclecorr_version": __version__,
        "config": model.config,
        "stride": int(model.stride),
        "upsample": bool(upsample),
        "weights_dtype": "float16" if half else "float32",
        "input": f"{INPUT_NAME}: (B, 3, H, W) float32 RGB in [0, 1], not normalised",
        "output": f"{OUTPUT_NAME}: " + ("(B, D, H, W)" if upsample else "(B, D, ceil(H/8), ceil(W/8))")
        + " L2-normalised along D",
    }


def export_onnx(
    model: nn.Module,
    path: str | Path,
    dynamic: bool = True,
    upsample: bool = False,
    image_size: tuple[int, int] = (240, 320),
    opset: int = 17,
    half: bool = False,
) -> Path:
    """Write ``model`` as an ONNX graph ``images -> descriptors``.

    Args:
        model: a ``DescriptorNet``.
        path: output ``.onnx`` file.
        dynamic: free batch size and image size; otherwise fixed to ``(1, 3, *image_size)``.
        upsample: export ``describe(images)`` at input resolution instead of the stride-8 map.
        image_size: ``(H, W)`` of the example input used for tracing.
        opset: ONNX opset version.
        half: float16 weights and arithmetic (input and output stay float32); for GPU runtimes.

    Uses PyTorch's TorchScript-based ONNX exporter (``dynamo=False``), which needs no extra
    package; the ``onnx`` package, when installed, adds the config to ``metadata_props``.
    """
    # Why not the current exporter (torch.onnx.export(..., dynamo=True), torch 2.14.1, onnxscript
    # 0.7.2), measured on EfficientNet-Lite0: with dynamic batch / height / width it took about
    # 250 s on a 2-core CPU (the legacy exporter: a few seconds), and the graph it wrote failed
    # in onnxruntime at any size other than the example one (a Concat of the "same"-padding
    # branch had its sizes specialised: "Non concat axis dimensions must match"). The legacy
    # exporter's graph is exact at every size the tests try, so it stays until that works.
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper, example = _prepare(model, upsample, image_size, batch=1, half=half)
    axes = {INPUT_NAME: {0: "batch", 2: "height", 3: "width"},
            OUTPUT_NAME: {0: "batch", 2: "out_height", 3: "out_width"}} if dynamic else None
    with warnings.catch_warnings():
        # The legacy exporter announces its own deprecation; the graph it writes is checked by tests.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=FutureWarning)
        warnings.filterwarnings("ignore", category=UserWarning)
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        torch.onnx.export(
            wrapper, (example,), str(path), dynamo=False, input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME], dynamic_axes=axes, opset_version=opset,
        )
    try:
        import onnx
    except ImportError:
        return path
    graph = onnx.load(str(path))
    for key, value in _info(model, upsample, half).items():
        entry = graph.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value) if not isinstance(value, str) else value
    onnx.save(graph, str(path))
    return path


def export_torchscript(
    model: nn.Module, path: str | Path, upsample: bool = False, image_size: tuple[int, int] = (240, 320),
    half: bool = False,
) -> Path:
    """Write ``model`` as a traced TorchScript module ``images -> descriptors`` (``torch.jit.load``).

    ``half``: float16 weights and arithmetic inside (input and output stay float32).

    The configuration is stored as the extra file ``cyclecorr.json``::

        extra = {"cyclecorr.json": ""}
        net = torch.jit.load(path, _extra_files=extra)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper, example = _prepare(model, upsample, image_size, batch=1, half=half)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=FutureWarning)
        traced = torch.jit.trace(wrapper, (example,), check_trace=False)
        extra = {"cyclecorr.json": json.dumps(_info(model, upsample, half), sort_keys=True)}
        torch.jit.save(traced, str(path), _extra_files=extra)
    return path


def onnx_max_abs_diff(model: nn.Module, path: str | Path, images: torch.Tensor, upsample: bool = False) -> float:
    """Largest absolute difference between ``onnxruntime`` on ``path`` and ``model`` on ``images``.

    Needs ``onnxruntime`` (``pip install onnxruntime``).
    """
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise RuntimeError("onnx_max_abs_diff needs onnxruntime: pip install onnxruntime") from e
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    with eval_mode(model), torch.no_grad():
        expected = model.describe(images, upsample=upsample).float().cpu().numpy()
    got = session.run(None, {INPUT_NAME: images.float().cpu().numpy()})[0]
    if got.shape != expected.shape:
        raise ValueError(f"{path}: ONNX output shape {got.shape} differs from PyTorch's {expected.shape}")
    return float(abs(got - expected).max())


def torchscript_max_abs_diff(model: nn.Module, path: str | Path, images: torch.Tensor, upsample: bool = False) -> float:
    """Largest absolute difference between the TorchScript file ``path`` and ``model`` on ``images``."""
    traced = torch.jit.load(str(path), map_location="cpu")
    # Unoptimised execution: the profiling executor would re-specialise the graph for every new
    # size (slow on CPU); the traced graph itself is what is checked.
    with eval_mode(model), torch.no_grad(), torch.jit.optimized_execution(False):
        expected = model.describe(images, upsample=upsample).float().cpu()
        got = traced(images.float().cpu()).float()
    if got.shape != expected.shape:
        raise ValueError(f"{path}: TorchScript output shape {tuple(got.shape)} differs from PyTorch's {tuple(expected.shape)}")
    return float((got - expected).abs().max())


FORMATS = {"onnx": ".onnx", "torchscript": ".pt"}


@dataclass
class ExportCheck:
    """The parity check of one export: ``sizes`` ``[(B, H, W), ...]`` tried, the largest absolute
    difference to PyTorch at each (``diffs``) and over all (``max_abs_diff``)."""

    path: Path
    format: str
    sizes: list[tuple[int, int, int]]
    diffs: list[float]

    @property
    def max_abs_diff(self) -> float:
        return max(self.diffs)


def check_sizes(image_size: tuple[int, int]) -> list[tuple[int, int]]:
    """Two image sizes that differ from each other and from the traced ``image_size`` in both
    sides, one of them not a multiple of 8: what a dynamic-size export is checked at."""
    h, w = image_size
    return [(max(16, h // 2 + 5), max(16, w // 2 + 3)), (h + 16, w + 24)]


def export_and_check(
    model: nn.Module,
    path: str | Path,
    format: str = "onnx",
    image: torch.Tensor | None = None,
    upsample: bool = False,
    half: bool = False,
    image_size: tuple[int, int] = (240, 320),
) -> ExportCheck:
    """Export ``model`` (``format`` ``onnx`` or ``torchscript``) and compare it with PyTorch on
    a real image at two sizes other than the traced one, batch 2 (dynamic batch and image size).

    Args:
        model: a ``DescriptorNet``.
        path: the output file.
        image: ``(1, 3, H, W)`` float RGB in ``[0, 1]``; resized (bilinear) to the check sizes.
            Default: a random image (use a photo: the parity of random noise says less).
        upsample, half, image_size: see :func:`export_onnx`.

    The reference is the float32 model, so with ``half=True`` the differences are those of
    float16 arithmetic (about 1e-3), not exporter errors.
    """
    import torch.nn.functional as F

    if format not in FORMATS:
        raise ValueError(f"unknown export format {format!r}; choose one of {sorted(FORMATS)}")
    if image is None:
        image = torch.rand(1, 3, *image_size)
    if image.ndim != 4 or image.shape[:2] != (1, 3):
        raise ValueError(f"export check image: expected (1, 3, H, W), got {tuple(image.shape)}")
    if format == "onnx":
        path = export_onnx(model, path, upsample=upsample, image_size=image_size, half=half)
        measure = onnx_max_abs_diff
    else:
        path = export_torchscript(model, path, upsample=upsample, image_size=image_size, half=half)
        measure = torchscript_max_abs_diff
    model = model.float().cpu()
    sizes, diffs = [], []
    for h, w in check_sizes(image_size):
        resized = F.interpolate(image.float().cpu(), size=(h, w), mode="bilinear", align_corners=False).clamp(0, 1)
        batch = torch.cat([resized, resized.flip(-1)])  # two different images: batch 2
        diffs.append(measure(model, path, batch, upsample=upsample))
        sizes.append((2, h, w))
    return ExportCheck(Path(path), format, sizes, diffs)


__all__ = [
    "ExportCheck", "check_sizes", "export_and_check", "export_onnx", "export_torchscript", "onnx_max_abs_diff", "sample_photo",
    "torchscript_max_abs_diff",
]


def sample_photo() -> tuple[torch.Tensor, str]:
    """A real photo ``(1, 3, H, W)`` in ``[0, 1]`` for parity checks, and where it came from:
    scikit-image's ``astronaut`` when scikit-image is installed, else a smooth random image."""
    try:
        from skimage import data as skdata

        photo = skdata.astronaut()
        return torch.from_numpy(photo[..., :3].copy()).permute(2, 0, 1)[None].float() / 255.0, "scikit-image astronaut"
    except Exception:  # noqa: BLE001 - scikit-image missing or its sample unavailable
        generator = torch.Generator().manual_seed(0)
        noise = torch.rand(1, 3, 30, 40, generator=generator)
        smooth = torch.nn.functional.interpolate(noise, size=(240, 320), mode="bicubic", align_corners=False)
        return smooth.clamp(0, 1), "a smooth random image (install scikit-image for a photo)"
