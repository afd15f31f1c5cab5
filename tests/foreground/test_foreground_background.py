"""Background model and fixed-camera detection."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cyclecorr.foreground.background import _subset, camera_report, estimate_background, is_fixed_camera
from cyclecorr.foreground.synthetic import moving_camera_sequence, pasted_object_sequence
from tests.conftest import shared_data


def test_median_background_recovers_the_empty_scene(fixed_sequence):
    frames, masks, clean = fixed_sequence
    assert masks.mean() > 0.02  # the objects are really there
    bg = estimate_background(list(frames))
    err = np.abs(bg.astype(int) - clean.astype(int)).max(-1)
    assert bg.shape == clean.shape and bg.dtype == np.uint8
    assert np.mean(err <= 6) > 0.99  # noise and a 3% exposure jitter, never the objects
    # without the median (a single frame) the objects would be there
    assert np.mean(np.abs(frames[0].astype(int) - clean.astype(int)).max(-1) > 30) > 0.01


def test_background_from_an_iterator_and_memory_bound(fixed_sequence):
    frames, _, clean = fixed_sequence
    stack = _subset(iter(frames), max_frames=9, size=None, seed=0)
    assert stack.shape[0] == 9  # never more than max_frames frames held
    bg = estimate_background(iter(frames), max_frames=9)
    assert np.mean(np.abs(bg.astype(int) - clean.astype(int)).max(-1) <= 8) > 0.97
    small = estimate_background(list(frames), size=(120, 160))
    assert small.shape == (120, 160, 3)


def test_fixed_camera_detected(fixed_sequence):
    frames, masks, _ = fixed_sequence
    fixed, score = is_fixed_camera(list(frames))
    assert fixed
    # stability ~ the fraction of pixels not covered by objects
    assert abs(score - (1 - masks.mean())) < 0.05


def test_moving_camera_detected(moving_sequence):
    report = camera_report(list(moving_sequence))
    assert not report["fixed_camera"] and report["shift_cells"] > 2 * report["max_shift_cells"]


def ring_jitter(frames, px: float, seed: int = 0) -> list[np.ndarray]:
    """Each frame translated by exactly ``px`` pixels in its own random direction."""
    out = []
    for i, f in enumerate(frames):
        a = np.random.default_rng([seed, i]).uniform(0, 2 * np.pi)
        m = np.float32([[1, 0, px * np.cos(a)], [0, 1, px * np.sin(a)]])
        out.append(cv2.warpAffine(f, m, (f.shape[1], f.shape[0]), borderMode=cv2.BORDER_REFLECT101))
    return out


@pytest.mark.parametrize("cells", [0.25, 0.5, 2.0])
def test_camera_motion_is_measured_in_cells(fixed_sequence, cells):
    """Frames moved by a known amount from the central view (with objects in them): the shift in
    cells of the training resolution is that amount (a median of moved frames as the reference
    read a 2-pixel jitter as 0.15 pixels)."""
    frames, _, _ = fixed_sequence  # 320 x 240
    report = camera_report(ring_jitter(frames, cells * 8), long_side=320)
    assert report["shift_cells"] == pytest.approx(cells, rel=0.15)
    assert report["fixed_camera"] == (cells <= report["max_shift_cells"])
    # at twice the training long side a cell is half as many pixels of these frames: twice the cells
    assert camera_report(ring_jitter(frames, cells * 8), long_side=640)["shift_cells"] == pytest.approx(2 * cells, rel=0.15)


def test_the_motion_limit_is_one_cell_and_verdicts_near_it_are_flagged():
    from cyclecorr.foreground.background import DEFAULT_MAX_SHIFT_CELLS, camera_verdict

    assert DEFAULT_MAX_SHIFT_CELLS == 1.0
    base = {"stability": 0.9, "threshold": 0.4, "max_shift_cells": 1.0}
    cell = 8 / 320  # one cell at a long side of 320, as a fraction of the long side
    far = camera_verdict({**base, "shift": 0.2 * cell}, 320)
    assert far["fixed_camera"] and not far["close_to_limit"] and far["shift_margin_cells"] == pytest.approx(0.8)
    near = camera_verdict({**base, "shift": 0.9 * cell}, 320)
    assert near["fixed_camera"] and near["close_to_limit"]
    over = camera_verdict({**base, "shift": 1.1 * cell}, 320)
    assert not over["fixed_camera"] and over["close_to_limit"] and over["shift_margin_cells"] == pytest.approx(-0.1)
    clear = camera_verdict({**base, "shift": 3 * cell}, 320)
    assert not clear["fixed_camera"] and not clear["close_to_limit"]
    # the same shift is twice the cells at twice the training resolution
    assert camera_verdict({**base, "shift": 0.6 * cell}, 640)["shift_cells"] == pytest.approx(1.2)
    assert not camera_verdict({**base, "shift": 0.6 * cell}, 640)["fixed_camera"]
    # one crossed limit decides "moving"; the margin is the farther crossing
    unstable = camera_verdict({**base, "stability": 0.2, "shift": 0.95 * cell}, 320)
    assert not unstable["fixed_camera"] and not unstable["close_to_limit"]


def test_rotation_and_zoom_count_as_motion(static_photo):
    frames, _ = moving_camera_sequence(static_photo, 20, max_shift=0.0, max_angle=20.0, zoom_range=(1.0, 1.0), seed=2)
    assert camera_report(list(frames), long_side=320)["shift_cells"] > 1.0
    frames, _ = moving_camera_sequence(static_photo, 20, max_shift=0.0, max_angle=0.0, zoom_range=(0.75, 1.33), seed=2)
    assert not camera_report(list(frames), long_side=320)["fixed_camera"]


def test_exposure_changes_are_not_motion(fixed_sequence):
    frames, _, _ = fixed_sequence
    rng = np.random.default_rng(6)
    lit = [np.clip(f.astype(np.float32) * rng.uniform(0.6, 1.4) + rng.uniform(-20, 20), 0, 255).astype(np.uint8)
           for f in frames]
    report = camera_report(lit)
    assert report["fixed_camera"] and report["stability"] > 0.8 and report["shift_cells"] < 0.1, report


def test_too_few_frames(static_photo):
    with pytest.raises(ValueError, match="at least 3 frames"):
        estimate_background([static_photo, static_photo])
    with pytest.raises(ValueError, match="at least 3 frames"):
        estimate_background(iter([static_photo]))
    with pytest.raises(ValueError, match="max_frames"):
        estimate_background([static_photo] * 5, max_frames=2)


@pytest.mark.slow
def test_sevenscenes_is_a_moving_camera():
    folder = shared_data("sevenscenes")
    paths = sorted(folder.glob("frame-*.color.jpg"))[::10]
    report = camera_report(paths)
    assert not report["fixed_camera"], report
    # 100 consecutive frames (3 s hand-held, 2.6 cells at 320 px by the poses) are moving
    assert not camera_report(sorted(folder.glob("frame-*.color.jpg"))[200:300], long_side=320)["fixed_camera"]


def test_large_moving_objects_do_not_look_like_camera_motion(static_photo):
    """One object covering ~30% of each frame: the shift stays ~0 (flow through the object is
    outvoted or explained by neither hypothesis)."""
    import cv2
    import skimage.data as skdata

    crop = cv2.resize(skdata.chelsea()[40:260, 90:360], (200, 160))
    frames, masks, _ = pasted_object_sequence(static_photo, [crop], num_frames=20, seed=3)
    assert masks.mean() > 0.2
    report = camera_report(list(frames))
    assert report["fixed_camera"], report
    assert report["shift_cells"] < 0.25 * report["max_shift_cells"]


def test_training_start_advice_for_a_fixed_camera(fixed_sequence, tmp_path, caplog):
    """Training says it sees a fixed camera: a warning without masks, the preset hint with masks."""
    import logging
    from types import SimpleNamespace

    from cyclecorr.train.config import build_config
    from cyclecorr.train.run import report_camera

    frames, _, _ = fixed_sequence
    paths = []
    for i, frame in enumerate(frames):
        paths.append(tmp_path / f"f{i:02d}.png")
        cv2.imwrite(str(paths[-1]), frame[..., ::-1])
    dataset = SimpleNamespace(paths=paths)
    with caplog.at_level(logging.INFO, logger="cyclecorr.train"):
        report = report_camera(dataset, build_config("cpu"))
    assert report["fixed_camera"]
    assert any(r.levelno == logging.WARNING and "fixed-camera" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with_masks = build_config("cpu", [{"data": {"masks": str(tmp_path)}}])
    with caplog.at_level(logging.INFO, logger="cyclecorr.train"):
        report_camera(dataset, with_masks)
    assert any("--config fixed-camera" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="cyclecorr.train"):
        report_camera(dataset, build_config(["cpu", "fixed-camera"], [{"data": {"masks": str(tmp_path)}}]))
    assert not any("--config fixed-camera" in r.getMessage() for r in caplog.records)


def test_frames_of_other_sizes_do_not_decide_the_camera_test(fixed_sequence, tmp_path):
    """Crops of the view (at random places) mixed with the full frames of a fixed camera: the
    decision is made on the most common size, and the crops are counted as left out."""
    frames, _, _ = fixed_sequence
    rng = np.random.default_rng(5)
    crops = []
    for _ in range(6):
        y, x = int(rng.integers(0, 90)), int(rng.integers(0, 120))
        crops.append(np.ascontiguousarray(frames[int(rng.integers(len(frames)))][y: y + 150, x: x + 200]))
    mixed = crops[:3] + list(frames) + crops[3:]  # a crop first: its size used to set the stack's size
    paths = []
    for i, f in enumerate(mixed):
        paths.append(tmp_path / f"f{i:02d}.png")
        cv2.imwrite(str(paths[-1]), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    plain = camera_report(list(frames))
    for images in (paths, mixed, iter(mixed)):
        report = camera_report(images)
        # the same numbers as on the full frames alone
        assert (report["stability"], report["shift"]) == (plain["stability"], plain["shift"])
        assert report["fixed_camera"], report
        assert report["frames_other_size"] == 6 and report["image_size"] == "320x240"
        assert report["frames_used"] == len(frames) and not report["sizes_resized"]
        assert report["sizes"] == "320x240 (20 frames), 200x150 (6 frames)"
    assert is_fixed_camera(paths)[0]
    # one size only: nothing left out, no size list
    assert plain["frames_other_size"] == 0 and plain["sizes"] is None
    # no size with 3 frames: all are resized to the most common size, and that is said
    few = camera_report([frames[0], frames[1], crops[0], crops[1][:140]])
    assert few["sizes_resized"] and few["frames_used"] == 4 and few["frames_other_size"] == 0
