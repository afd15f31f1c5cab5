"""RGB-D training dataset: item shapes, collation, points exact under resize, bad frames skipped.

(The file is not called ``test_rgbd.py``: ``tests/eval/test_rgbd.py`` exists and the test folders
are not packages, so test module names must be unique.)
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cyclecorr.data.rgbd import RGBDCorrespondenceDataset, RGBDFolder, parse_frames, scale_points, write_rgbd_frame

from synthetic_plane import H, K, W, camera, plane_homography, render


def apply_h(Hm: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.c_[points, np.ones(len(points))] @ Hm.T
    return p[:, :2] / p[:, 2:]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("rgbd")
    for i in range(12):
        depth, color = render(camera(i))
        write_rgbd_frame(root, i, color, depth, camera(i), K=K)
    # Frame 12: a truncated depth PNG (the header is intact, decoding fails);
    # frame 13: a depth image of the wrong size (the colour is fine).
    for i, cut in ((12, None), (13, 8)):
        depth, color = render(camera(i))
        write_rgbd_frame(root, i, color, depth if cut is None else depth[:-cut], camera(i))
    path = root / "frame-000012.depth.png"
    path.write_bytes(path.read_bytes()[:200])
    return root


def test_items_shapes_collate_and_geometry(folder):
    conf = {"size": (60, 80), "num_points": 64, "gap_range": (2, 4), "frames": range(12), "deterministic": True}
    data = RGBDCorrespondenceDataset(folder, conf)
    assert len(data) == 12 and data.skipped == []
    item = data[3]
    assert item["image_a"].shape == (3, 60, 80) and item["image_b"].shape == (3, 60, 80)
    assert item["image_a"].dtype == torch.float32 and 0 <= item["image_a"].min() and item["image_a"].max() <= 1
    assert item["points_a"].shape == (64, 2) and item["points_b"].shape == (64, 2) and item["valid"].shape == (64,)
    assert item["valid"].dtype == torch.bool and item["valid"].sum() > 40
    a, b = item["frames"].tolist()
    assert 2 <= abs(a - b) <= 4
    # Points map back to original pixels and agree with the exact plane homography (16-bit mm depth).
    valid = item["valid"]
    pa = scale_points(item["points_a"][valid].double(), (60, 80), (H, W)).numpy()
    pb = scale_points(item["points_b"][valid].double(), (60, 80), (H, W)).numpy()
    assert np.allclose(pa, np.round(pa), atol=1e-4)  # queries are pixel centres of the original image
    assert np.abs(apply_h(plane_homography(camera(a), camera(b)), pa) - pb).max() < 0.05
    # Padding is zero, and the default collate stacks items.
    assert (item["points_a"][~valid] == 0).all()
    batch = next(iter(torch.utils.data.DataLoader(data, batch_size=4)))
    assert batch["image_a"].shape == (4, 3, 60, 80) and batch["points_b"].shape == (4, 64, 2)
    assert batch["valid"].shape == (4, 64)


def test_resize_keeps_points_on_the_same_content(folder):
    """The same item at full and at a third of the size: points agree by the pixel-centre scale."""
    conf = {"num_points": 32, "gap_range": (3, 3), "frames": range(12), "deterministic": True, "seed": 5}
    full = RGBDCorrespondenceDataset(folder, {**conf, "size": (H, W)})[2]
    small = RGBDCorrespondenceDataset(folder, {**conf, "size": (40, 48)})[2]  # non-uniform scale
    assert torch.equal(full["frames"], small["frames"]) and torch.equal(full["valid"], small["valid"])
    v = full["valid"]
    for key in ("points_a", "points_b"):
        expected = (full[key][v] + 0.5) * torch.tensor([48 / W, 40 / H]) - 0.5
        assert torch.allclose(small[key][v], expected, atol=1e-5)
    # The resized image holds the same content there: colour sampled at the scaled points is close.
    img_full, img_small = full["image_a"], small["image_a"]
    ia = full["points_a"][v].round().long()
    ib = small["points_a"][v].round().long()
    assert (img_full[:, ia[:, 1], ia[:, 0]] - img_small[:, ib[:, 1], ib[:, 0]]).abs().mean() < 0.15


def test_random_mode_varies_and_respects_gaps(folder):
    data = RGBDCorrespondenceDataset(folder, size=(60, 80), num_points=16, gap_range=(1, 2), frames=range(12))
    torch.manual_seed(0)
    pairs = {tuple(data[0]["frames"].tolist()) for _ in range(12)}
    assert len(pairs) > 1 and all(1 <= abs(a - b) <= 2 and a == 0 for a, b in pairs)


def test_bad_depth_frames_are_skipped_and_recorded(folder):
    data = RGBDCorrespondenceDataset(folder, size=(60, 80), num_points=16, gap_range=(1, 1), deterministic=True)
    # Wrong size: found from the file headers when the folder is indexed.
    assert 13 not in data.indices
    assert any(s.startswith("frame-000013") and "differs from the colour image" in s for s in data.skipped)
    # Undecodable: found when loaded; the item falls back to another pair, and says so.
    assert 12 in data.starts
    with pytest.warns(UserWarning, match="frame-000012"):
        item = data[data.starts.index(12)]
    assert 12 not in item["frames"].tolist() and item["valid"].any()
    assert any(s.startswith("frame-000012") and "cannot read depth" in s for s in data.skipped)


def test_folder_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="intrinsics"):
        RGBDFolder(tmp_path)
    depth, color = render(camera(0))
    write_rgbd_frame(tmp_path, 0, color, depth, camera(0), K=K)
    write_rgbd_frame(tmp_path, 1, color, depth, camera(0))
    (tmp_path / "frame-000001.pose.txt").write_text("1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    write_rgbd_frame(tmp_path, 2, color, depth, camera(0))
    (tmp_path / "frame-000002.pose.txt").unlink()
    write_rgbd_frame(tmp_path, 3, color, depth, np.zeros((4, 4)))
    write_rgbd_frame(tmp_path, 4, color, depth, camera(0))
    (tmp_path / "frame-000004.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    folder = RGBDFolder(tmp_path)
    assert list(folder.frames) == [0]
    assert any(s.startswith("frame-000003") and "last row" in s for s in folder.skipped)
    assert any(s.startswith("frame-000004") and "expected 4x4" in s for s in folder.skipped)
    assert any(s.startswith("frame-000001") and "non-finite" in s for s in folder.skipped)
    assert any(s.startswith("frame-000002") and "missing pose" in s for s in folder.skipped)
    # Depth round trip: millimetres, both invalid values (0 and 65535) become 0.
    d = folder.depth(0)
    assert d.shape == (H, W) and np.abs(d - depth).max() <= 0.0005 + 1e-6
    import cv2

    raw = cv2.imread(str(tmp_path / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    raw[0, :5], raw[1, :5] = 65535, 0
    cv2.imwrite(str(tmp_path / "frame-000000.depth.png"), raw)
    d = folder.depth(0)
    assert (d[:2, :5] == 0).all() and (d[2:] > 1).all()
    assert RGBDFolder(tmp_path, depth_scale=100.0).depth(0)[5, 5] == pytest.approx(10 * d[5, 5])
    with pytest.raises(ValueError, match="gap_range"):
        RGBDCorrespondenceDataset(tmp_path, {"gap_range": (3, 1)})
    with pytest.raises(KeyError, match="unknown configuration key 'gaps'"):
        RGBDCorrespondenceDataset(tmp_path, gaps=(1, 3))
    with pytest.raises(ValueError, match="no frame pair"):
        RGBDCorrespondenceDataset(tmp_path, {"gap_range": (1, 1)})


def test_parse_frames():
    assert parse_frames("2:5") == [2, 3, 4] and parse_frames("0:10:4") == [0, 4, 8]
    assert parse_frames(range(3)) == [0, 1, 2] and parse_frames([7, "8"]) == [7, 8]
    for bad in ("5", "a:b", "1:2:3:4", [1.5j]):
        with pytest.raises(ValueError, match="frames"):
            parse_frames(bad)
