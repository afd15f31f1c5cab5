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
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

EXPORT_FORMAT = "cyclecorr-descriptor-export"
INPUT_NAME = "images"
OUTPUT_NAME = "descriptors"


class _Describer(nn.Module):
    """``images -> model.describe(images, upsample)`` as a plain module (the export's entry point)."""

    def __init__(self, model: nn.Module, upsample: bool) -> None:
        super().__init__()
        self.model = model
        self.upsample = upsample

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model.describe(images, upsample=self.upsample)


def _prepare(model: nn.Module, upsample: bool, image_size: tuple[int, int], batch: int):
    """An eval-mode copy wrapped for export (the caller's model keeps its mode), and an example input."""
    if not hasattr(model, "describe") or not isinstance(getattr(model, "config", None), dict):
        raise TypeError(f"export: expected a DescriptorNet, got {type(model).__name__}")
    h, w = (int(s) for s in image_size)
    if h < 1 or w < 1 or batch < 1:
        raise ValueError(f"export: bad example size batch={batch}, image_size={image_size}")
    device = next(model.parameters()).device
    wrapper = _Describer(copy.deepcopy(model), upsample).eval()
    example = torch.rand(batch, 3, h, w, device=device)
    return wrapper, example


def _info(model: nn.Module, upsample: bool) -> dict[str, Any]:
    from cyclecorr import __version__

    return {
        "format": EXPORT_FORMAT,
        "cyclecorr_version": __version__,
        "config": model.config,
        "stride": int(model.stride),
        "upsample": bool(upsample),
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
) -> Path:
    """Write ``model`` as an ONNX graph ``images -> descriptors``.

    Args:
        model: a ``DescriptorNet``.
        path: output ``.onnx`` file.
        dynamic: free batch size and image size; otherwise fixed to ``(1, 3, *image_size)``.
        upsample: export ``describe(images)`` at input resolution instead of the stride-8 map.
        image_size: ``(H, W)`` of the example input used for tracing.
        opset: ONNX opset version.

    Uses PyTorch's TorchScript-based ONNX exporter (``dynamo=False``), which needs no extra
    package; the ``onnx`` package, when installed, adds the config to ``metadata_props``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper, example = _prepare(model, upsample, image_size, batch=1)
    axes = {INPUT_NAME: {0: "batch", 2: "height", 3: "width"},
            OUTPUT_NAME: {0: "batch", 2: "out_height", 3: "out_width"}} if dynamic else None
    with warnings.catch_warnings():
        # The legacy exporter announces its own deprecation; the graph it writes is checked by tests.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=FutureWarning)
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
    for key, value in _info(model, upsample).items():
        entry = graph.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value) if not isinstance(value, str) else value
    onnx.save(graph, str(path))
    return path


def export_torchscript(
    model: nn.Module, path: str | Path, upsample: bool = False, image_size: tuple[int, int] = (240, 320)
) -> Path:
    """Write ``model`` as a traced TorchScript module ``images -> descriptors`` (``torch.jit.load``).

    The configuration is stored as the extra file ``cyclecorr.json``::

        extra = {"cyclecorr.json": ""}
        net = torch.jit.load(path, _extra_files=extra)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper, example = _prepare(model, upsample, image_size, batch=1)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=FutureWarning)
        traced = torch.jit.trace(wrapper, (example,), check_trace=False)
        extra = {"cyclecorr.json": json.dumps(_info(model, upsample), sort_keys=True)}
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
    was_training = model.training
    model.eval()
    with torch.no_grad():
        expected = model.describe(images, upsample=upsample).float().cpu().numpy()
    model.train(was_training)
    got = session.run(None, {INPUT_NAME: images.float().cpu().numpy()})[0]
    if got.shape != expected.shape:
        raise ValueError(f"{path}: ONNX output shape {got.shape} differs from PyTorch's {expected.shape}")
    return float(abs(got - expected).max())


__all__ = ["export_onnx", "export_torchscript", "onnx_max_abs_diff"]
