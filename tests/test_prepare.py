"""``cyclecorr prepare``: frame filtering on synthetic videos and folders, errors, the CLI."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest
from skimage import data as skdata

from cyclecorr.cli import main
from cyclecorr.foreground.synthetic import pasted_object_sequence
from cyclecorr.prepare import prepare

H, W = 180, 240


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    return cv2.resize(skdata.astronaut(), (400, 300), interpolation=cv2.INTER_AREA)


def sharp_frame(photo: np.ndarray, k: int) -> np.ndarray:
    """A window of the photo moved by k * 12 pixels: sharp, and unique for each k."""
    x, y = 10 + 12 * k, 8 + 6 * k
    return np.ascontiguousarray(photo[y: y + H, x: x + W])


def write_video(path, frames, fps=10.0) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


def synthetic_video(photo):
    """8 unique sharp frames, each followed by blurred and repeated copies; returns frames, labels."""
    frames, labels = [], []
    for k in range(8):
        f = sharp_frame(photo, k)
        frames.append(f), labels.append("kept")
        if k % 2 == 0:
            frames.append(cv2.GaussianBlur(f, (0, 0), 3.0)), labels.append("blurry")
        frames.append(f.copy()), labels.append("duplicate")
        if k % 3 == 0:
            frames += [f.copy(), cv2.GaussianBlur(f, (0, 0), 2.0)]
            labels += ["duplicate", "blurry"]
    return frames, labels


def read_csv(out):
    with open(out / "frames.csv") as fh:
        return list(csv.DictReader(fh))


def test_video_keeps_exactly_the_sharp_unique_frames(tmp_path, photo):
    frames, labels = synthetic_video(photo)
    video = tmp_path / "clip.avi"
    write_video(video, frames)
    out = tmp_path / "out"
    summary = prepare(video, out, log=None)
    rows = read_csv(out)
    assert [r["status"] for r in rows] == labels
    kept = sorted((out / "images").glob("*.png"))
    expected = [f"frame_{i:06d}.png" for i, s in enumerate(labels) if s == "kept"]
    assert [p.name for p in kept] == expected
    assert summary["counts"] == {"kept": 8, "blurry": labels.count("blurry"), "duplicate": labels.count("duplicate"),
                                 "unreadable": 0, "after_max_frames": 0, "candidates": len(frames)}
    # the written frames are the sharp frames (up to MJPG compression), in order
    for k, p in enumerate(kept):
        img = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB).astype(int)
        assert np.abs(img - sharp_frame(photo, k)).mean() < 4
    assert json.loads((out / "prepare.json").read_text())["complete"] is True
    assert (out / "contact_sheet.png").is_file()
    assert summary["camera"] is not None and not summary["camera"]["fixed_camera"]  # the window moves
    assert not (out / "masks").exists()
    assert not list(tmp_path.glob(".out.partial-*"))


def test_stride_resize_max_frames_and_jpeg(tmp_path, photo):
    frames = [sharp_frame(photo, k) for k in range(10)]
    video = tmp_path / "clip.avi"
    write_video(video, frames)
    summary = prepare(video, tmp_path / "out", {"stride": 2, "resize": 120, "max_frames": 3,
                                                "image_format": "jpg"}, log=None)
    kept = sorted((tmp_path / "out" / "images").glob("*.jpg"))
    assert [p.name for p in kept] == ["frame_000000.jpg", "frame_000002.jpg", "frame_000004.jpg"]
    assert cv2.imread(str(kept[0])).shape == (90, 120, 3)
    assert summary["counts"]["candidates"] == 5 and summary["counts"]["after_max_frames"] == 2


def test_folder_with_fixed_camera_writes_masks(tmp_path):
    bg = cv2.resize(skdata.coffee(), (W, H), interpolation=cv2.INTER_AREA)
    cat = cv2.resize(skdata.chelsea()[40:260, 90:360], (50, 40))
    frames, masks, _ = pasted_object_sequence(bg, [cat], num_frames=12, seed=0)
    src = tmp_path / "photos"
    src.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(src / f"img{i:02d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(src / "img_blur.png"), cv2.cvtColor(cv2.GaussianBlur(frames[0], (0, 0), 3), cv2.COLOR_RGB2BGR))
    (src / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    out = tmp_path / "out"
    summary = prepare(src, out, log=None)
    assert summary["camera"]["fixed_camera"] and summary["masks"]
    assert summary["counts"]["kept"] == 12 and summary["counts"]["blurry"] == 1
    assert summary["counts"]["unreadable"] == 1
    statuses = {r["source"]: r["status"] for r in read_csv(out)}
    assert statuses["broken.jpg"].startswith("unreadable") and statuses["img_blur.png"] == "blurry"
    for i, m_true in enumerate(masks):
        m = cv2.imread(str(out / "masks" / f"img{i:02d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        assert (m & m_true).sum() / (m | m_true).sum() > 0.85
    assert (out / "masks" / "background.png").is_file()
    assert summary["objects"]["moved"] and summary["masks_mode"] == "auto"
    # no masks when asked not to
    summary = prepare(src, tmp_path / "out2", {"masks": "none"}, log=None)
    assert not summary["masks"] and not (tmp_path / "out2" / "masks").exists()


def test_errors_leave_nothing_behind(tmp_path, photo):
    out = tmp_path / "out"
    with pytest.raises(FileNotFoundError, match="input not found"):
        prepare(tmp_path / "missing.mp4", out, log=None)
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"this is not a video at all" * 100)
    with pytest.raises(ValueError, match="bad.mp4: (cannot open video|contains no frames)"):
        prepare(bad, out, log=None)
    empty = tmp_path / "empty.avi"
    write_video(empty, [])
    with pytest.raises(ValueError, match="empty.avi: (cannot open video|contains no frames)"):
        prepare(empty, out, log=None)
    blurry = tmp_path / "blurry.avi"
    write_video(blurry, [cv2.GaussianBlur(sharp_frame(photo, k), (0, 0), 4.0) for k in range(6)])
    with pytest.raises(ValueError, match="all 6 readable frames are blurry.*--blur-threshold"):
        prepare(blurry, out, log=None)
    assert not out.exists() and not list(tmp_path.glob(".out*"))
    # the manual threshold keeps them
    assert prepare(blurry, out, {"blur_threshold": 0.0}, log=None)["counts"]["kept"] == 6
    with pytest.raises(ValueError, match="already exists"):
        prepare(blurry, out, {"blur_threshold": 0.0}, log=None)
    assert prepare(blurry, out, {"blur_threshold": 0.0, "overwrite": True, "max_frames": 2}, log=None)["num_images"] == 2
    assert len(list((out / "images").iterdir())) == 2
    other = tmp_path / "not_ours"
    other.mkdir()
    (other / "keep.txt").write_text("user data")
    with pytest.raises(ValueError, match="not written by cyclecorr prepare"):
        prepare(blurry, other, {"blur_threshold": 0.0, "overwrite": True}, log=None)
    assert (other / "keep.txt").is_file()
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.png").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="none of the 1 images could be read"):
        prepare(tmp_path / "photos", tmp_path / "out3", log=None)
    with pytest.raises(ValueError, match="stride"):
        prepare(blurry, tmp_path / "out4", {"stride": 0}, log=None)


def test_cli_end_to_end(tmp_path, photo, capsys):
    frames, labels = synthetic_video(photo)
    video = tmp_path / "clip.avi"
    write_video(video, frames)
    assert main(["prepare", str(video), str(tmp_path / "out"), "--resize", "160"]) == 0
    printed = capsys.readouterr().out
    assert "kept 8 of" in printed and "camera: moving" in printed
    assert len(list((tmp_path / "out" / "images").glob("*.png"))) == 8
    assert main(["prepare", str(tmp_path / "nothing.mp4"), str(tmp_path / "out2")]) == 1
    assert "input not found" in capsys.readouterr().err


@pytest.mark.slow
def test_sevenscenes_frames(tmp_path):
    from tests.conftest import shared_data

    folder = shared_data("sevenscenes")
    listing = tmp_path / "frames.txt"
    listing.write_text("\n".join(str(p) for p in sorted(folder.glob("frame-*.color.jpg"))[::3]))
    summary = prepare(listing, tmp_path / "out", {"image_format": "jpg"}, log=None)
    c = summary["counts"]
    assert c["candidates"] == 200 and c["kept"] > 150  # a few motion-blurred / static frames go
    assert not summary["camera"]["fixed_camera"] and not summary["masks"]


def test_objects_that_never_move_are_warned_about(tmp_path, capsys):
    """A fixed camera over one arrangement that never changes (only the light does): the objects are
    part of the median background, their masks empty, and prepare says so with the remedy."""
    bg = cv2.resize(skdata.coffee(), (W, H), interpolation=cv2.INTER_AREA)
    cat = cv2.resize(skdata.chelsea()[40:260, 90:360], (50, 40))
    frames, _, _ = pasted_object_sequence(bg, [cat], num_frames=1, seed=0)
    rng = np.random.default_rng(0)
    src = tmp_path / "photos"
    src.mkdir()
    for i in range(10):
        lit = np.clip(frames[0].astype(np.float32) * rng.uniform(0.7, 1.3) + rng.normal(0, 2, frames[0].shape), 0, 255)
        cv2.imwrite(str(src / f"img{i:02d}.png"), cv2.cvtColor(lit.astype(np.uint8), cv2.COLOR_RGB2BGR))
    assert main(["prepare", str(src), str(tmp_path / "out"), "--duplicate-threshold", "0"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((tmp_path / "out" / "prepare.json").read_text())
    assert summary["camera"]["fixed_camera"] and not summary["objects"]["moved"], summary["objects"]
    assert "warning: the objects seem not to move between frames" in printed and "re-arrange" in printed


def _write_folder(folder, images):
    folder.mkdir(parents=True, exist_ok=True)
    for name, img in images:
        cv2.imwrite(str(folder / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def test_frames_of_different_sizes_blur_test_per_size(tmp_path, capsys):
    """Full frames (shrunk for the sharpness measure) and sharp crops at their own resolution:
    the crops score several times lower, and must not be dropped as blurry; really blurred
    frames of either size are."""
    big = cv2.resize(skdata.astronaut(), (1200, 1200), interpolation=cv2.INTER_CUBIC)
    full = [np.ascontiguousarray(big[10 + 20 * k: 10 + 20 * k + 720, 15 + 25 * k: 15 + 25 * k + 960]) for k in range(8)]
    crops = [np.ascontiguousarray(big[100 + 30 * k: 100 + 30 * k + 240, 200 + 30 * k: 200 + 30 * k + 320])
             for k in range(8)]
    from cyclecorr.prepare import sharpness

    # the premise: one threshold relative to all frames would drop the sharp crops
    assert max(sharpness(c) for c in crops) < 0.4 * np.percentile([sharpness(f) for f in full], 75)
    images = [(f"full{k}.png", f) for k, f in enumerate(full)] + [(f"crop{k}.png", c) for k, c in enumerate(crops)]
    images += [("full_blur0.png", cv2.GaussianBlur(full[0], (0, 0), 3.0)),
               ("full_blur1.png", cv2.GaussianBlur(full[5], (0, 0), 3.0)),
               ("crop_blur0.png", cv2.GaussianBlur(crops[1], (0, 0), 2.0)),
               ("crop_blur1.png", cv2.GaussianBlur(crops[6], (0, 0), 2.0))]
    _write_folder(tmp_path / "photos", images)
    summary = prepare(tmp_path / "photos", tmp_path / "out", {"resize": 160}, log=print)
    printed = capsys.readouterr().out
    status = {r["source"]: r["status"] for r in read_csv(tmp_path / "out")}
    assert {n for n, s in status.items() if s == "blurry"} == {"full_blur0.png", "full_blur1.png",
                                                                "crop_blur0.png", "crop_blur1.png"}
    assert summary["counts"]["kept"] == 16
    assert summary["sizes"] == {"960x720": 10, "320x240": 10}
    assert ("frames of 2 different sizes: 960x720 (10 frames), 320x240 (10 frames)" in printed)
    # after --resize 160 all files are 160x120, yet the camera test knows where each came from
    assert summary["camera"]["frames_other_size"] == 8 and summary["camera"]["image_size"] == "960x720"
    assert "8 frames of other sizes left out of the test" in printed


def test_fixed_camera_with_crops_and_empty_masks(tmp_path, capsys):
    bg = cv2.resize(skdata.coffee(), (W, H), interpolation=cv2.INTER_AREA)
    cat = cv2.resize(skdata.chelsea()[40:260, 90:360], (50, 40))
    frames, masks, _ = pasted_object_sequence(bg, [cat], num_frames=14, seed=0)
    images = [(f"img{i:02d}.png", f) for i, f in enumerate(frames[:10])] + [("empty.png", bg)]
    # crops of a fixed box (a preview stream): resized to the same file size as the full frames
    images += [(f"crop{i}.png", np.ascontiguousarray(f[15:165, 20:220])) for i, f in enumerate(frames[10:])]
    _write_folder(tmp_path / "photos", images)
    summary = prepare(tmp_path / "photos", tmp_path / "out", {"resize": 100}, log=print)
    printed = capsys.readouterr().out
    cam = summary["camera"]
    status = {r["source"]: r["status"] for r in read_csv(tmp_path / "out")}
    kept_crops = sum(status[f"crop{i}.png"] == "kept" for i in range(4))
    assert kept_crops >= 3 and status["empty.png"] == "kept"
    assert "camera: fixed (stability" in printed
    assert cam["fixed_camera"] and cam["frames_other_size"] == kept_crops and cam["image_size"] == f"{W}x{H}"
    assert summary["masks"] and summary["masks_decision"]["written"]
    assert summary["masks_decision"]["reason"].startswith("fixed camera (stability")
    assert summary["empty_masks"] == ["empty.png"]
    assert f"masks: 1 of {10 + 1 + kept_crops} masks are empty (no foreground pixel): empty.png" in printed
    masks_json = json.loads((tmp_path / "out" / "masks" / "masks.json").read_text())
    assert masks_json["empty_masks"] == ["empty.png"] and masks_json["resized_background"] == []
    assert (tmp_path / "out" / "masks" / "background_200x150.png").is_file()
    on_disk = json.loads((tmp_path / "out" / "prepare.json").read_text())
    assert on_disk["empty_masks"] == ["empty.png"] and on_disk["masks_decision"] == summary["masks_decision"]


def test_moving_camera_says_why_no_masks_and_how_to_override(tmp_path, photo, capsys):
    frames, _ = synthetic_video(photo)
    video = tmp_path / "clip.avi"
    write_video(video, frames)
    assert main(["prepare", str(video), str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((tmp_path / "out" / "prepare.json").read_text())
    decision = summary["masks_decision"]
    assert decision["written"] is False and decision["reason"].startswith("moving camera (")
    assert "shift" in decision["reason"] and "cells" in decision["reason"]
    assert "--masks always" in decision["override"]
    line = next(s for s in printed.splitlines() if s.startswith("masks:"))
    assert "not written (moving camera (" in line and "--masks always writes them anyway" in line
    assert "< 0.4" in printed or "> 1 cells" in printed  # the numbers and the limit
    # the recording advice, with its remedy
    assert "warning: the camera moved between frames" in printed and "docs/recording.md" in printed
    # the keys training reads are unchanged
    assert summary["masks"] is False and summary["camera"]["fixed_camera"] is False
    assert isinstance(summary["camera"]["stability"], float)
    # --masks always writes them anyway, and says so
    assert main(["prepare", str(video), str(tmp_path / "out2"), "--masks", "always"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((tmp_path / "out2" / "prepare.json").read_text())
    assert summary["masks"] is True and summary["masks_decision"]["reason"].startswith("--masks always")
    assert (tmp_path / "out2" / "masks" / "masks.json").is_file()
    assert "masks: written to" in printed
    summary = prepare(video, tmp_path / "out3", {"masks": "none"}, log=None)
    assert summary["masks_decision"] == {"written": False, "reason": "--masks none",
                                         "override": summary["masks_decision"]["override"]}


@pytest.mark.parametrize("key, value", [("blur_threshold", float("nan")), ("blur_threshold", -1.0),
                                        ("duplicate_fraction", 2.0), ("duplicate_fraction", float("inf")),
                                        ("duplicate_level", float("nan"))])
def test_the_library_refuses_non_finite_and_out_of_range_settings(tmp_path, key, value):
    with pytest.raises(ValueError, match=key):
        prepare(tmp_path, tmp_path / "out", {key: value}, log=None)
