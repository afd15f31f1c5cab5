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
    fixed, score = is_fixed_camera(list(moving_sequence))
    assert not fixed and score < 0.6


def test_small_camera_drift_detected_as_moving(static_photo):
    # shifts of at most 0.5% of the size (about 1 pixel here): stability alone would say fixed
    frames, _ = moving_camera_sequence(static_photo, 20, max_shift=0.005, max_angle=0.0,
                                       zoom_range=(1.0, 1.0), seed=2)
    report = camera_report(list(frames))
    assert report["stability"] > 0.6
    assert not report["fixed_camera"] and report["shift"] > report["max_shift"]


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
    # even 20 consecutive frames (under a second of slow hand-held motion) are moving
    assert not camera_report(sorted(folder.glob("frame-*.color.jpg"))[:20])["fixed_camera"]


def test_large_moving_objects_do_not_look_like_camera_motion(static_photo):
    """One object covering ~30% of each frame: the tile-median shift stays ~0 (a single global
    phase correlation was pulled by the object)."""
    import cv2
    import skimage.data as skdata

    crop = cv2.resize(skdata.chelsea()[40:260, 90:360], (200, 160))
    frames, masks, _ = pasted_object_sequence(static_photo, [crop], num_frames=20, seed=3)
    assert masks.mean() > 0.2
    report = camera_report(list(frames))
    assert report["fixed_camera"], report
    assert report["shift"] < 0.5 * report["max_shift"]


def test_sub_pixel_camera_drift_detected_as_moving(static_photo):
    frames, _ = moving_camera_sequence(static_photo, 20, max_shift=0.0025, max_angle=0.0,
                                       zoom_range=(1.0, 1.0), seed=2)
    report = camera_report(list(frames))
    assert report["stability"] > 0.9  # stability alone would say fixed
    assert not report["fixed_camera"] and report["shift"] > 2 * report["max_shift"]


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
