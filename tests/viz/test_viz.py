import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from cyclecorr.api import DescriptorModel
from cyclecorr.cli import main
from cyclecorr.models import create_model, save_model
from cyclecorr.viz.heatmap import confidence_map, matching_heatmaps, plot_matching_heatmaps
from cyclecorr.viz.pca import fit_pca


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return DescriptorModel(create_model("efficientnet_lite0", pretrained=True))


def photo(name, size=(96, 128)):
    from skimage import data

    return np.asarray(Image.fromarray(getattr(data, name)()).resize((size[1], size[0])))


def test_pca_colours_are_consistent_across_images():
    g = torch.Generator().manual_seed(0)
    a = F.normalize(torch.randn(16, 10, 12, generator=g), dim=0)
    b = a.flip(-1)  # the same descriptors at other places
    pca = fit_pca([a, b])
    rgb_a, rgb_b = pca.to_rgb(a), pca.to_rgb(b)
    assert rgb_a.shape == (10, 12, 3) and rgb_a.dtype == np.uint8
    assert np.array_equal(rgb_a[:, ::-1], rgb_b)
    assert rgb_a.std() > 10  # not a flat image


def test_pca_finds_the_dominant_directions():
    g = torch.Generator().manual_seed(1)
    coeffs = torch.randn(3, 50, generator=g) * torch.tensor([5.0, 3.0, 1.0])[:, None]
    basis = torch.linalg.qr(torch.randn(8, 3, generator=g))[0]  # 8 x 3 orthonormal
    desc = (basis @ coeffs).reshape(8, 5, 10)
    pca = fit_pca([desc])
    # The three components span the data's subspace: each basis vector lies in their span.
    overlap = pca.components @ basis
    assert torch.allclose((overlap**2).sum(0), torch.ones(3), atol=1e-4)


def test_heatmap_figure_and_values(model, tmp_path):
    img = photo("astronaut")
    maps = matching_heatmaps(model, img, [[40.0, 30.0]], [img, photo("coffee")])
    assert maps[0]["prob"].shape == (1, 96, 128)
    assert torch.allclose(maps[0]["mean"][0], torch.tensor([40.0, 30.0]), atol=6)
    assert maps[0]["variance"][0] < maps[1]["variance"][0]  # the point exists only in the first
    path = plot_matching_heatmaps(model, img, [[40.0, 30.0], [90.0, 60.0]], [img], tmp_path / "h.png")
    png = np.asarray(Image.open(path).convert("L"))
    assert png.std() > 20


def test_confidence_map(model):
    img = photo("astronaut")
    var = confidence_map(model, img, img)
    assert var.shape == (96, 128) and torch.isfinite(var).all()
    other = confidence_map(model, img, photo("coffee"))
    assert var.mean() < other.mean()


def test_viz_cli(model, tmp_path):
    ckpt = tmp_path / "m.safetensors"
    save_model(model.net, ckpt)
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    Image.fromarray(photo("astronaut")).save(a)
    Image.fromarray(photo("chelsea")).save(b)
    assert main(["viz", "heatmap", "--model", str(ckpt), "--reference", str(a), "--points", "40,30", "--targets", str(b), "--out", str(tmp_path / "h.png")]) == 0
    assert main(["viz", "pca", "--model", str(ckpt), str(a), str(b), "--out", str(tmp_path / "pca")]) == 0
    assert (tmp_path / "pca" / "a_pca.png").exists() and (tmp_path / "pca" / "b_pca.png").exists()
    assert main(["viz", "confidence", "--model", str(ckpt), "--image", str(a), "--reference", str(b), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").stat().st_size > 1000
