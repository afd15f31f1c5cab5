"""Background model of a fixed-camera image set, and a test of whether the camera was fixed.

With one fixed camera and objects re-arranged between frames, every pixel shows the static scene
in most frames, so the per-pixel median over frames is the empty scene (as long as no object stays
at the same place in more than half of the frames). The median is taken over a bounded random
subset of the frames, so memory stays at ``max_frames * H * W * 3`` bytes whatever the set size
(50 frames of 640x480 are 46 MB; pass ``size`` to work on smaller copies of large frames).

Whether the camera was fixed is judged on small blurred copies of the frames by two numbers:

* **stability**: how well the median explains the frames themselves, the fraction of pixels whose
  colour is within ``tolerance`` of the median (after removing each frame's global colour offset,
  i.e. exposure changes), medianed over frames. A fixed camera with small moving objects scores
  close to 1 (one minus the object area); a moving camera turns the median into a smear that
  explains only flat regions, and scores low.
* **shift**: how far each frame is translated against the median, by phase correlation in each
  tile of a 3 x 3 grid; the frame's shift is the median of its nine tile translations (the
  tiles an object moved through are outvoted by the static ones; a moving camera shifts them
  all), the set's the median over frames, as a fraction of the long side. Stability alone misses
  small motion (a camera drifting by a pixel or two smears only edges); the static part of a
  fixed-camera frame aligns with the median to a small fraction of a pixel. One phase
  correlation over the whole frame was biased by large moving objects (0.0014 on the
  simulator's fixed-camera set, whose objects change 21% of the pixels, against 0.0019 for a
  camera drifting by 0.25% of the image); the tile median gives 0.00001 and 0.0017 there.

A set is fixed-camera when stability is high **and** shift is small.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from cyclecorr.data.images import long_side_size
from cyclecorr.foreground.io import format_sizes, image_size, iter_rgb, main_size, resize_to, size_label

ImageSource = Sequence[str | Path | np.ndarray] | Iterable[str | Path | np.ndarray]

# Calibrated by benchmarks/camera_calibration.py (table in docs/foreground.md): fixed sets with
# objects covering 1% to 33% of the image scored stability 0.99 to 0.69 and shift <= 0.0002; a
# camera drifting by at most 0.25% of the image per frame scored shift >= 0.0017, the simulator's
# jittered camera 0.001; larger motion scored stability <= 0.61 (7-Scenes, 600 frames: 0.10).
DEFAULT_STABILITY_THRESHOLD = 0.6
DEFAULT_MAX_SHIFT = 0.0005
SHIFT_TILES = 3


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
        frames = [resize_to(img, target) for img in iter_rgb(images[i] for i in idx)]
    else:
        by_group: dict[str, list] = {}  # label -> [frames, count, target]
        for k, img in enumerate(iter_rgb(images)):
            hw = (int(img.shape[0]), int(img.shape[1]))
            label = groups[k] if groups is not None else size_label(hw)
            group = by_group.setdefault(label, [[], 0, target_for(hw)])
            kept, seen, target = group
            if len(kept) < max_frames:
                kept.append(resize_to(img, target))
            else:  # reservoir sampling: every frame seen so far is kept with equal probability
                j = int(rng.integers(0, seen + 1))
                if j < max_frames:
                    kept[j] = resize_to(img, target)
            group[1] += 1
        n = sum(g[1] for g in by_group.values())
        if n < 3:
            raise ValueError(f"need at least 3 frames for a background model, got {n}")
        counts = Counter({label: g[1] for label, g in by_group.items()})
        main = main_size(counts)
        resized = counts[main] < 3 and len(counts) > 1
        if resized:
            target = by_group[main][2]
            frames = [resize_to(f, target) for g in by_group.values() for f in g[0]]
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
            (after subtracting the frame's median difference per channel, i.e. its exposure offset).

    Returns:
        ``K`` fractions in [0, 1].
    """
    diff = stack.astype(np.int16) - background.astype(np.int16)[None]
    offset = np.median(diff.reshape(diff.shape[0], -1, 3), axis=1)  # K, 3
    dev = np.abs(diff - np.rint(offset)[:, None, None, :].astype(np.int16)).max(axis=-1)
    return (dev <= tolerance * 255.0).reshape(stack.shape[0], -1).mean(axis=1)


