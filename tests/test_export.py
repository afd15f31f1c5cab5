"""ONNX / TorchScript exports match the PyTorch model at sizes other than the traced one."""

from __future__ import annotations

import json
import warnings

import pytest
import torch

from cyclecorr.export import export_onnx, export_torchscript, onnx_max_abs_diff
from cyclecorr.models import create_model

# Traced at 64x96; checked there and at sizes that are not multiples of 8 or 32, batch 2.
SIZES = [(64, 96), (37, 50)]
TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def lite0():
    return create_model("efficientnet_lite0", pretrained=True).eval()


@pytest.fixture(scope="module")
def small():
    torch.manual_seed(0)
    return create_model("timm:mobilenetv3_small_050", dim=16, pretrained=False).eval()


def test_onnx_parity_default_model(tmp_path, lite0):
    pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")
    path = export_onnx(lite0, tmp_path / "lite0.onnx", image_size=(64, 96))
    torch.manual_seed(1)
    for h, w in SIZES:
        diff = onnx_max_abs_diff(lite0, path, torch.rand(2, 3, h, w))
        print(f"onnx efficientnet_lite0 {h}x{w}: max abs diff {diff:.2e}")
        assert diff < TOLERANCE, (h, w, diff)
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert json.loads(meta["config"]) == lite0.config
    assert meta["upsample"] == "false" and meta["stride"] == "8"
    assert not lite0.training  # exporting must not change the caller's model


def test_onnx_parity_upsampled_and_static(tmp_path, small):
    pytest.importorskip("onnxruntime")
    path = export_onnx(small, tmp_path / "small_dense.onnx", upsample=True, image_size=(64, 96))
    torch.manual_seed(2)
    for h, w in SIZES:
        diff = onnx_max_abs_diff(small, path, torch.rand(2, 3, h, w), upsample=True)
        print(f"onnx mobilenetv3_small_050 dense {h}x{w}: max abs diff {diff:.2e}")
        assert diff < TOLERANCE, (h, w, diff)

    fixed = export_onnx(small, tmp_path / "small_fixed.onnx", dynamic=False, image_size=(40, 56))
    assert onnx_max_abs_diff(small, fixed, torch.rand(1, 3, 40, 56)) < TOLERANCE
    import onnxruntime

    with pytest.raises(onnxruntime.capi.onnxruntime_pybind11_state.InvalidArgument):
        onnx_max_abs_diff(small, fixed, torch.rand(1, 3, 64, 96))


def test_torchscript_parity(tmp_path, lite0, small):
    for name, model, upsample in [("lite0", lite0, True), ("small", small, False)]:
        path = export_torchscript(model, tmp_path / f"{name}.pt", upsample=upsample, image_size=(64, 96))
        extra = {"cyclecorr.json": ""}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            loaded = torch.jit.load(str(path), _extra_files=extra)
        info = json.loads(extra["cyclecorr.json"])
        assert info["config"] == model.config and info["upsample"] is upsample
        torch.manual_seed(3)
        for h, w in SIZES:
            images = torch.rand(2, 3, h, w)
            # Unoptimised execution: the profiling executor would re-specialise for every new size,
            # which is slow on CPU and not what is being tested (the traced graph is).
            with torch.no_grad(), torch.jit.optimized_execution(False):
                diff = (loaded(images) - model.describe(images, upsample=upsample)).abs().max().item()
            print(f"torchscript {name} {h}x{w}: max abs diff {diff:.2e}")
            assert diff < TOLERANCE, (name, h, w, diff)


def test_export_rejects_other_modules(tmp_path):
    with pytest.raises(TypeError, match="expected a DescriptorNet"):
        export_torchscript(torch.nn.Conv2d(3, 4, 1), tmp_path / "conv.pt")
