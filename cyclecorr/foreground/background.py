"""Background model of a fixed-camera image set, and a test of whether the camera was fixed.

With one fixed camera and objects re-arranged between frames, every pixel shows the static scene
in most frames, so the per-pixel median over frames is the empty scene (as long as no object stays
at the same place in more than half of the frames). The median is taken over a bounded random
subset of the frames, so memory stays at ``max_frames * H * W * 3`` bytes whatever the set size
(50 frames of 640x480 are 46 MB; pass ``size`` to work on smaller copies of large frames).

Whether the camera was fixed is judged on small blurred copies of the frames by two numbers:

* **shift**: how far the frames lie from the set's central view, in descriptor cells (stride-8
  cells of the training resolution, the unit the static-background shortcut works in). Dense
  optical flow from one real frame to every frame, minus its per-pixel median over frames, gives
  each frame's displacement from the central view at every textured pixel; translation,
  rotation, zoom and parallax all count, and objects moving through part of the frame are
  outvoted by the median over pixels. The set's shift is the median frame's. The limit, one
  cell, was set by training (docs/foreground.md): the fixed-camera recipe still trained above
  the untrained start with every frame one cell from the central view, and fell below it at two.
* **stability**: how well the median background explains the frames once aligned by their
  displacement: the fraction of pixels within ``tolerance`` of it after matching each frame's
  exposure (a gain and an offset per channel), medianed over frames. A fixed camera scores about
  one minus the area of the objects; where it falls below 0.4 the median is no background the
  masks could be computed from (a camera moving so much that the flow is lost scores 0.1-0.5).

A set is fixed-camera when the shift is within the limit **and** stability is at least 0.4.
Each verdict comes with its margins to the limits; one nearer than the stated margins
(0.25 cells, 0.05 stability) is reported as uncertain.
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from cyclecorr.data.images import long_side_size, stretch_to
from cyclecorr.foreground.io import format_sizes, image_size, iter_rgb, main_size, size_label

ImageSource = Sequence[str | Path | np.ndarray] | Iterable[str | Path | np.ndarray]

# Labelled benchmark: benchmarks/camera_calibration.py (table in benchmarks/README.md).
DEFAULT_STABILITY_THRESHOLD = 0.4
# Camera motion limit in stride-8 descriptor cells of the training resolution, set by training
# (benchmarks/camera_motion.py, table in docs/foreground.md): with every frame moved by up to one
# cell the fixed-camera recipe still trained above the untrained start; at two cells it fell below.
DEFAULT_MAX_SHIFT_CELLS = 1.0
DEFAULT_LONG_SIDE = 640  # the default training size's long side (480 x 640); the cpu preset's is 320
STRIDE = 8
# A verdict this close to a limit is reported as uncertain.
MARGIN_CELLS = 0.25
MARGIN_STABILITY = 0.05


def _subset(images: ImageSource, max_frames: int, size: tuple[int, int] | None, seed: int,
            long_side: int | None = None, info: dict | None = None,
            groups: Sequence[str] | None = None) -> np.ndarray:
    """Load at most ``max_frames`` frames (random subset) of the most common size as a
    ``K, H, W, 3`` uint8 stack.

    Frames of other sizes (crops mixed with full frames, another camera) would be resized onto
    the main ones and look like a moving camera, so only the frames of the most common
    ``(height, width)`` are used; the others are counted in ``info["frames_other_size"]``. When no
    size has 3 frames, all frames are resized to the most common size (``info["sizes_resized"]``).
    A sequence of paths is grouped from the file headers and subsampled by index, so only the
    chosen frames are decoded. An iterator is read once with reservoir sampling per size, holding
    at most ``max_frames`` frames of each size. The frames are resized to ``size`` (height,
    width), by default their own size (or, with ``long_side``, that size scaled to the given long
    side). ``groups`` (one label per image, e.g. the size of the frame a resized file came from)
    replaces the sizes as the grouping.
    """
    if max_frames < 3:
        raise ValueError(f"max_frames must be >= 3 for a median background, got {max_frames}")
    rng = np.random.default_rng(seed)

    def target_for(hw: tuple[int, int]) -> tuple[int, int]:
        if size is not None:
            return int(size[0]), int(size[1])
        h, w = hw
        if long_side is not None:
            h, w = long_side_size((h, w), long_side)
        return h, w

    if isinstance(images, (Sequence, np.ndarray)) and not isinstance(images, (str, bytes)):
        n = len(images)
        if n < 3:
            raise ValueError(f"need at least 3 frames for a background model, got {n}")
        dims = [image_size(images[i]) for i in range(n)]
        labels = list(groups) if groups is not None else [size_label(d) for d in dims]
        if len(labels) != n:
            raise ValueError(f"groups: {len(labels)} labels for {n} images")
        counts = Counter(labels)
        main = main_size(counts)
        resized = counts[main] < 3 and len(counts) > 1
        pool = np.arange(n) if resized else np.array([i for i in range(n) if labels[i] == main])
        idx = np.sort(rng.choice(pool, size=min(len(pool), max_frames), replace=False))
        target = target_for(Counter(dims[i] for i in pool).most_common(1)[0][0])
        frames = [stretch_to(img, target) for img in iter_rgb(images[i] for i in idx)]
    else:
        by_group: dict[str, list] = {}  # label -> [frames, count, target]
        for k, img in enumerate(iter_rgb(images)):
            hw = (int(img.shape[0]), int(img.shape[1]))
            label = groups[k] if groups is not None else size_label(hw)
            group = by_group.setdefault(label, [[], 0, target_for(hw)])
            kept, seen, target = group
            if len(kept) < max_frames:
                kept.append(stretch_to(img, target))
            else:  # reservoir sampling: every frame seen so far is kept with equal probability
                j = int(rng.integers(0, seen + 1))
                if j < max_frames:
                    kept[j] = stretch_to(img, target)
            group[1] += 1
        n = sum(g[1] for g in by_group.values())
        if n < 3:
            raise ValueError(f"need at least 3 frames for a background model, got {n}")
        counts = Counter({label: g[1] for label, g in by_group.items()})
        main = main_size(counts)
        resized = counts[main] < 3 and len(counts) > 1
        if resized:
            target = by_group[main][2]
            frames = [stretch_to(f, target) for g in by_group.values() for f in g[0]]
            if len(frames) > max_frames:
                frames = [frames[i] for i in np.sort(rng.choice(len(frames), max_frames, replace=False))]
        else:
            frames = by_group[main][0]
    if info is not None:
        info.update({"size": main, "sizes": dict(counts), "sizes_resized": bool(resized),
                     "frames_other_size": 0 if resized else int(n - counts[main])})
    return np.stack(frames)


def _median(stack: np.ndarray, rows_per_chunk: int = 64) -> np.ndarray:
    """Per-pixel median of a ``K, H, W, C`` uint8 stack, in row chunks to bound temporary memory."""
    out = np.empty(stack.shape[1:], dtype=np.uint8)
    for r in range(0, stack.shape[1], rows_per_chunk):
        out[r:r + rows_per_chunk] = np.rint(np.median(stack[:, r:r + rows_per_chunk], axis=0))
    return out


def estimate_background(images: ImageSource, size: tuple[int, int] | None = None,
                        max_frames: int = 50, seed: int = 0, groups: Sequence[str] | None = None) -> np.ndarray:
    """Per-pixel median background of a fixed-camera set.

    Args:
        images: image paths or ``H, W, 3`` arrays (uint8, or float in [0, 1]); a sequence or any
            iterator (read once).
        size: ``(height, width)`` of the background; frames are resized to it. Default: the
            most common frame size. Only frames of the most common size are used (frames of
            other sizes, e.g. crops, are left out; all are used, resized, when no size has 3).
        max_frames: the median uses a random subset of at most this many frames (memory bound
            ``max_frames * height * width * 3`` bytes).
        seed: seed of the random subset.

    Returns:
        ``H, W, 3`` uint8 RGB background.
    """
    return _median(_subset(images, max_frames, size, seed, groups=groups))


def _thumbnails(images: ImageSource, max_frames: int, thumb_size: int, seed: int,
                info: dict | None = None, groups: Sequence[str] | None = None) -> np.ndarray:
    stack = _subset(images, max_frames, None, seed, long_side=thumb_size, info=info, groups=groups)
    # a light blur so sensor noise and JPEG blocks do not count as change
    return np.stack([cv2.GaussianBlur(f, (0, 0), 1.0) for f in stack])


def frame_stability(stack: np.ndarray, background: np.ndarray, tolerance: float = 0.06) -> np.ndarray:
    """Fraction of each frame's pixels explained by ``background``.

    Args:
        stack: ``K, H, W, 3`` uint8 frames; background: ``H, W, 3`` uint8.
        tolerance: largest per-channel difference, in [0, 1] units, that still counts as background
            (after matching the frame's exposure, a gain and an offset per channel).

    Returns:
        ``K`` fractions in [0, 1].
    """
    # each frame's exposure, per channel: a gain (median ratio to the background) and an offset
    # (median difference after the gain), both medians so the objects, a minority, do not count
    frames = stack.reshape(stack.shape[0], -1, 3).astype(np.float32)
    bg = background.reshape(-1, 3).astype(np.float32)
    gain = np.clip(np.median((frames + 8.0) / (bg[None] + 8.0), axis=1), 0.25, 4.0)  # K, 3
    offset = np.median(frames - gain[:, None, :] * bg[None], axis=1)  # K, 3
    dev = np.abs(frames - gain[:, None, :] * bg[None] - offset[:, None, :]).max(axis=-1)
    return (dev <= tolerance * 255.0).reshape(stack.shape[0], -1).mean(axis=1)


def _matched_exposure(gray: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``gray`` (``K, H, W`` float32) with each frame's exposure matched to ``target`` by a gain and
    an offset, both from medians over pixels (the objects, a minority, do not count)."""
    gain = np.clip(np.median((gray + 8.0) / (target[None] + 8.0), axis=(1, 2)), 0.25, 4.0)
    offset = np.median(gray - gain[:, None, None] * target[None], axis=(1, 2))
    return (gray - offset[:, None, None]) / gain[:, None, None]


def frame_motion(stack: np.ndarray, tolerance: float = 12.0, corner_quantile: float = 80.0,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """How far each frame's background lies from the set's central view, in pixels.

    One real frame is the reference: the one closest to the per-pixel median, so with few objects
    in it (a median of frames that moved in different directions is a smear, and a 2-pixel jitter
    measured against it read 0.15 pixels). Motion is read at the pixels with strong two-way
    texture (corners: the top fifth of the median background's smallest structure-tensor
    eigenvalue; a grain or edge fixes motion in one direction only) where the reference shows
    the background (close to the median). At each such pixel and frame, two hypotheses compete:
    the pixel did not move, or it moved by OpenCV's dense DIS optical flow (coarse to fine, so
    shifts of many pixels are found); the one whose colour matches the reference better wins, and
    a pixel neither explains within ``tolerance`` grey levels (an object passing) is left out.
    A fixed camera whose many objects pull the flow astray is thus still read as still, and a
    moving one as moving. The per-pixel median of these displacements over frames is the way from
    the reference to the central view; each frame's displacement minus it, medianed over the
    pixels, says how far that frame lies from the central view: translation, rotation, zoom and
    parallax all count.

    Args:
        stack: ``K, H, W, 3`` uint8 frames.
        tolerance: grey levels (of 255) within which a hypothesis explains a pixel.
        corner_quantile: percentile of the corner strength above which pixels are read.

    Returns:
        ``K, 2`` median displacements ``(dx, dy)`` and ``K`` median distances, in pixels (NaN for
        a frame with no pixel explained).
    """
    gray = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in stack]).astype(np.float32)
    median = np.median(gray, axis=0)
    gray = _matched_exposure(gray, median)
    r = int(np.argmin(np.abs(gray - median[None]).mean(axis=(1, 2))))
    ref = gray[r]
    corner = cv2.cornerMinEigenVal(median, 5)
    chosen = (corner >= np.percentile(corner, corner_quantile)) & (np.abs(ref - median) <= tolerance)
    if chosen.mean() < 0.05:  # the median is a smear (a moving camera): the reference's corners
        corner = cv2.cornerMinEigenVal(ref, 5)
        chosen = corner >= np.percentile(corner, corner_quantile)
    ys, xs = np.nonzero(chosen)
    u8 = np.clip(np.rint(gray), 0, 255).astype(np.uint8)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    moves = np.full((len(gray), len(ys), 2), np.nan, np.float32)
    for i, g in enumerate(gray):
        flow = dis.calc(u8[r], u8[i], None)[ys, xs]
        at = cv2.remap(g, (xs + flow[:, 0]).astype(np.float32)[None], (ys + flow[:, 1]).astype(np.float32)[None],
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101).ravel()
        still, moved = np.abs(g[ys, xs] - ref[ys, xs]), np.abs(at - ref[ys, xs])
        flow[still <= moved] = 0.0
        flow[np.minimum(still, moved) > tolerance] = np.nan
        moves[i] = flow
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pixels or frames with nothing explained
        moves -= np.nanmedian(moves, axis=0)[None]
        return np.nanmedian(moves, axis=1), np.nanmedian(np.hypot(moves[..., 0], moves[..., 1]), axis=1)


