"""Video or photo folder -> a folder of training frames (``cyclecorr prepare``).

Two streaming passes over the input (a video is decoded twice; nothing but a few numbers per
frame and one small thumbnail is held in memory):

1. **Sharpness** of every candidate frame (every ``stride``-th): variance of the Laplacian of the
   grayscale frame, at most 512 pixels on the long side so values do not depend on resolution.
2. **Selection**: a frame is *blurry* below the blur threshold, a *duplicate* when it differs
   from the last **kept** frame in less than ``duplicate_fraction`` of a 128-pixel grayscale
   thumbnail (a pixel differs when it changed by more than ``duplicate_level`` grey levels after
   removing the global brightness change); otherwise it is kept, resized and written.

The automatic blur threshold is relative to the video: ``blur_fraction`` times the
``blur_percentile``-th percentile of the sharpness of the candidates in a window of
``blur_window`` candidates around the frame (in input order; the whole set when 0), so it
follows slow changes of scene content along a video,
and never below the absolute floor ``blur_min`` (so a video that is blurry throughout is
reported, not quietly kept). ``blur_threshold`` replaces it with a fixed value.

Everything is written into a hidden temporary folder next to the output that is renamed to the
output only when complete; ``prepare.json`` (the summary) is the last file written inside it.
Output layout::

    OUT/images/<name>.png|jpg   kept frames (train on this folder)
    OUT/masks/<name>.png        foreground masks (fixed-camera sets, see cyclecorr.foreground)
    OUT/masks/background.png    the median background, OUT/masks/masks.json its summary
    OUT/contact_sheet.png       thumbnails of (up to ``sheet_max``) kept frames
    OUT/frames.csv              one row per candidate frame: status and the numbers behind it
    OUT/prepare.json            settings, counts, thresholds, camera report
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cyclecorr.conf import merge_conf
from cyclecorr.data.images import (
    IMAGE_EXTENSIONS,
    ImageReadError,
    find_images,
    load_image,
    long_side_size,
    resize_long_side,
    tile_images,
)
from cyclecorr.foreground.io import format_sizes, main_size

default_conf: dict[str, Any] = {
    "stride": 1,  # use every stride-th frame (videos) / image (folders)
    "resize": None,  # long side of the written frames in pixels (only shrinks); None: unchanged
    "max_frames": None,  # stop after this many kept frames
    "blur_threshold": None,  # fixed sharpness threshold; None: automatic (below)
    "blur_fraction": 0.4,
    "blur_percentile": 75.0,
    "blur_window": 31,  # candidates; 0: the whole input
    "blur_min": 15.0,  # absolute floor: heavy blur scores 2-12, sharp photos 100-1200, 7-Scenes frames >= 29
    "duplicate_fraction": 0.002,  # 0 disables duplicate removal
    "duplicate_level": 8.0,  # grey levels (0..255) of the thumbnail
    "image_format": "png",  # "png" or "jpg"
    "jpeg_quality": 95,
    "masks": "auto",  # "auto": when the set looks fixed-camera; "always"; "none"
    "sheet_max": 48,
    "overwrite": False,  # replace an existing output folder written by an earlier prepare
}

ANALYSIS_SIZE = 512
THUMB_SIZE = 128
VIDEO_HINT = "not a video, corrupt, or its codec is not supported by this OpenCV build"


@dataclass
class _Frame:
    index: int  # position in the input (video frame number / image number)
    source: str  # file name, or "frame N" of the video
    image: np.ndarray | None  # H, W, 3 uint8 RGB, None when not decoded or unreadable
    error: str | None = None


def _is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() not in IMAGE_EXTENSIONS + (".txt", ".lst")


def _video_frames(path: Path, stride: int, decode: Callable[[int], bool],
                  seen: dict[str, int] | None = None) -> Iterator[_Frame]:
    """Every ``stride``-th frame of a video; pixels only where ``decode(index)`` (others are only
    grabbed). ``seen["frames"]``: how many frames the video really held, once read to its end."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: cannot open video ({VIDEO_HINT})")
    try:
        index = 0
        while True:
            if not cap.grab():
                break
            if index % stride == 0:
                image = None
                if decode(index):
                    ok, bgr = cap.retrieve()
                    if not ok or bgr is None:
                        raise ValueError(f"{path}: frame {index} could not be decoded ({VIDEO_HINT})")
                    image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                yield _Frame(index, f"frame {index}", image)
            index += 1
        if seen is not None:
            seen["frames"] = index
    finally:
        cap.release()


