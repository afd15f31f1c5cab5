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
