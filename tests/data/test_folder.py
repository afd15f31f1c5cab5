"""UnorderedImageDataset: distinct pairs, determinism, pair lists, masks, unreadable files."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from cyclecorr.data.folder import UnorderedImageDataset

SIZE = (48, 64)


@pytest.fixture()
def folder(tmp_path, photo_folder) -> Path:
    """A writable copy of the real-photo folder (5+ images of various sizes)."""
    out = tmp_path / "imgs"
    shutil.copytree(photo_folder, out)
    return out


def test_items_are_distinct_pairs(folder):
    ds = UnorderedImageDataset(folder, size=SIZE, length=60, seed=1)
    n = len(ds.paths)
    assert n >= 5 and len(ds) == 60
    seen_b = set()
    for k in range(len(ds)):
        item = ds[k]
        assert item["index_a"] != item["index_b"]
        assert item["index_a"] == k % n  # every image is an A once per n items
        assert item["image_a"].shape == (3, *SIZE) and item["image_b"].dtype == torch.float32
        assert 0.0 <= item["image_a"].min() and item["image_a"].max() <= 1.0
        assert item["path_a"] == str(ds.paths[item["index_a"]])
        seen_b.add(item["index_b"])
    assert len(seen_b) == n  # B is spread over all images


def test_deterministic_per_seed_epoch_index(folder):
    a = UnorderedImageDataset(folder, size=SIZE, length=20, seed=3)
    b = UnorderedImageDataset(folder, size=SIZE, length=20, seed=3)
    pairs_a = [(a[k]["index_b"], a[k]["image_a"].sum().item()) for k in range(20)]
    assert pairs_a == [(b[k]["index_b"], b[k]["image_a"].sum().item()) for k in range(20)]
    a.set_epoch(1)
    assert pairs_a != [(a[k]["index_b"], a[k]["image_a"].sum().item()) for k in range(20)]
    c = UnorderedImageDataset(folder, size=SIZE, length=20, seed=4)
    assert pairs_a != [(c[k]["index_b"], c[k]["image_a"].sum().item()) for k in range(20)]
    centre = UnorderedImageDataset(folder, size=SIZE, random_crop=False)
    assert torch.equal(centre[0]["image_a"], UnorderedImageDataset(folder, size=SIZE, random_crop=False, seed=9)[0]["image_a"])


def test_default_collate_and_workers(folder):
    ds = UnorderedImageDataset(folder, size=SIZE, length=8)
    batch = next(iter(DataLoader(ds, batch_size=4, num_workers=0)))
    assert batch["image_a"].shape == (4, 3, *SIZE) and batch["index_a"].shape == (4,)
    assert (batch["index_a"] != batch["index_b"]).all()


def test_empty_and_single_image_folders(tmp_path, folder):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="found 0 images"):
        UnorderedImageDataset(tmp_path / "empty")
    (tmp_path / "one").mkdir()
    first = sorted(folder.iterdir())[0]
    shutil.copy(first, tmp_path / "one" / first.name)
    with pytest.raises(ValueError, match="found 1 usable image.*at least two different images"):
        UnorderedImageDataset(tmp_path / "one")


def test_pair_list_options(folder, tmp_path):
    ds = UnorderedImageDataset(folder, size=SIZE, pairs=[(0, 2), (3, 1)])
    assert len(ds) == 2
    assert (ds[0]["index_a"], ds[0]["index_b"]) == (0, 2) and (ds[1]["index_a"], ds[1]["index_b"]) == (3, 1)
    names = sorted(p.name for p in folder.iterdir())
    outside = tmp_path / "elsewhere.png"
    shutil.copy(folder / names[0], outside)
    pair_file = folder / "pairs.txt"
    pair_file.write_text(f"# a b\n{names[1]} {names[0]}\n{names[2]}   ../elsewhere.png\n")
    ds = UnorderedImageDataset(folder, size=SIZE, pairs=pair_file, length=5)
    items = [ds[k] for k in range(5)]
    assert [Path(it["path_a"]).name for it in items] == [names[1], names[2], names[1], names[2], names[1]]
    assert Path(items[1]["path_b"]).resolve() == outside.resolve()
    with pytest.raises(ValueError, match="same image twice"):
        UnorderedImageDataset(folder, pairs=[(1, 1)])
    with pytest.raises(ValueError, match="out of range"):
        UnorderedImageDataset(folder, pairs=[(0, 99)])
    pair_file.write_text(f"{names[0]}\n")
    with pytest.raises(ValueError, match=r"pairs.txt:1: expected two image paths"):
        UnorderedImageDataset(folder, pairs=pair_file)


def test_unreadable_files_are_skipped_counted_and_logged(folder, caplog):
    (folder / "aa_corrupt.jpg").write_bytes(b"\xff\xd8 definitely not a jpeg")
    data = (folder / "astronaut.png").read_bytes()
    (folder / "ab_truncated.png").write_bytes(data[: len(data) // 2])
    ds = UnorderedImageDataset(folder, size=SIZE, length=40)
    with caplog.at_level(logging.WARNING, logger="cyclecorr.data.folder"):
        items = [ds[k] for k in range(len(ds))]
    assert ds.num_skipped == 2 and {Path(p).name for p in ds.skipped} == {"aa_corrupt.jpg", "ab_truncated.png"}
    assert "aa_corrupt.jpg" in caplog.text and "ab_truncated.png" in caplog.text
    bad = {str(folder / "aa_corrupt.jpg"), str(folder / "ab_truncated.png")}
    assert all(it["path_a"] not in bad and it["path_b"] not in bad for it in items)
    assert all(it["index_a"] != it["index_b"] for it in items)
    # verify=True finds them up front and drops them
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cyclecorr.data.folder"):
        checked = UnorderedImageDataset(folder, size=SIZE, verify=True)
    assert checked.num_skipped == 2 and len(checked.paths) == len(ds.paths) - 2
    assert "2 of" in caplog.text


def test_masks_follow_the_crop(folder, tmp_path):
    """A mask equal to a thresholded image channel must stay aligned with that image after cropping."""
    masks = tmp_path / "masks"
    masks.mkdir()
    for p in folder.iterdir():
        img = np.asarray(Image.open(p).convert("RGB"))
        Image.fromarray(((img[..., 0] > 128) * 255).astype(np.uint8)).save(masks / f"{p.stem}.png")
    ds = UnorderedImageDataset(folder, size=SIZE, masks=masks, length=10, random_crop=True)
    for k in range(10):
        item = ds[k]
        assert item["mask_a"].shape == (1, *SIZE) and set(item["mask_a"].unique().tolist()) <= {0.0, 1.0}
        agree = ((item["image_a"][0] > 128 / 255) == (item["mask_a"][0] > 0.5)).float().mean()
        assert agree > 0.9, agree
    (masks / f"{sorted(folder.iterdir())[0].stem}.png").unlink()
    with pytest.raises(FileNotFoundError, match="no mask"):
        UnorderedImageDataset(folder, masks=masks)


def test_depth_pngs_of_an_rgbd_folder_are_detected(tmp_path):
    from PIL import Image

    from cyclecorr.data.folder import UnorderedImageDataset

    rng = np.random.default_rng(0)
    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (32, 40, 3), dtype=np.uint8)).save(tmp_path / f"frame-{i:06d}.color.jpg")
        Image.fromarray(rng.integers(0, 5000, (32, 40), dtype=np.uint16)).save(tmp_path / f"frame-{i:06d}.depth.png")
    with pytest.raises(ValueError, match=r"3 of 6 images are single-channel 16-bit PNGs .*--pattern .*--kind rgbd"):
        UnorderedImageDataset(tmp_path, size=(32, 40))
    with pytest.raises(ValueError, match="the pattern 'frame-\\*' lets them through"):
        UnorderedImageDataset(tmp_path, size=(32, 40), pattern="frame-*")
    data = UnorderedImageDataset(tmp_path, size=(32, 40), pattern="*.color.jpg")
    assert len(data.paths) == 3


def test_images_of_different_sizes_are_logged_once(tmp_path, caplog):
    import logging

    import cv2

    from cyclecorr.data.folder import UnorderedImageDataset

    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"full{i}.png"), rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"crop{i}.png"), rng.integers(0, 255, (30, 40, 3), dtype=np.uint8))
    with caplog.at_level(logging.INFO, logger="cyclecorr.data.folder"):
        ds = UnorderedImageDataset(tmp_path, size=(24, 32))
        ds[0], ds[1]
    lines = [r.getMessage() for r in caplog.records if "different sizes" in r.getMessage()]
    assert len(lines) == 1 and "2 different sizes: 80x60 (3 images), 40x30 (2 images)" in lines[0]
    assert ds.sizes == {"80x60": 3, "40x30": 2}
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="cyclecorr.data.folder"):
        UnorderedImageDataset(tmp_path, size=(24, 32), pattern="full*")
    assert not [r for r in caplog.records if "different sizes" in r.getMessage()]


def test_missing_prepare_masks_say_why(tmp_path):
    import json

    import cv2

    from cyclecorr.data.folder import UnorderedImageDataset

    (tmp_path / "images").mkdir()
    for i in range(2):
        cv2.imwrite(str(tmp_path / "images" / f"f{i}.png"), np.full((20, 20, 3), 40 * i, np.uint8))
    (tmp_path / "prepare.json").write_text(json.dumps(
        {"masks": False, "masks_decision": {"written": False, "reason": "moving camera (stability 0.310 < 0.6)"}}))
    with pytest.raises(FileNotFoundError, match=r"mask folder not found: .*masks \(cyclecorr prepare wrote no "
                                                r"masks: moving camera \(stability 0.310 < 0.6\); run it again "
                                                r"with --masks always"):
        UnorderedImageDataset(tmp_path / "images", masks=tmp_path / "masks")