def _folder_frames(paths: list[Path], root: Path, stride: int, decode: Callable[[int], bool]) -> Iterator[_Frame]:
    for index in range(0, len(paths), stride):
        p = paths[index]
        name = p.relative_to(root).as_posix() if root.is_dir() else p.name
        if not decode(index):
            yield _Frame(index, name, None)
            continue
        try:
            yield _Frame(index, name, load_image(p))
        except ImageReadError as err:
            yield _Frame(index, name, None, error=err.reason)


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian of the grayscale image, shrunk to at most 512 pixels long side."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    gray = resize_long_side(gray, ANALYSIS_SIZE, upscale=False)
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def _thumbnail(image: np.ndarray, size: int = THUMB_SIZE) -> np.ndarray:
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = long_side_size(gray.shape, size)
    # always area averaging, also when enlarging (a thumbnail for frame comparison, not an image)
    return cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)


def change_fraction(thumb: np.ndarray, reference: np.ndarray, level: float) -> float:
    """Fraction of thumbnail pixels that changed by more than ``level`` (global brightness change removed)."""
    if thumb.shape != reference.shape:
        return 1.0
    d = thumb - reference
    return float(np.mean(np.abs(d - np.median(d)) > level))


def _relative_thresholds(values: np.ndarray, conf: dict[str, Any], window: int) -> np.ndarray:
    valid = values[np.isfinite(values)]
    if window <= 0 or window >= len(values):
        ref = np.full(len(values), np.percentile(valid, conf["blur_percentile"]) if len(valid) else np.nan)
    else:
        half = window // 2
        ref = np.array([np.nanpercentile(values[max(0, i - half): i + half + 1], conf["blur_percentile"])
                        if np.isfinite(values[max(0, i - half): i + half + 1]).any() else np.nan
                        for i in range(len(values))])
    return np.maximum(conf["blur_min"], conf["blur_fraction"] * ref)


def blur_thresholds(values: np.ndarray, conf: dict[str, Any], window: int,
                    groups: np.ndarray | None = None) -> np.ndarray:
    """Per-candidate blur thresholds (see the module docstring); NaN values (unreadable) are ignored.

    ``groups`` (one label per candidate, e.g. the frame size): the automatic threshold of a frame
    is computed from the frames of its own group only (the window counts candidates of that
    group), because the variance of the Laplacian depends on the resolution and the framing:
    crops of a view score several times lower than the full frames they were cut from.
    """
    if conf["blur_threshold"] is not None:
        return np.full(len(values), float(conf["blur_threshold"]))
    if groups is None or len(set(groups.tolist())) < 2:
        return _relative_thresholds(values, conf, window)
    out = np.empty(len(values), dtype=np.float64)
    for label in set(groups.tolist()):
        idx = np.flatnonzero(groups == label)
        out[idx] = _relative_thresholds(values[idx], conf, window)
    return out


def _resize_long_side(image: np.ndarray, long_side: int | None) -> np.ndarray:
    return resize_long_side(image, long_side, upscale=False)  # prepare never enlarges frames


class _Sheet:
    """Thumbnails of kept frames, evenly spaced, memory bounded: every other one is dropped when full."""

    def __init__(self, max_items: int, width: int = 160) -> None:
        self.max_items, self.width, self.step, self.items = max(1, max_items), width, 1, []
        self.count = 0

    def add(self, image: np.ndarray, label: str) -> None:
        if self.count % self.step == 0:
            h = max(1, round(image.shape[0] * self.width / image.shape[1]))
            self.items.append((cv2.resize(image, (self.width, h), interpolation=cv2.INTER_AREA), label))
            if len(self.items) > 2 * self.max_items:
                self.items, self.step = self.items[::2], self.step * 2
        self.count += 1

    def write(self, path: Path) -> None:
        items = self.items[:: max(1, int(np.ceil(len(self.items) / self.max_items)))]
        if not items:
            return
        sheet = tile_images([t for t, _ in items], cols=8, gap=4, border=4, labels=[label for _, label in items])
        cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))