def tiled_shift(stack: np.ndarray, background: np.ndarray, tiles: int = SHIFT_TILES) -> float:
    """Median over frames of each frame's translation against ``background``, in pixels: per frame
    the median of the phase-correlation translations of ``tiles x tiles`` tiles."""
    bg = cv2.cvtColor(background, cv2.COLOR_RGB2GRAY).astype(np.float32)
    h, w = bg.shape[0] // tiles, bg.shape[1] // tiles
    window = cv2.createHanningWindow((w, h), cv2.CV_32F)
    boxes = [(slice(i * h, (i + 1) * h), slice(j * w, (j + 1) * w)) for i in range(tiles) for j in range(tiles)]
    per_frame = []
    for frame in stack:
        gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float32)
        moves = np.array([cv2.phaseCorrelate(bg[b], gray[b], window)[0] for b in boxes])
        per_frame.append(np.hypot(*np.median(moves, axis=0)))
    return float(np.median(per_frame))


def camera_report(images: ImageSource, max_frames: int = 50, thumb_size: int = 256,
                  tolerance: float = 0.06, seed: int = 0,
                  threshold: float = DEFAULT_STABILITY_THRESHOLD,
                  max_shift: float = DEFAULT_MAX_SHIFT, groups: Sequence[str] | None = None) -> dict:
    """Stability, shift and the fixed-camera verdict of a set (see the module docstring).

    Computed on copies with long side ``thumb_size`` of a random subset of at most ``max_frames``
    frames.

    Returns:
        ``{"fixed_camera": bool, "stability": float, "shift": float, "threshold": float,
        "max_shift": float, "frames_used": int, "image_size": "WxH", "frames_other_size": int,
        "sizes_resized": bool, "sizes": str | None}``; ``shift`` is a fraction of the long side.
        The decision uses only the frames of the most common size (``image_size``);
        ``frames_other_size`` frames of other sizes were left out, ``sizes`` lists all sizes
        when there are several (None otherwise), ``sizes_resized`` is true when no size had 3
        frames and all were resized to the most common size instead. ``groups`` (one label per
        image) replaces the image sizes as the grouping: ``cyclecorr prepare`` passes the size of
        the frame each written (possibly resized) file came from.
    """
    info: dict = {}
    stack = _thumbnails(images, max_frames, thumb_size, seed, info, groups)
    background = _median(stack)
    stability = float(np.median(frame_stability(stack, background, tolerance)))
    shift = tiled_shift(stack, background) / max(background.shape[:2])
    return {
        "fixed_camera": bool(stability >= threshold and shift <= max_shift),
        "stability": round(stability, 4),
        "shift": round(shift, 6),
        "threshold": threshold,
        "max_shift": max_shift,
        "frames_used": int(stack.shape[0]),
        "image_size": info["size"],
        "frames_other_size": info["frames_other_size"],
        "sizes_resized": info["sizes_resized"],
        "sizes": format_sizes(info["sizes"]) if len(info["sizes"]) > 1 else None,
    }


def camera_stability(images: ImageSource, **kwargs) -> float:
    """Stability of a set: ~1 for a fixed camera, low when it moved (see :func:`camera_report`)."""
    return camera_report(images, **kwargs)["stability"]


def is_fixed_camera(images: ImageSource, threshold: float = DEFAULT_STABILITY_THRESHOLD,
                    **kwargs) -> tuple[bool, float]:
    """``(fixed, stability)``: fixed when stability >= ``threshold`` and the shift is small.

    ``kwargs`` go to :func:`camera_report` (``max_shift``, ``max_frames``, ``thumb_size``, ...).
    """
    report = camera_report(images, threshold=threshold, **kwargs)
    return report["fixed_camera"], report["stability"]