def tiled_shift(stack: np.ndarray, background: np.ndarray | None = None) -> float:
    """Median over frames of each frame's distance from the central view (:func:`frame_motion`),
    in pixels (``background`` is not needed and kept for callers that pass it)."""
    distances = frame_motion(stack)[1]
    return float(np.median(distances[np.isfinite(distances)])) if np.isfinite(distances).any() else float("inf")


def shift_in_cells(shift: float, long_side: int, stride: int = STRIDE) -> float:
    """A shift given as a fraction of the image's long side, in descriptor cells of a training
    resolution with that ``long_side`` (a cell is ``stride`` pixels there)."""
    return float(shift) * long_side / stride


def camera_verdict(report: dict, long_side: int | None = None) -> dict:
    """The fixed-camera verdict of a :func:`camera_report` at another training long side: the
    report's numbers with ``shift_cells``, ``long_side``, the margins and ``fixed_camera`` recomputed."""
    long_side = int(long_side or report.get("long_side") or DEFAULT_LONG_SIDE)
    cells = shift_in_cells(report["shift"], long_side)
    limit = float(report.get("max_shift_cells", DEFAULT_MAX_SHIFT_CELLS))
    out = dict(report)
    out.update({
        "long_side": long_side,
        "shift_cells": round(cells, 4),
        "max_shift_cells": limit,
        "shift_margin_cells": round(limit - cells, 4),
        "stability_margin": round(report["stability"] - report["threshold"], 4),
        "fixed_camera": bool(report["stability"] >= report["threshold"] and cells <= limit),
    })
    # the margin of the decision, in units of the stated margins: for "fixed" the nearer of the
    # two limits, for "moving" the farther one it crossed (one crossing is enough)
    units = (out["stability_margin"] / MARGIN_STABILITY, out["shift_margin_cells"] / MARGIN_CELLS)
    decisive = min(units) if out["fixed_camera"] else -min(u for u in units if u < 0)
    out["close_to_limit"] = bool(decisive < 1.0)
    return out