def _check_conf(conf: dict[str, Any]) -> None:
    from cyclecorr.checks import check_range

    if conf["blur_threshold"] is not None:
        check_range(conf["blur_threshold"], "blur_threshold", 0)
    check_range(conf["duplicate_fraction"], "duplicate_fraction", 0, 1)
    check_range(conf["duplicate_level"], "duplicate_level", 0, 255)
    if int(conf["stride"]) < 1:
        raise ValueError(f"stride must be >= 1, got {conf['stride']}")
    if conf["resize"] is not None and int(conf["resize"]) < 8:
        raise ValueError(f"resize (long side) must be >= 8 pixels, got {conf['resize']}")
    if conf["max_frames"] is not None and int(conf["max_frames"]) < 1:
        raise ValueError(f"max_frames must be >= 1, got {conf['max_frames']}")
    if conf["image_format"] not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg', got {conf['image_format']!r}")
    if conf["masks"] not in ("auto", "always", "none"):
        raise ValueError(f"masks must be 'auto', 'always' or 'none', got {conf['masks']!r}")


def _prepare_output(out: Path, overwrite: bool) -> Path:
    """Check the output folder and return a fresh hidden temporary folder next to it."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not overwrite:
            raise ValueError(f"{out} already exists and is not empty; choose another folder or pass --overwrite")
        if not (out / "prepare.json").is_file():
            raise ValueError(f"{out} exists but was not written by cyclecorr prepare (no prepare.json); "
                             "refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "images").mkdir(parents=True)
    return tmp


def prepare(source: str | Path, out: str | Path, conf: dict[str, Any] | None = None,
            log: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Turn a video file or a photo folder (or list file) into a training folder.

    Args:
        source: a video file (anything OpenCV's ``VideoCapture`` reads), a folder of images
            (recursive) or a text file listing image paths.
        out: the output folder (layout in the module docstring).
        conf: overrides of :data:`default_conf`.
        log: called with progress lines; ``None`` for silence.

    Returns:
        The summary also written to ``OUT/prepare.json``.

    Raises:
        FileNotFoundError: ``source`` does not exist.
        ValueError: unreadable video, no frames, all frames blurry / unreadable, bad settings, or
            an output folder that exists. Nothing is left at ``out`` then.
    """
    conf = merge_conf(default_conf, conf)
    _check_conf(conf)
    say = log or (lambda _msg: None)
    source, out = Path(source), Path(out)
    if not source.exists():
        raise FileNotFoundError(f"input not found: {source}")
    start = time.time()
    stride = int(conf["stride"])
    kind, fps, reported, frames, seen = _open_input(source, stride)
    indices, sources, values, errors, dims = _sharpness_pass(source, kind, frames)
    frames_read = _frames_read(source, kind, reported, seen, say)
    size_counts, labels, thresholds, blurry = _blur_test(source, kind, stride, indices, values, dims, conf, say)
    summary = _write_output(
        out, conf, lambda tmp: _select_and_write(source, kind, frames, indices, sources, values, thresholds,
                                                 blurry, errors, conf, tmp, say, labels),
        {"input": str(source), "kind": kind, "fps": fps, "frames_reported": reported, "frames_read": frames_read,
         "settings": {k: v for k, v in conf.items() if k != "overwrite"},
         "sizes": dict(sorted(size_counts.items(), key=lambda kv: -kv[1])),
         "sharpness": {q: round(float(np.nanpercentile(values, p)), 2)
                       for q, p in (("p10", 10), ("median", 50), ("p90", 90))}},
        start,
    )
    _report_summary(summary, out, say)
    return summary


def _open_input(source: Path, stride: int) -> tuple[str, float, int, Callable, dict[str, int]]:
    """``(kind, fps, frames reported, frames(decode), seen)`` of a video or an image folder / list:
    ``frames(decode)`` streams the candidates (each pass decodes anew), ``seen["frames"]`` counts the
    frames a video pass actually read. ``ValueError`` for a video OpenCV cannot open."""
    seen: dict[str, int] = {}
    if _is_video(source):
        cap = cv2.VideoCapture(str(source))
        opened = cap.isOpened()
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) if opened else 0.0
        reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if opened else 0
        cap.release()
        if not opened:
            raise ValueError(f"{source}: cannot open video ({VIDEO_HINT})")

        def frames(decode):
            return _video_frames(source, stride, decode, seen)

        return "video", fps, reported, frames, seen
    paths = find_images(source)

    def frames(decode):
        return _folder_frames(paths, source, stride, decode)

    return "folder", 0.0, len(paths), frames, seen


