"""Correspondence files and the supervised pair dataset (points follow the resize exactly)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from cyclecorr.data.pairs import (
    CorrespondenceDataset,
    CorrespondenceFormatError,
    read_correspondences,
    read_pair_index,
)


def test_read_correspondences(tmp_path):
    f = tmp_path / "c.txt"
    f.write_text("# x1 y1 x2 y2\n1 2 3 4\n\n  5.5\t6e1 -7 8   # trailing comment\n")
    out = read_correspondences(f)
    assert out.dtype == np.float64 and out.shape == (2, 4)
    np.testing.assert_array_equal(out, [[1, 2, 3, 4], [5.5, 60, -7, 8]])
    f.write_text("")
    assert read_correspondences(f).shape == (0, 4)


@pytest.mark.parametrize(
    "text,line,what",
    [("1 2 3 4\n1 2 3\n", 2, "expected 4 numbers"), ("1 2 3 4 5\n", 1, "got 5 fields"),
     ("# c\n\n1 2 x 4\n", 3, "not a number"), ("1 2 nan 4\n", 1, "non-finite")],
)
def test_read_correspondences_errors_name_file_and_line(tmp_path, text, line, what):
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(CorrespondenceFormatError, match=rf"bad\.txt:{line}: .*{what}") as info:
        read_correspondences(f)
    assert isinstance(info.value, ValueError)
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        read_correspondences(tmp_path / "nope.txt")


def _blob_image(size, centres, half=4):
    """Black ``uint8`` RGB image with white ``2*half`` squares centred at ``centres`` (x, y)."""
    img = np.zeros((*size, 3), np.uint8)
    for x, y in centres:
        x0, y0 = int(round(x - half + 0.5)), int(round(y - half + 0.5))
        img[y0 : y0 + 2 * half, x0 : x0 + 2 * half] = 255
    return img


def _centroid(image: torch.Tensor, point: torch.Tensor, radius: int = 3) -> np.ndarray:
    """Intensity centroid of ``image (3, H, W)`` in a window around ``point``."""
    x, y = (int(round(v)) for v in point.tolist())
    y0, x0 = max(y - radius, 0), max(x - radius, 0)
    win = image[0, y0 : y + radius + 1, x0 : x + radius + 1].numpy().astype(np.float64)
    ys, xs = np.mgrid[y0 : y0 + win.shape[0], x0 : x0 + win.shape[1]]
    return np.array([(win * xs).sum(), (win * ys).sum()]) / win.sum()


@pytest.fixture()
def pair_index(tmp_path) -> Path:
    # blob centres at half-integers: an 8 x 8 square covers pixels x0 .. x0 + 7, centre x0 + 3.5
    ca = np.array([[60.5, 40.5], [120.5, 100.5], [200.5, 160.5], [300.5, 60.5], [380.5, 200.5], [8.5, 120.5]])
    cb = np.array([[30.5, 60.5], [150.5, 150.5], [250.5, 100.5], [100.5, 250.5], [150.5, 20.5], [290.5, 140.5]])
    Image.fromarray(_blob_image((240, 400), ca)).save(tmp_path / "a.png")
    Image.fromarray(_blob_image((300, 300), cb)).save(tmp_path / "b.png")
    (tmp_path / "corr").mkdir()
    np.savetxt(tmp_path / "corr" / "ab.txt", np.hstack([ca, cb]), fmt="%.2f", header="x1 y1 x2 y2")
    index = tmp_path / "pairs.txt"
    index.write_text("# image1 image2 correspondences\na.png b.png corr/ab.txt\nb.png a.png corr/ba.txt\n")
    np.savetxt(tmp_path / "corr" / "ba.txt", np.hstack([cb, ca]), fmt="%.2f")
    return index


def test_points_follow_the_resize(pair_index):
    """Blob centroids in the resized images sit where points_a / points_b say (analytic case)."""
    ds = CorrespondenceDataset(pair_index, size=(60, 80), num_points=10)
    assert len(ds) == 2
    item = ds[0]
    assert item["image_a"].shape == (3, 60, 80) and item["points_a"].shape == (10, 2)
    # A: 240 x 400 -> scale 1/4 to 60 x 100, centre crop 10 px left/right; the blob at x = 8.5
    # lands at x = (8.5 + 0.5) / 4 - 0.5 - 10 < 0 and the one at x = 380.5 beyond 80: invalid.
    # B: 300 x 300 -> scale 80/300 to 80 x 80, crop 10 px top/bottom; (150.5, 20.5) -> y < -0.5: invalid.
    assert item["valid"].tolist() == [True, True, True, True, False, False, False, False, False, False]
    s = 0.25
    np.testing.assert_allclose(item["points_a"][0].numpy(), [(60.5 + 0.5) * s - 0.5 - 10, (40.5 + 0.5) * s - 0.5])
    for k in np.flatnonzero(item["valid"].numpy()):
        for image, pts in (("image_a", "points_a"), ("image_b", "points_b")):
            centroid = _centroid(item[image], item[pts][k])
            assert np.abs(centroid - item[pts][k].numpy()).max() < 0.15, (k, image, centroid, item[pts][k])
    stretched = CorrespondenceDataset(pair_index, size=(60, 80), num_points=10, mode="stretch")[0]
    assert stretched["valid"].sum() == 6  # nothing is cropped away
    for k in range(6):
        centroid = _centroid(stretched["image_a"], stretched["points_a"][k], radius=2)
        assert np.abs(centroid - stretched["points_a"][k].numpy()).max() < 0.15


def test_fixed_size_subsampling_and_collate(pair_index):
    ds = CorrespondenceDataset(pair_index, size=(120, 160), num_points=3, mode="stretch")
    item = ds[0]
    assert item["valid"].all() and item["points_a"].shape == (3, 2)
    assert torch.equal(item["points_a"], ds[0]["points_a"])  # deterministic subsample
    full = CorrespondenceDataset(pair_index, size=(120, 160), num_points=6, mode="stretch")[0]
    rows = {tuple(r) for r in full["points_a"].tolist()}
    assert {tuple(r) for r in item["points_a"].tolist()} <= rows
    batch = next(iter(DataLoader(ds, batch_size=2)))
    assert batch["points_b"].shape == (2, 3, 2) and batch["valid"].dtype == torch.bool
    longer = CorrespondenceDataset(pair_index, size=(120, 160), num_points=3, mode="stretch", length=7)
    assert len(longer) == 7 and longer[4]["index"] == 0 and longer[5]["index"] == 1
    assert longer[4]["path_a"] == longer[0]["path_a"]
    with pytest.raises(IndexError):
        longer[7]


def test_pair_index_errors(tmp_path, pair_index):
    bad = tmp_path / "bad_index.txt"
    bad.write_text("a.png b.png\n")
    with pytest.raises(CorrespondenceFormatError, match=r"bad_index\.txt:1: expected 'image1 image2"):
        read_pair_index(bad)
    bad.write_text("a.png missing.png corr/ab.txt\n")
    with pytest.raises(FileNotFoundError, match="missing.png"):
        CorrespondenceDataset(bad)
    assert [p.name for p in read_pair_index(pair_index)[1]] == ["b.png", "a.png", "ba.txt"]
