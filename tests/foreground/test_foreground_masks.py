"""Foreground masks from a background model, mask files, user masks."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cyclecorr.foreground.background import estimate_background
from cyclecorr.foreground.masks import (
    clean_mask,
    compute_masks,
    find_user_masks,
    foreground_mask,
    load_user_masks,
    read_mask,
)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _write_frames(folder, frames):
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, f in enumerate(frames):
        p = folder / f"frame_{i:03d}.png"
        cv2.imwrite(str(p), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        paths.append(p)
    return paths


def test_foreground_mask_matches_truth(fixed_sequence):
    frames, masks, _ = fixed_sequence
    bg = estimate_background(list(frames))
    ious = [iou(foreground_mask(f, bg), m) for f, m in zip(frames, masks)]
    assert min(ious) >= 0.9, ious


def test_no_foreground_on_an_empty_frame(fixed_sequence):
    frames, _, clean = fixed_sequence
    bg = estimate_background(list(frames))
    rng = np.random.default_rng(5)
    empty = np.clip(clean * 1.02 + rng.normal(0, 2, clean.shape), 0, 255).astype(np.uint8)
    assert foreground_mask(empty, bg).mean() < 0.005


def test_fixed_threshold_and_input_checks(fixed_sequence):
    frames, masks, _ = fixed_sequence
    bg = estimate_background(list(frames))
    assert iou(foreground_mask(frames[0], bg, threshold=12.0), masks[0]) > 0.85
    assert foreground_mask(frames[0], bg, threshold=1e6).sum() == 0
    with pytest.raises(ValueError, match="differ in size"):
        foreground_mask(frames[0], bg[:100])
    with pytest.raises(KeyError, match="unknown configuration key"):
        foreground_mask(frames[0], bg, conf={"radius": 3})


def test_clean_mask_removes_specks_and_fills_holes():
    m = np.zeros((100, 100), bool)
    m[20:60, 20:60] = True
    m[35:45, 35:45] = False  # a hole
    m[80, 80] = True  # a speck
    out = clean_mask(m, open_radius=1, close_radius=1, min_area=20)
    assert out[40, 40] and not out[80, 80]
    assert out[22:58, 22:58].all() and abs(int(out.sum()) - 40 * 40) <= 8  # opening rounds corners only
    line = np.zeros((100, 100), bool)
    line[50, 10:90] = True  # one pixel thin: removed by the opening
    assert not clean_mask(line, open_radius=1, close_radius=0, min_area=1).any()


def test_compute_masks_writes_masks_background_and_summary(tmp_path, fixed_sequence):
    frames, masks, _ = fixed_sequence
    paths = _write_frames(tmp_path / "images", frames)
    summary = compute_masks(tmp_path / "images", tmp_path / "masks")
    assert summary["fixed_camera"] and summary["num_images"] == len(frames)
    assert (tmp_path / "masks" / "background.png").is_file()
    on_disk = json.loads((tmp_path / "masks" / "masks.json").read_text())
    assert on_disk["foreground_fraction"] == summary["foreground_fraction"]
    loaded = load_user_masks(tmp_path / "masks", paths)  # the written masks load as user masks
    for p, m_true, m in zip(paths, masks, loaded):
        assert iou(m, m_true) >= 0.9
        assert summary["foreground_fraction"][p.stem] == pytest.approx(m.mean(), abs=1e-4)


def test_user_mask_errors(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    img = np.zeros((30, 40, 3), np.uint8)
    paths = []
    for name in ("a", "b", "c"):
        cv2.imwrite(str(images / f"{name}.jpg"), img)
        paths.append(images / f"{name}.jpg")
    masks = tmp_path / "masks"
    with pytest.raises(FileNotFoundError, match="mask folder not found"):
        find_user_masks(masks, paths)
    masks.mkdir()
    cv2.imwrite(str(masks / "a.png"), np.full((30, 40), 255, np.uint8))
    with pytest.raises(FileNotFoundError, match=r"no mask for 2 of 3 images: b.jpg, c.jpg"):
        find_user_masks(masks, paths)
    cv2.imwrite(str(masks / "b.png"), np.zeros((30, 40), np.uint8))
    cv2.imwrite(str(masks / "c.png"), np.zeros((40, 30), np.uint8))
    with pytest.raises(ValueError, match=r"c.png is 30x40 but c.jpg is 40x30"):
        find_user_masks(masks, paths)
    cv2.imwrite(str(masks / "c.png"), np.zeros((30, 40), np.uint8))
    assert [p.name for p in find_user_masks(masks, paths)] == ["a.png", "b.png", "c.png"]
    cv2.imwrite(str(masks / "c.bmp"), np.zeros((30, 40), np.uint8))
    with pytest.raises(ValueError, match="several masks for c.jpg"):
        find_user_masks(masks, paths)
    (masks / "c.bmp").unlink()
    loaded = load_user_masks(masks, paths)
    assert loaded[0].all() and not loaded[1].any() and loaded[0].dtype == bool


def test_read_mask_formats(tmp_path):
    m = np.zeros((20, 30), np.uint8)
    m[5:10, 5:20] = 1
    cv2.imwrite(str(tmp_path / "zero_one.png"), m)
    assert (read_mask(tmp_path / "zero_one.png") == (m > 0)).all()
    rgba = np.zeros((20, 30, 4), np.uint8)
    rgba[..., :3] = 255  # white everywhere, the alpha channel holds the mask
    rgba[..., 3] = m * 255
    cv2.imwrite(str(tmp_path / "alpha.png"), rgba)
    assert (read_mask(tmp_path / "alpha.png") == (m > 0)).all()
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="broken.png: not a recognised image"):
        read_mask(tmp_path / "broken.png")


def test_compute_masks_names_empty_masks_and_handles_other_sizes(tmp_path, fixed_sequence):
    frames, masks, clean = fixed_sequence
    images = list(frames[:12]) + [clean]  # the empty scene: its mask has no foreground pixel
    # crops of a fixed view (the same box in each): a size of their own, with its own background
    images += [np.ascontiguousarray(f[30:180, 40:240]) for f in frames[12:20]]
    paths = _write_frames(tmp_path / "images", np.array(images[:13]))
    for k, img in enumerate(images[13:]):
        paths.append(tmp_path / "images" / f"crop{k}.png")
        cv2.imwrite(str(paths[-1]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    summary = compute_masks(paths, tmp_path / "masks")
    assert summary["empty_masks"] == [paths[12].name]
    assert summary["frames_other_size"] == 8 and summary["fixed_camera"]
    assert summary["backgrounds"] == {"320x240": "background.png", "200x150": "background_200x150.png"}
    assert summary["resized_background"] == []
    ious = []
    for k, m_true in enumerate(masks[12:20]):
        m = cv2.imread(str(tmp_path / "masks" / f"crop{k}.png"), cv2.IMREAD_GRAYSCALE) > 0
        t = m_true[30:180, 40:240]
        if t.sum() > 200:
            ious.append(iou(m, t))
    assert len(ious) >= 4 and np.mean(ious) > 0.8
    assert json.loads((tmp_path / "masks" / "masks.json").read_text())["empty_masks"] == [paths[12].name]


def test_a_few_crops_are_compared_with_their_part_of_the_background(tmp_path, fixed_sequence):
    """Crops of the view at random places, too few for a background of their own: each is found in
    the main background and compared with that part, not with the whole background resized."""
    frames, masks, _ = fixed_sequence
    rng = np.random.default_rng(2)
    paths = _write_frames(tmp_path / "images", frames[:16])
    boxes = []
    for k in range(16, 20):
        y, x = int(rng.integers(0, 80)), int(rng.integers(0, 100))
        boxes.append((k, y, x))
        paths.append(tmp_path / "images" / f"crop{k}.png")
        cv2.imwrite(str(paths[-1]), cv2.cvtColor(np.ascontiguousarray(frames[k][y:y + 150, x:x + 200]), cv2.COLOR_RGB2BGR))
    summary = compute_masks(paths, tmp_path / "masks")
    assert sorted(summary["cropped_background"]) == sorted(p.name for p in paths[16:])
    assert summary["resized_background"] == []
    ious = []
    for k, y, x in boxes:
        m = cv2.imread(str(tmp_path / "masks" / f"crop{k}.png"), cv2.IMREAD_GRAYSCALE) > 0
        t = masks[k][y:y + 150, x:x + 200]
        if t.sum() > 200:
            ious.append(iou(m, t))
        else:  # no object in the crop: (almost) no foreground, not a whole frame of it
            assert m.mean() < 0.05
    assert not ious or np.mean(ious) > 0.8