def _sharpness_pass(source: Path, kind: str, frames: Callable) -> tuple[list, list, np.ndarray, dict, list]:
    """Pass 1: ``(indices, sources, sharpness values, errors, dims)`` of every candidate (NaN and
    an error for an unreadable one, ``dims`` as ``"WxH"`` or ``None``). ``ValueError`` when there
    are no candidates or none could be read."""
    indices, sources, sharp, errors, dims = [], [], [], {}, []
    for fr in frames(lambda _i: True):
        indices.append(fr.index)
        sources.append(fr.source)
        if fr.image is None:
            errors[fr.index] = fr.error or "unreadable"
            sharp.append(np.nan)
            dims.append(None)
        else:
            sharp.append(sharpness(fr.image))
            dims.append(f"{fr.image.shape[1]}x{fr.image.shape[0]}")
    if not indices:
        raise ValueError(f"{source}: contains no frames ({VIDEO_HINT})" if kind == "video"
                         else f"{source}: no images")
    values = np.array(sharp, dtype=np.float64)
    if not np.isfinite(values).any():
        raise ValueError(f"{source}: none of the {len(indices)} images could be read "
                         f"(first: {sources[0]}: {errors[indices[0]]})")
    return indices, sources, values, errors, dims


def _frames_read(source: Path, kind: str, reported: int, seen: dict[str, int], say: Callable[[str], None]) -> int:
    """The frames pass 1 read; a warning when a video ends before the count its header announces."""
    frames_read = seen.get("frames", reported) if kind == "video" else reported
    if kind == "video" and 0 < frames_read < reported:
        say(f"warning: {source}: the video ends after {frames_read} of the {reported} frames its header "
            f"announces (truncated or damaged?); {reported - frames_read} frames are missing, prepared from the "
            f"{frames_read} read")
    return frames_read


def _blur_test(source: Path, kind: str, stride: int, indices: list, values: np.ndarray, dims: list,
               conf: dict[str, Any], say: Callable[[str], None]) -> tuple[Counter, np.ndarray, np.ndarray, np.ndarray]:
    """``(size counts, size labels, thresholds, blurry)``: each frame's blur threshold among frames
    of its own size (unreadable ones count as the main size). ``ValueError`` when every readable
    frame is blurry; then says what was found."""
    size_counts = Counter(d for d in dims if d is not None)
    main = main_size(size_counts) if size_counts else None
    labels = np.array([d if d is not None else main for d in dims], dtype=object)
    thresholds = blur_thresholds(values, conf, int(conf["blur_window"]), labels)
    blurry = np.isfinite(values) & (values < thresholds)
    readable = np.isfinite(values)
    if not (readable & ~blurry).any():
        raise ValueError(
            f"{source}: all {int(readable.sum())} readable frames are blurry (sharpness at most "
            f"{np.nanmax(values):.1f}, threshold {np.nanmin(thresholds[readable]):.1f}); pass "
            f"--blur-threshold with a lower value (e.g. {0.5 * np.nanmax(values):.1f}) to keep them")
    say(f"{source}: {len(indices)} candidate frames ({kind}, stride {stride}), "
        f"sharpness median {np.nanmedian(values):.1f}, {int(blurry.sum())} below the blur threshold")
    if len(size_counts) > 1:
        say(f"{source}: frames of {len(size_counts)} different sizes: {format_sizes(size_counts)}; "
            "the blur test compares each frame with frames of its own size, the camera test uses "
            f"the {main} frames only")
    return size_counts, labels, thresholds, blurry


def _write_output(out: Path, conf: dict[str, Any], select_and_write: Callable[[Path], dict[str, Any]],
                  details: dict[str, Any], start: float) -> dict[str, Any]:
    """Pass 2 into a hidden temporary folder beside ``out``: ``select_and_write(tmp)`` gives the
    summary, ``details`` and the time taken are added, ``prepare.json`` is written last, then the
    folder replaces ``out``. Any failure removes the temporary folder."""
    target = out.resolve()  # "." or "dir/.." must still give a sibling temporary folder
    tmp = _prepare_output(target, conf["overwrite"])
    try:
        summary = select_and_write(tmp)
        summary.update({
            **details,
            "seconds": round(time.time() - start, 2),
            "complete": True,
        })
        (tmp / "prepare.json").write_text(json.dumps(summary, indent=2))  # last file: marks completion
        if target.exists():
            old = target.parent / f".{target.name}.old-{os.getpid()}"
            target.rename(old)
            tmp.rename(target)
            shutil.rmtree(old)
        else:
            tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def _report_summary(summary: dict[str, Any], out: Path, say: Callable[[str], None]) -> None:
    """The closing lines: counts, the camera test, the masks decision, recording advice, empty masks."""
    c = summary["counts"]
    say(f"kept {c['kept']} of {c['candidates']} frames (blurry {c['blurry']}, duplicate {c['duplicate']}, "
        f"unreadable {c['unreadable']}, after max-frames {c['after_max_frames']}) -> {out / 'images'}")
    cam, decision = summary["camera"], summary["masks_decision"]
    if cam is not None:
        other = (f"; {cam['frames_other_size']} frames of other sizes left out of the test"
                 if cam.get("frames_other_size") else "")
        say(f"camera: {'fixed' if cam['fixed_camera'] else 'moving'} ({_camera_numbers(cam)}{other})")
    where = f" to {out / 'masks'}" if decision["written"] else ""
    say(f"masks: {'written' + where if decision['written'] else 'not written'} ({decision['reason']}); "
        f"{decision['override']}")
    for line in recording_advice(summary):
        say(f"warning: {line}")
    if summary.get("empty_masks"):
        empty = summary["empty_masks"]
        shown = ", ".join(empty[:10]) + (f" and {len(empty) - 10} more" if len(empty) > 10 else "")
        say(f"masks: {len(empty)} of {summary['num_images']} masks are empty (no foreground pixel): {shown}")


