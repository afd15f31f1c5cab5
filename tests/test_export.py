"""ONNX / TorchScript exports match the PyTorch model at sizes other than the traced one."""

from __future__ import annotations

import json
import warnings

import pytest
import torch

from cyclecorr.cli import main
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


def _parity_lines(out: str) -> list[tuple[int, int, float]]:
    import re

    found = re.findall(r"batch 2 at (\d+)x(\d+): max abs difference ([0-9.e+-]+)", out)
    return [(int(h), int(w), float(d)) for h, w, d in found]


def test_export_command_onnx_from_a_run_folder(tmp_path, small, capsys):
    ort = pytest.importorskip("onnxruntime")
    from cyclecorr.models import save_model

    run = tmp_path / "runs" / "small"
    save_model(small, run)
    assert main(["export", str(run), "--format", "onnx", "--size", "64x96"]) == 0
    out = capsys.readouterr().out
    assert (run / "model.onnx").is_file() and f"wrote {run / 'model.onnx'}" in out
    checks = _parity_lines(out)
    # dynamic image size: two sizes, neither the traced one, one not a multiple of 8
    assert len(checks) == 2 and len({(h, w) for h, w, _ in checks} | {(64, 96)}) == 3
    assert any(h % 8 or w % 8 for h, w, _ in checks)
    assert all(d < TOLERANCE for *_, d in checks), out
    assert "on scikit-image astronaut" in out
    # the file runs at yet another batch and size with onnxruntime alone
    session = ort.InferenceSession(str(run / "model.onnx"), providers=["CPUExecutionProvider"])
    (desc,) = session.run(None, {"images": torch.rand(3, 3, 50, 70).numpy()})
    assert desc.shape == (3, 16, 7, 9)


def test_export_command_torchscript_fp16_upsampled(tmp_path, small, capsys):
    from PIL import Image
    from skimage import data as skdata

    from cyclecorr.models import save_model

    path = save_model(small, tmp_path / "m" / "model.safetensors")
    Image.fromarray(skdata.coffee()).save(tmp_path / "coffee.png")
    out_file = tmp_path / "exported.pt"
    rc = main(["export", str(path), "--format", "torchscript", "--upsample", "--fp16", "--out", str(out_file),
               "--image", str(tmp_path / "coffee.png"), "--size", "48x64"])
    assert rc == 0
    out = capsys.readouterr().out
    checks = _parity_lines(out)
    assert len(checks) == 2 and "float16" in out and "coffee.png" in out
    assert all(d < 1e-2 for *_, d in checks), out  # float16 arithmetic against the float32 model
    extra = {"cyclecorr.json": ""}
    loaded = torch.jit.load(str(out_file), _extra_files=extra)
    assert json.loads(extra["cyclecorr.json"])["weights_dtype"] == "float16"
    with torch.no_grad(), torch.jit.optimized_execution(False):
        desc = loaded(torch.rand(1, 3, 40, 52))
    assert desc.dtype == torch.float32 and desc.shape == (1, 16, 40, 52)


def test_export_command_errors(tmp_path, capsys):
    assert main(["export", str(tmp_path / "none.safetensors"), "--format", "onnx"]) == 1
    assert "model not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["export", str(tmp_path), "--format", "tflite"])
