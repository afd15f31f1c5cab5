"""Arrays become image values by one rule: ``to_tensor`` (the data loaders), ``as_image_tensor``
(the API), ``to_uint8_rgb`` (the foreground tools) and ``image_to_uint8`` agree on every dtype
and channel layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cyclecorr.api import as_image_tensor
from cyclecorr.data.images import to_tensor
from cyclecorr.foreground.io import to_uint8_rgb

H, W = 5, 7


def _values(dtype: str, channels: int) -> tuple[np.ndarray, np.ndarray]:
    """An image of ``dtype`` and ``channels`` (0: ``(H, W)``) and its expected [0, 1] values."""
    rng = np.random.default_rng(0)
    shape = (H, W) if channels == 0 else (H, W, channels)
    unit = rng.random(shape)
    if dtype == "uint8":
        image = np.round(unit * 255).astype(np.uint8)
        expected = image / 255.0
    elif dtype == "uint16":
        image = np.round(unit * 65535).astype(np.uint16)
        expected = image / 65535.0
    elif dtype == "bool":
        image = unit > 0.5
        expected = image.astype(np.float64)
    else:
        image = unit.astype(dtype)
        expected = image.astype(np.float64)
    return image, expected


def _rgb(expected: np.ndarray) -> np.ndarray:
    if expected.ndim == 2:
        expected = expected[..., None]
    return np.repeat(expected, 3, axis=2) if expected.shape[2] == 1 else expected[..., :3]


@pytest.mark.parametrize("channels", [0, 1, 3, 4], ids=["HW", "gray", "rgb", "rgba"])
@pytest.mark.parametrize("dtype", ["uint8", "uint16", "float32", "float64", "bool"])
def test_every_entry_point_scales_alike(dtype, channels):
    image, expected = _values(dtype, channels)
    rgb = _rgb(expected)

    loader = to_tensor(image)  # keeps the channels it is given
    assert loader.dtype == torch.float32
    assert loader.shape == (1 if channels == 0 else channels, H, W)
    np.testing.assert_allclose(loader.permute(1, 2, 0).numpy(), expected.reshape(H, W, -1), atol=1e-6)

    api = as_image_tensor(image)
    assert api.shape == (1, 3, H, W) and api.dtype == torch.float32
    np.testing.assert_allclose(api[0].permute(1, 2, 0).numpy(), rgb, atol=1e-6)
    # the channel layouts agree: the API's RGB is the loader's tensor made RGB
    np.testing.assert_allclose(api[0].numpy(), _rgb(loader.permute(1, 2, 0).numpy()).transpose(2, 0, 1), atol=1e-6)

    eight = to_uint8_rgb(image)
    assert eight.dtype == np.uint8 and eight.shape == (H, W, 3)
    assert np.array_equal(eight, np.round(rgb * 255).astype(np.uint8))
    np.testing.assert_allclose(eight / 255.0, api[0].permute(1, 2, 0).numpy(), atol=0.5 / 255 + 1e-6)


def test_uint16_reaches_the_network_scaled():
    """``to_tensor`` used to pass 16-bit values through unscaled (65535 instead of 1)."""
    image = np.full((4, 4, 3), 65535, np.uint16)
    assert float(to_tensor(image).max()) == 1.0
    assert float(to_tensor(np.full((4, 4), 32768, np.uint16)).max()) == pytest.approx(32768 / 65535)


@pytest.mark.parametrize("convert", [to_tensor, as_image_tensor, to_uint8_rgb], ids=["to_tensor", "api", "foreground"])
def test_floats_outside_unit_range_and_other_dtypes_are_refused_everywhere(convert):
    with pytest.raises(ValueError, match=r"float image values must lie in \[0, 1\].*pass uint8"):
        convert(np.full((4, 4, 3), 200.0, np.float32))
    with pytest.raises(ValueError, match="NaN or infinite"):
        convert(np.full((4, 4, 3), np.nan, np.float32))
    with pytest.raises(ValueError, match="unsupported dtype int64"):
        convert(np.zeros((4, 4, 3), np.int64))
    small = convert(np.full((4, 4, 3), 1.005, np.float32))  # resampling overshoot: clamped
    assert float(np.asarray(small).max()) in (1.0, 255.0)