def recording_advice(summary: dict[str, Any]) -> list[str]:
    """Warnings, each with its remedy, when the recording is not what training gains from: one
    fixed camera watching objects that change place between frames (docs/recording.md)."""
    cam, objects = summary.get("camera"), summary.get("objects")
    out = []
    if cam is not None and not cam["fixed_camera"]:
        out.append("the camera moved between frames; cyclecorr's training gains where one fixed camera watches "
                   "objects re-arranged between frames, and a moving camera over one static arrangement gave no "
                   "gain in our measurements: record with the camera on a stand and move the objects "
                   "(docs/recording.md)")
    if objects is not None and not objects["moved"]:
        out.append(f"the objects seem not to move between frames ({objects['reason']}); training learns from "
                   "objects that change place: move, turn and re-arrange them between frames (docs/recording.md)")
    return out


def _camera_numbers(cam: dict[str, Any], short: bool = False) -> str:
    """The camera test's numbers, limits and margins (:func:`cyclecorr.foreground.background.describe_camera`)."""
    from cyclecorr.foreground.background import camera_verdict, describe_camera

    return describe_camera(camera_verdict(cam), short)


def _masks_decision(mode: str, camera: dict[str, Any] | None, kept: int) -> dict[str, Any]:
    """Whether masks are written, why (with the numbers) and how to change it."""
    if mode == "none":
        return {"written": False, "reason": "--masks none",
                "override": "--masks auto writes them when the camera looks fixed, --masks always writes them anyway"}
    if camera is None:
        return {"written": False, "reason": f"only {kept} kept frame{'s' if kept != 1 else ''}; the camera "
                                            "test and masks need at least 3",
                "override": "keep more frames (lower --blur-threshold or --duplicate-threshold)"}
    if mode == "always":
        verdict = "fixed" if camera["fixed_camera"] else "moving"
        return {"written": True, "reason": f"--masks always (the camera test says {verdict}: "
                                           f"{_camera_numbers(camera, short=True)}); "
                                           "cyclecorr train on this folder uses them with the fixed-camera recipe",
                "override": "--masks auto writes them only when the camera looks fixed, --masks none never"}
    if camera["fixed_camera"]:
        return {"written": True, "reason": f"fixed camera ({_camera_numbers(camera, short=True)})",
                "override": "--masks none skips them"}
    return {"written": False, "reason": f"moving camera ({_camera_numbers(camera, short=True)})",
            "override": "--masks always writes them anyway and makes cyclecorr train use them with the fixed-camera "
                        "recipe (for a fixed camera the test missed, e.g. objects covering most of the frame), "
                        "--masks none never"}


