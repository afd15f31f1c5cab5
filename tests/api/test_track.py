import numpy as np
import pytest
import torch
from PIL import Image

from cyclecorr.api import DescriptorModel, as_image_tensor, track
from cyclecorr.models import create_model


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return DescriptorModel(create_model("efficientnet_lite0", pretrained=True))


def photo(name="astronaut", size=(128, 160)):
    from skimage import data

    return np.asarray(Image.fromarray(getattr(data, name)()).resize((size[1], size[0])))


def test_track_on_identical_image_finds_points_with_low_variance(model):
    img = photo()
    pts = [[40.0, 30.0], [100.0, 64.0], [130.0, 100.0]]
    res = track(model, img, pts, [img, Image.fromarray(img)], max_variance=1e9)
    assert res.points.shape == (2, 3, 2) and res.variance.shape == (2, 3)
    assert torch.allclose(res.points[0], torch.tensor(pts), atol=1.0)
    assert torch.equal(res.points[0], res.points[1])  # numpy and PIL inputs agree
    assert res.found.all()


def test_track_on_shifted_image_follows_the_shift(model):
    img = photo(size=(160, 200))
    shifted = np.roll(img, shift=(8, 16), axis=(0, 1))
    pts = np.array([[60.0, 50.0], [120.0, 80.0], [90.0, 110.0]])
    res = track(model, img, pts, [shifted])
    err = (res.points[0] - torch.tensor(pts + [16, 8], dtype=torch.float32)).norm(dim=-1)
    assert err.max() < 4.0


def test_variance_threshold_flags_points(model):
    img = photo()
    other = photo("coffee")
    res = track(model, img, [[64.0, 64.0]], [img, other])
    thr = float(res.variance.mean())
    flagged = track(model, img, [[64.0, 64.0]], [img, other], max_variance=thr)
    assert torch.equal(flagged.found, res.variance <= thr)


def test_bad_inputs(model):
    img = photo()
    with pytest.raises(ValueError, match="outside"):
        track(model, img, [[500.0, 10.0]], [img])
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        track(model, img, [1.0, 2.0, 3.0], [img])
    with pytest.raises(ValueError, match="target_images\\[0\\]"):
        track(model, img, [[5.0, 5.0]], [np.zeros((10, 10, 5), np.uint8)])
    with pytest.raises(TypeError):
        as_image_tensor("not an image")
    assert as_image_tensor(torch.rand(3, 8, 8)).shape == (1, 3, 8, 8)


def test_points_must_be_finite_and_inside(model):
    img = photo()
    for bad in ([[float("nan"), 5.0]], [[5.0, float("inf")]]):
        with pytest.raises(ValueError, match="NaN or infinite coordinates"):
            track(model, img, bad, [img])
    with pytest.raises(ValueError, match=r"outside the 160x128 image .*x in \[-0.5, 159.5\]"):
        track(model, img, [[-1.0, 5.0]], [img])
    with pytest.raises(ValueError, match="expected \\(N, 2\\) numbers"):
        track(model, img, [["a", "b"]], [img])


def test_a_single_target_array_is_refused(model):
    img = photo()
    for single in (img, torch.rand(3, 64, 64), Image.fromarray(img)):
        with pytest.raises(TypeError, match="target_images: expected a list of images.*wrap it"):
            track(model, img, [[5.0, 5.0]], single)
    assert track(model, img, [[5.0, 5.0]], (img,)).points.shape == (1, 1, 2)  # any sequence


def test_float_images_outside_unit_range_and_non_finite_images_are_refused():
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\], got \[255, 255\]; values up to 255: pass uint8"):
        as_image_tensor(np.full((8, 8, 3), 255.0, np.float32))
    with pytest.raises(ValueError, match="must lie in"):
        as_image_tensor(-torch.ones(3, 8, 8))
    with pytest.raises(ValueError, match="only NaN or infinite values"):
        as_image_tensor(np.full((8, 8, 3), np.nan, np.float32))
    partial = torch.rand(3, 8, 8)
    partial[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="1 NaN or infinite value"):
        as_image_tensor(partial, "target_images[2]")
    with pytest.raises(ValueError, match="unsupported tensor dtype"):
        as_image_tensor(torch.ones(3, 8, 8, dtype=torch.int64))
    # uint8 is 0-255; a small resampling overshoot is clamped
    assert as_image_tensor(np.full((8, 8, 3), 255, np.uint8)).max() == 1.0
    assert as_image_tensor(torch.full((3, 8, 8), 1.005)).max() == 1.0


def test_half_and_double_inputs_are_converted_to_float32(model):
    img = torch.rand(3, 32, 40, dtype=torch.float64)
    hwc = img.permute(1, 2, 0).numpy()
    for t in (img, img.half(), hwc, hwc.astype(np.float16)):
        x = as_image_tensor(t)
        assert x.dtype == torch.float32 and x.shape == (1, 3, 32, 40)
    ref = model.describe(img.float())
    assert torch.allclose(model.describe(img), ref, atol=1e-5)
    assert torch.allclose(model.describe(img.half()), ref, atol=0.05)


def test_images_smaller_than_one_cell_are_refused(model):
    with pytest.raises(ValueError, match=r"reference_image: 7x20 pixels is smaller than one descriptor cell \(8x8"):
        track(model, np.zeros((20, 7, 3), np.uint8), [[1.0, 1.0]], [photo()])
    with pytest.raises(ValueError, match=r"target_images\[0\]: 4x4 pixels"):
        track(model, photo(), [[1.0, 1.0]], [np.zeros((4, 4, 3), np.uint8)])
    with pytest.raises(ValueError, match="smaller than one descriptor cell"):
        model.describe(torch.rand(2, 3, 4, 64))


def test_describe_coarse_with_size_returns_the_image_size_and_the_old_name_warns(model):
    img = photo(size=(100, 130))
    coarse, size = model.describe_coarse_with_size(img)
    assert size == (100, 130) and coarse.shape[-2:] == (13, 17)  # ceil(H/8), ceil(W/8)
    with pytest.warns(DeprecationWarning, match="describe_coarse_with_size"):
        old, old_size = model.describe_coarse(img)
    assert old_size == size and torch.equal(old, coarse)
