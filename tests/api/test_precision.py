"""``DescriptorModel(precision=...)``: fp16 / bf16 outputs are float32 unit vectors close to fp32's,
on every available device (the ``device`` fixture); a precision a device cannot run is a clear error."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from cyclecorr.api import DescriptorModel, check_precision, track
from cyclecorr.models import create_model

# Largest absolute difference of descriptor components to fp32 (unit vectors, D = 64) and the
# smallest mean cosine similarity, measured with margin on CPU (fp16 ~2e-3, bf16 ~2e-2).
TOLERANCE = {"fp16": 2e-2, "bf16": 8e-2}


@pytest.fixture(scope="module")
def net():
    return create_model("efficientnet_lite0", pretrained=True).eval()


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    from PIL import Image
    from skimage import data as skdata

    return np.asarray(Image.fromarray(skdata.astronaut()).resize((96, 72)))


@pytest.fixture(params=["fp16", "bf16"])
def precision(request) -> str:
    return request.param


def test_reduced_precision_is_close_to_fp32(net, photo, precision, device):
    reference = DescriptorModel(net, device, "fp32")
    expected = reference.describe(photo)
    model = DescriptorModel(net, device, precision)
    got = model.describe(photo)
    assert got.dtype == torch.float32 and got.shape == expected.shape == (1, 64, 72, 96)
    assert torch.allclose(got.norm(dim=1), torch.ones(()), atol=1e-4)  # normalised in float32
    diff = (got - expected).abs().max().item()
    cosine = (got * expected).sum(1).mean().item()
    print(f"{precision} on {device}: max abs diff {diff:.2e}, mean cosine {cosine:.5f}")
    assert diff < TOLERANCE[precision] and cosine > 0.995
    coarse, size = model.describe_coarse_with_size(photo)
    assert coarse.dtype == torch.float32 and size == (72, 96)

    points = [[20.0, 15.0], [50.0, 40.0], [80.0, 60.0]]
    a = track(reference, photo, points, [photo])
    b = track(model, photo, points, [photo])
    assert b.points.dtype == b.variance.dtype == torch.float32
    # the same image: both find the points themselves
    assert torch.allclose(b.points, a.points, atol=1.0)


def test_unknown_precision():
    with pytest.raises(ValueError, match="precision must be fp32, fp16 or bf16"):
        check_precision("int8", "cpu")


def test_unsupported_precision_is_an_error(net, monkeypatch):
    """torch disables autocast with a warning for a dtype a device cannot run: an error instead of
    silently computing in float32."""
    real = torch.autocast

    class WarningAutocast(real):
        def __init__(self, device_type, dtype=None, enabled=True, cache_enabled=None):
            if enabled and dtype == torch.float16:
                warnings.warn("In CPU autocast, but the target dtype is not supported. Disabling autocast.", stacklevel=1)
                enabled = False
            super().__init__(device_type, dtype=dtype, enabled=enabled)

    monkeypatch.setattr(torch, "autocast", WarningAutocast)
    with pytest.raises(ValueError, match="precision fp16 is not supported on cpu .*use fp32 or bf16"):
        DescriptorModel(net, "cpu", "fp16")
    DescriptorModel(net, "cpu", "bf16")  # still fine