def _select_and_write(source, kind, frames, indices, sources, values, thresholds, blurry, errors, conf,
                      tmp: Path, say, labels) -> dict[str, Any]:
    """Pass 2: drop blurry / duplicate frames, write the kept ones, the CSV, the sheet and masks."""
    pos = {idx: k for k, idx in enumerate(indices)}
    ext = conf["image_format"]
    params = [cv2.IMWRITE_JPEG_QUALITY, int(conf["jpeg_quality"])] if ext == "jpg" else []
    max_frames = conf["max_frames"]
    counts: Counter = Counter()
    sheet = _Sheet(conf["sheet_max"])
    last_thumb: np.ndarray | None = None
    written: list[Path] = []
    written_labels: list[str] = []  # the size of the frame each written file came from
    seen = 0
    names: set[str] = set()
    with open(tmp / "frames.csv", "w", newline="") as fh:
        rows = csv.writer(fh)
        rows.writerow(["index", "source", "status", "sharpness", "blur_threshold", "change", "output"])

        def decode(i: int) -> bool:  # blurry and unreadable frames are known from pass 1
            k = pos.get(i)
            return k is not None and not blurry[k] and i not in errors and \
                (max_frames is None or len(written) < max_frames)

        for fr in frames(decode):
            k = pos.get(fr.index)
            if k is None:
                raise ValueError(f"{source}: the second read returned frame {fr.index}, not seen in the first "
                                 "(the file changed while being read?)")
            seen += 1
            change, output = "", ""
            if fr.index in errors:
                status = "unreadable"
            elif blurry[k]:
                status = "blurry"
            elif max_frames is not None and len(written) >= max_frames:
                status = "after_max_frames"
            elif fr.image is None:
                raise ValueError(f"{source}: {fr.source} could not be decoded on the second read")
            else:
                thumb = _thumbnail(fr.image)
                frac = 1.0 if last_thumb is None else change_fraction(thumb, last_thumb, conf["duplicate_level"])
                change = f"{frac:.5f}"
                if last_thumb is not None and frac < conf["duplicate_fraction"]:
                    status = "duplicate"
                else:
                    status = "kept"
                    last_thumb = thumb
                    if kind == "video":
                        name = f"frame_{fr.index:06d}"
                    else:
                        name = "_".join(Path(fr.source).with_suffix("").parts)
                        if name in names or name == "background":  # a.jpg and a.png; masks/background.png
                            name = f"{name}_{fr.index:06d}"
                    names.add(name)
                    path = tmp / "images" / f"{name}.{ext}"
                    img = _resize_long_side(fr.image, conf["resize"])
                    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params):
                        raise OSError(f"{path}: could not write frame")
                    written.append(path)
                    written_labels.append(str(labels[k]))
                    output = f"images/{path.name}"
                    sheet.add(img, name)
            counts[status] += 1
            sharp = "" if not np.isfinite(values[k]) else f"{values[k]:.2f}"
            rows.writerow([fr.index, fr.source, status if status != "unreadable" else f"unreadable: {errors[fr.index]}",
                           sharp, f"{thresholds[k]:.2f}", change, output])
    if seen != len(indices):
        raise ValueError(f"{source}: the second read gave {seen} frames, the first {len(indices)} "
                         "(a truncated or variable video?)")
    sheet.write(tmp / "contact_sheet.png")
    counts = {key: int(counts.get(key, 0)) for key in ("kept", "blurry", "duplicate", "unreadable", "after_max_frames")}
    counts["candidates"] = len(indices)

    camera, empty_masks, objects = None, [], None
    if len(written) >= 3:
        from cyclecorr.foreground import camera_report, compute_masks, read_mask
        from cyclecorr.foreground.masks import object_motion

        # grouped by the original frame size: after --resize, crops and full frames can have
        # the same file size
        camera = camera_report(written, groups=written_labels)
    elif conf["masks"] == "always":
        raise ValueError(f"{source}: masks need at least 3 kept frames (the camera test and the background "
                         f"model), got {len(written)}; keep more frames (lower --blur-threshold or "
                         "--duplicate-threshold)")
    decision = _masks_decision(conf["masks"], camera, len(written))
    if decision["written"]:
        say(f"computing foreground masks for {len(written)} frames")
        mask_summary = compute_masks(written, tmp / "masks", groups=written_labels)
        empty_masks = mask_summary["empty_masks"]
        objects = object_motion([read_mask(tmp / "masks" / f"{p.stem}.png") for p in written])
        if mask_summary["resized_background"]:
            rare = mask_summary["resized_background"]
            say(f"masks: {len(rare)} frames have a size with fewer than 3 frames and were compared with the "
                f"{mask_summary['image_size']} background resized (unreliable if they are crops): "
                + ", ".join(rare[:10]) + (f" and {len(rare) - 10} more" if len(rare) > 10 else ""))
    return {"counts": counts, "camera": camera, "masks": decision["written"], "masks_mode": conf["masks"],
            "masks_decision": decision, "empty_masks": empty_masks, "objects": objects,
            "blur_threshold": {"mode": "fixed" if conf["blur_threshold"] is not None else "auto",
                               "median": round(float(np.nanmedian(thresholds)), 2)},
            "images": "images", "num_images": len(written)}