def describe_camera(report: dict, short: bool = False) -> str:
    """``stability 0.950 >= 0.4, shift 0.030 <= 1 cells of 8 px at a training long side of 320 px
    (margins +0.550 and +0.970 cells)``: the numbers, limits and margins of a
    :func:`camera_verdict`. ``short``: only the comparisons that decide (``shift 8.942 > 1 cells``)."""
    stable = report["stability"] >= report["threshold"]
    still = report["shift_cells"] <= report["max_shift_cells"]
    parts = {"stability": f"stability {report['stability']:.3f} {'>=' if stable else '<'} {report['threshold']}",
             "shift": f"shift {report['shift_cells']:.3f} {'<=' if still else '>'} {report['max_shift_cells']:g} cells"}
    if short:
        failed = [parts[k] for k, ok in (("stability", stable), ("shift", still)) if not ok]
        text = ", ".join(failed or parts.values())
    else:
        text = (f"{parts['stability']}, {parts['shift']} of {STRIDE} px at a training long side of "
                f"{report['long_side']} px (margins {report['stability_margin']:+.3f} and "
                f"{report['shift_margin_cells']:+.3f} cells)")
    if report.get("close_to_limit"):
        text += "; close to a limit, so the verdict is uncertain"
    return text


def camera_report(images: ImageSource, max_frames: int = 50, thumb_size: int = 256,
                  tolerance: float = 0.06, seed: int = 0,
                  threshold: float = DEFAULT_STABILITY_THRESHOLD,
                  max_shift_cells: float = DEFAULT_MAX_SHIFT_CELLS, long_side: int = DEFAULT_LONG_SIDE,
                  groups: Sequence[str] | None = None) -> dict:
    """Stability, shift and the fixed-camera verdict of a set (see the module docstring).

    Computed on copies with long side ``thumb_size`` of a random subset of at most ``max_frames``
    frames. The shift limit is in descriptor cells of a training resolution whose long side is
    ``long_side`` (``cyclecorr train`` re-judges at its own size with :func:`camera_verdict`).

    Returns:
        ``{"fixed_camera": bool, "stability": float, "shift": float, "shift_cells": float,
        "threshold": float, "max_shift_cells": float, "long_side": int, "stability_margin": float,
        "shift_margin_cells": float, "close_to_limit": bool, "frames_used": int, "image_size": "WxH",
        "frames_other_size": int, "sizes_resized": bool, "sizes": str | None}``; ``shift`` is the
        median frame's distance from the set's central view as a fraction of the long side,
        ``shift_cells`` the same in cells. The margins are the distances to the limits (positive on
        the fixed side). The decision uses only the frames of the most common size
        (``image_size``); ``frames_other_size`` frames of other sizes were left out, ``sizes`` lists
        all sizes when there are several (None otherwise), ``sizes_resized`` is true when no size
        had 3 frames and all were resized to the most common size instead. ``groups`` (one label
        per image) replaces the image sizes as the grouping: ``cyclecorr prepare`` passes the size
        of the frame each written (possibly resized) file came from.
    """
    info: dict = {}
    stack = _thumbnails(images, max_frames, thumb_size, seed, info, groups)
    offsets, motion = frame_motion(stack)
    offsets = np.nan_to_num(offsets)
    # stability is judged on the frames aligned by their offsets: a translation is measured by
    # the shift, stability is left to see what a translation does not explain
    aligned = np.stack([cv2.warpAffine(f, np.float32([[1, 0, -dx], [0, 1, -dy]]), (f.shape[1], f.shape[0]),
                                       flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)
                        for f, (dx, dy) in zip(stack, offsets)])
    background = _median(aligned)
    stability = float(np.median(frame_stability(aligned, background, tolerance)))
    known = motion[np.isfinite(motion)]
    shift = (float(np.median(known)) if known.size else float("inf")) / max(background.shape[:2])
    report = {
        "stability": round(stability, 4),
        "shift": round(shift, 6),
        "threshold": threshold,
        "max_shift_cells": float(max_shift_cells),
        "frames_used": int(stack.shape[0]),
        "image_size": info["size"],
        "frames_other_size": info["frames_other_size"],
        "sizes_resized": info["sizes_resized"],
        "sizes": format_sizes(info["sizes"]) if len(info["sizes"]) > 1 else None,
    }
    verdict = camera_verdict(report, long_side)
    return {"fixed_camera": verdict.pop("fixed_camera"), **verdict}


def camera_stability(images: ImageSource, **kwargs) -> float:
    """Stability of a set: ~1 for a fixed camera, low when it moved (see :func:`camera_report`)."""
    return camera_report(images, **kwargs)["stability"]


def is_fixed_camera(images: ImageSource, threshold: float = DEFAULT_STABILITY_THRESHOLD,
                    **kwargs) -> tuple[bool, float]:
    """``(fixed, stability)``: fixed when stability >= ``threshold`` and the shift is small.

    ``kwargs`` go to :func:`camera_report` (``max_shift_cells``, ``long_side``, ``max_frames``, ...).
    """
    report = camera_report(images, threshold=threshold, **kwargs)
    return report["fixed_camera"], report["stability"]
