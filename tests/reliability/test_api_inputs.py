"""The Python API (``cyclecorr.api``) on inputs a caller can easily pass by mistake: points that
carry gradients, NaN settings, 16-bit PIL images, an empty batch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image


@pytest.fixture(scope="module")
def model(hostile):
    from cyclecorr.api import DescriptorModel

    return DescriptorModel.load(hostile["model"])


@pytest.fixture(scope="module")
def image():
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (32, 40, 3), dtype=np.uint8)


def test_points_that_require_grad_are_read(model, image):
    from cyclecorr.api import track

    points = torch.tensor([[10.0, 12.0], [20.0, 8.0]], requires_grad=True)
    plain = track(model, image, points.detach().clone(), [image])
    res = track(model, image, points, [image])
    assert torch.equal(res.points, plain.points) and points.grad is None


@pytest.mark.parametrize("setting, value", [
    ("temperature", math.nan), ("temperature", math.inf), ("temperature", 0.0), ("temperature", -1.0),
    ("temperature", torch.tensor(float("nan"))), ("max_variance", math.nan), ("max_variance", -1.0),
    ("max_variance", np.float32("nan")),
])
def test_nan_and_out_of_range_settings_are_refused(model, image, setting, value):
    from cyclecorr.api import track

    with pytest.raises(ValueError, match=f"{setting}: .* is out of range; must be a finite number"):
        track(model, image, [[10.0, 10.0]], [image], **{setting: value})


def test_a_16_bit_pil_image_is_scaled_like_a_uint16_array():
    from cyclecorr.api import as_image_tensor

    gray = (np.arange(32 * 40, dtype=np.uint32).reshape(32, 40) * 50).astype(np.uint16)
    pil = Image.fromarray(gray)
    assert pil.mode.startswith("I;16")
    from_pil, from_array = as_image_tensor(pil), as_image_tensor(gray)
    assert torch.allclose(from_pil, from_array) and float(from_pil.max()) < 1.0  # not clipped to white
    wide = Image.fromarray(gray.astype(np.int32))  # mode "I"
    assert wide.mode == "I" and torch.allclose(as_image_tensor(wide), from_array)
    with pytest.raises(ValueError, match="outside 0-65535"):
        as_image_tensor(Image.fromarray(np.full((32, 40), 70000, np.int32)))


def test_an_empty_batch_is_a_clear_error(model):
    with pytest.raises(ValueError, match=r"images: the batch is empty \(shape \(0, 3, 32, 40\)\)"):
        model.describe(torch.zeros(0, 3, 32, 40))
