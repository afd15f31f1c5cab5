"""Foreground masks from the difference to a background model, and user-supplied masks.

``foreground_mask`` compares an image with the background in CIE Lab (lightness down-weighted so
that shadows and exposure changes count less than colour changes), after removing the image's
global offset per channel. The threshold is automatic: a noise floor from the median and the
median absolute deviation (MAD) of the difference (most pixels are background), and Otsu's
threshold as the "strong" level of a hysteresis: pixels above the floor are kept where they are
connected to pixels above the strong level. The mask is then cleaned with a morphological open
(removes speckle) and close (bridges small gaps), small components are dropped and holes filled.

Masks on disk are PNGs, 255 = foreground, 0 = background, with the image's file stem.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cyclecorr.conf import merge_conf
from cyclecorr.data.images import match_masks, read_mask, stretch_to
from cyclecorr.foreground.background import camera_report, estimate_background
from cyclecorr.foreground.io import (
    image_size,
    list_images,
    main_size,
    read_rgb,
    size_label,
    to_uint8_rgb,
)

default_conf: dict[str, Any] = {
    "threshold": "auto",  # "auto", or a fixed colour distance (Lab units, ~2.3 = just noticeable)
    "min_threshold": 8.0,  # the automatic threshold never goes below this (Lab units)
    "mad_k": 6.0,  # noise floor = median + mad_k * 1.4826 * MAD of the difference
    "lightness_weight": 0.5,  # weight of the L channel in the colour distance
    "blur_sigma": 0.5,  # Gaussian blur (pixels) of image and background before differencing
    "open_radius": 0.004,  # morphology radii, fractions of the long side (at least 1 pixel)
    "close_radius": 0.01,
    "min_area": 0.0005,  # components smaller than this fraction of the image are dropped
    "fill_holes": True,
}


def _to_lab(image: np.ndarray, sigma: float) -> np.ndarray:
    img = image.astype(np.float32) / 255.0
    if sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    return cv2.cvtColor(img, cv2.COLOR_RGB2Lab)


def color_difference(image: np.ndarray, background: np.ndarray, lightness_weight: float = 0.5,
                     blur_sigma: float = 0.5) -> np.ndarray:
    """Per-pixel colour distance ``H, W`` float32 (Lab units) between ``image`` and ``background``.

    Both are ``H, W, 3`` RGB (uint8, or float in [0, 1]). The image's median difference per channel
    (a global exposure / white-balance change) is removed first.
    """
    img = to_uint8_rgb(image, "image")
    bg = to_uint8_rgb(background, "background")
    if img.shape != bg.shape:
        raise ValueError(f"image {img.shape} and background {bg.shape} differ in size")
    diff = _to_lab(img, blur_sigma) - _to_lab(bg, blur_sigma)
    diff -= np.median(_sample(diff.reshape(-1, 3)), axis=0)
    diff[..., 0] *= lightness_weight
    return np.sqrt((diff ** 2).sum(-1))


def _sample(values: np.ndarray, max_count: int = 200_000) -> np.ndarray:
    """A regular subsample of at most ``max_count`` rows: robust statistics need no more, and are fast."""
    step = max(1, len(values) // max_count)
    return values[::step]


def _hysteresis(values: np.ndarray, low: float, high: float) -> np.ndarray:
    """Pixels above ``low`` in 8-connected components that contain a pixel above ``high``."""
    n, labels = cv2.connectedComponents((values > low).astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[np.unique(labels[values > high])] = True
    keep[0] = False
    return keep[labels]


def _otsu(values: np.ndarray, top: float) -> float:
    """Otsu's threshold of ``values`` clipped to ``[0, top]``, in the units of ``values``."""
    scaled = np.clip(values / top * 255.0, 0, 255).astype(np.uint8)
    t, _ = cv2.threshold(scaled.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return float(t) * top / 255.0


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def clean_mask(mask: np.ndarray, open_radius: int, close_radius: int, min_area: int,
               fill_holes: bool = True) -> np.ndarray:
    """Open, close, drop components below ``min_area`` pixels, fill holes; ``H, W`` bool."""
    m = mask.astype(np.uint8)
    if open_radius > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disk(open_radius))
    if close_radius > 0:
        # pad so that closing does not glue the mask to the image border
        p = close_radius
        m = cv2.morphologyEx(cv2.copyMakeBorder(m, p, p, p, p, cv2.BORDER_CONSTANT, value=0),
                             cv2.MORPH_CLOSE, _disk(close_radius))[p:-p, p:-p]
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    out = keep[labels]
    if fill_holes:
        # holes = background components that do not touch the image border
        n, labels = cv2.connectedComponents((~out).astype(np.uint8), connectivity=4)
        border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
        hole = np.ones(n, bool)
        hole[border] = False
        hole[0] = False  # label 0 is the foreground itself
        out |= hole[labels]
    return out


def foreground_mask(image: np.ndarray, background: np.ndarray, threshold: str | float = "auto",
                    conf: dict[str, Any] | None = None) -> np.ndarray:
    """Foreground mask of ``image`` against ``background``.

    Args:
        image, background: ``H, W, 3`` RGB (uint8, or float in [0, 1]), same size.
        threshold: ``"auto"`` or a colour distance in Lab units (overrides ``conf["threshold"]``).
        conf: overrides of :data:`default_conf`.

    Returns:
        ``H, W`` bool, True on foreground.
    """
    conf = merge_conf(default_conf, conf)
    if threshold != "auto":
        conf["threshold"] = threshold
    dist = color_difference(image, background, conf["lightness_weight"], conf["blur_sigma"])
    h, w = dist.shape
    long_side = max(h, w)
    if conf["threshold"] == "auto":
        sample = _sample(dist.reshape(-1))
        med = float(np.median(sample))
        mad = float(np.median(np.abs(sample - med)))
        low = max(conf["min_threshold"], med + conf["mad_k"] * 1.4826 * mad)
        high = max(low, _otsu(sample, top=max(4.0 * low, float(np.percentile(sample, 99.9)))))
        raw = _hysteresis(dist, low, high)
    else:
        raw = dist > float(conf["threshold"])
    return clean_mask(
        raw,
        open_radius=max(1, round(conf["open_radius"] * long_side)),
        close_radius=max(1, round(conf["close_radius"] * long_side)),
        min_area=max(1, round(conf["min_area"] * h * w)),
        fill_holes=conf["fill_holes"],
    )


def _check_stems(image_paths: Sequence[Path]) -> None:
    seen: dict[str, Path] = {}
    for p in image_paths:
        if p.stem in seen:
            raise ValueError(f"two images share the stem {p.stem!r} ({seen[p.stem]}, {p}); "
                             "masks are matched by stem, rename one")
        seen[p.stem] = p


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """Write an ``H, W`` bool mask as a PNG (255 = foreground)."""
    if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255):
        raise OSError(f"{path}: could not write mask")


# A frame of a rarer size is taken as a crop of the main view when its best placement there
# correlates at least this well (normalised cross-correlation of the grey images).
CROP_MATCH = 0.7


def crop_of(background: np.ndarray, image: np.ndarray) -> np.ndarray | None:
    """The part of ``background`` that ``image`` is a crop of (same scale), or None when it fits
    nowhere (``CROP_MATCH``) or is not smaller: a crop of the view compared with the whole background
    resized to it would call everything foreground."""
    bh, bw = background.shape[:2]
    h, w = image.shape[:2]
    if h > bh or w > bw or (h, w) == (bh, bw):
        return None
    gray = lambda a: cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)  # noqa: E731
    scores = cv2.matchTemplate(gray(background), gray(image), cv2.TM_CCOEFF_NORMED)
    _, best, _, (x, y) = cv2.minMaxLoc(scores)
    return background[y:y + h, x:x + w] if best >= CROP_MATCH else None


def compute_masks(images: str | Path | Sequence[str | Path], out_dir: str | Path,
                  conf: dict[str, Any] | None = None, max_frames: int = 50, seed: int = 0,
                  progress: bool = False, groups: Sequence[str] | None = None) -> dict[str, Any]:
    """Background model and one foreground mask per image of a fixed-camera set.

    Args:
        images: a folder (searched recursively) or a list of image paths.
        out_dir: created if needed. Receives ``<stem>.png`` per image, ``background.png`` and
            ``masks.json`` (the summary, written last).
        conf: overrides of :data:`default_conf` for :func:`foreground_mask`.
        max_frames, seed: for :func:`estimate_background` and the camera report.
        progress: show a progress bar (rich) while writing masks.
        groups: one label per image: images with the same label share one background (default:
            the image size ``WxH``; ``cyclecorr prepare`` passes the size of the original frame).

    Returns:
        The summary: the camera report (``fixed_camera``, ``stability``, ``shift``, ...),
        ``foreground_fraction`` per image stem, their mean, the background's file name,
        ``empty_masks`` (file names of the images whose mask has no foreground pixel),
        ``backgrounds`` (size ``WxH`` -> file: one background per image size with at least 3
        images), ``cropped_background`` (images of rarer sizes found as crops of the main view,
        compared with that part of its background) and ``resized_background`` (the other images of
        rarer sizes, compared with the main
        background resized to them: their masks are unreliable when they are crops).
        Masks are written whether or not the camera looks fixed; check ``fixed_camera``.
    """
    paths = list_images(images) if isinstance(images, (str, Path)) else [Path(p) for p in images]
    if len(paths) < 3:  # as prepare and train say it: the camera test and the median background need 3
        where = f"{images}: " if isinstance(images, (str, Path)) else ""
        raise ValueError(f"{where}masks need at least 3 images (the camera test and the background model), "
                         f"got {len(paths)}" + (f": {', '.join(p.name for p in paths)}" if paths else ""))
    _check_stems(paths)
    clash = next((p for p in paths if re.fullmatch(r"background(_\d+x\d+)?", p.stem)), None)
    if clash is not None:
        raise ValueError(f"{clash}: an image named 'background' or 'background_WxH' would clash with the "
                         "background files of the mask folder; rename it")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # one background per image size (or group) that has at least 3 images (crops of the view are
    # their own fixed camera); images of rarer sizes are compared with the main background, resized
    labels = list(groups) if groups is not None else [size_label(image_size(p)) for p in paths]
    if len(labels) != len(paths):
        raise ValueError(f"compute_masks: {len(labels)} group labels for {len(paths)} images")
    report = camera_report(paths, max_frames=max_frames, seed=seed, groups=labels)
    members: dict[str, list[Path]] = {}
    for p, label in zip(paths, labels):
        members.setdefault(label, []).append(p)
    main = main_size({label: len(g) for label, g in members.items()})
    main_paths = members[main] if len(members[main]) >= 3 else paths
    main_labels = [main] * len(main_paths) if len(members[main]) >= 3 else labels
    backgrounds = {main: estimate_background(main_paths, max_frames=max_frames, seed=seed, groups=main_labels)}
    cv2.imwrite(str(out_dir / "background.png"), cv2.cvtColor(backgrounds[main], cv2.COLOR_RGB2BGR))
    background_files = {main: "background.png"}
    for label, group in members.items():
        if label != main and len(group) >= 3:
            backgrounds[label] = estimate_background(group, max_frames=max_frames, seed=seed,
                                                     groups=[label] * len(group))
            name = f"background_{re.sub(r'[^0-9A-Za-z]+', '_', label)}.png"
            cv2.imwrite(str(out_dir / name), cv2.cvtColor(backgrounds[label], cv2.COLOR_RGB2BGR))
            background_files[label] = name
    fractions: dict[str, float] = {}
    empty: list[str] = []
    resized_background: list[str] = []
    cropped: list[str] = []
    iterator: Any = list(zip(paths, labels))
    if progress:
        from rich.progress import track

        iterator = track(iterator, description="masks")
    for p, label in iterator:
        img = read_rgb(p)
        h, w = img.shape[:2]
        # a frame of another size that is a crop of the main view is compared with that part of the
        # main background (crops at different places have no median background of their own)
        background = crop_of(backgrounds[main], img) if label != main else None
        if background is not None:
            cropped.append(p.name)
        else:
            background = backgrounds.get(label)
        if background is None:
            background = backgrounds[main]
            resized_background.append(p.name)
        mask = foreground_mask(stretch_to(img, background.shape[:2]), background, conf=conf)
        if mask.shape != (h, w):  # images of another size: mask at the image's own size
            mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        write_mask(out_dir / f"{p.stem}.png", mask)
        fractions[p.stem] = round(float(mask.mean()), 5)
        if not mask.any():
            empty.append(p.name)
    summary = {
        **report,
        "background": "background.png",
        "backgrounds": background_files,
        "num_images": len(paths),
        "mean_foreground_fraction": round(float(np.mean(list(fractions.values()))), 5),
        "empty_masks": empty,
        "resized_background": resized_background,
        "cropped_background": cropped,
        "foreground_fraction": fractions,
    }
    (out_dir / "masks.json").write_text(json.dumps(summary, indent=2))
    return summary


# Below these the masks say the objects did not move (docs/recording.md): objects that stay put
# are part of the median background, so their masks are empty or slivers; objects that move little
# leave masks that overlap from frame to frame.
MIN_MOVING_FRACTION = 0.002
MAX_MASK_OVERLAP = 0.5


def object_motion(masks: Sequence[np.ndarray], max_pairs: int = 200, seed: int = 0) -> dict[str, Any]:
    """Whether the objects changed place between frames, read from their foreground masks.

    Args:
        masks: ``H, W`` bool masks (one per frame, any sizes).

    Returns:
        ``{"moved": bool, "reason": str, "empty_share": float, "mean_fraction": float,
        "mean_overlap": float}``: the share of empty masks, the mean foreground fraction and the
        mean IoU of random pairs of non-empty masks (at 64 x 64); ``moved`` is false when most
        masks are empty, the foreground is below ``MIN_MOVING_FRACTION`` of the frame, or the
        masks overlap by more than ``MAX_MASK_OVERLAP`` on average (the objects stayed in place).
    """
    small = [cv2.resize(np.asarray(m, np.uint8), (64, 64), interpolation=cv2.INTER_AREA) > 0 for m in masks]
    if not small:
        raise ValueError("object_motion: no masks given")
    fractions = np.array([float(np.asarray(m).mean()) for m in masks])
    full = [m for m in small if m.any()]
    rng = np.random.default_rng(seed)
    overlaps = []
    if len(full) >= 2:
        for _ in range(min(max_pairs, len(full) * (len(full) - 1) // 2)):
            i, j = rng.choice(len(full), 2, replace=False)
            overlaps.append((full[i] & full[j]).sum() / max((full[i] | full[j]).sum(), 1))
    out = {"empty_share": round(1.0 - len(full) / len(small), 4), "mean_fraction": round(float(fractions.mean()), 5),
           "mean_overlap": round(float(np.mean(overlaps)), 4) if overlaps else None}
    if out["empty_share"] > 0.5:
        reason = f"{out['empty_share']:.0%} of the masks are empty"
    elif out["mean_fraction"] < MIN_MOVING_FRACTION:
        reason = f"the foreground covers {out['mean_fraction']:.2%} of a frame on average"
    elif out["mean_overlap"] is not None and out["mean_overlap"] > MAX_MASK_OVERLAP:
        reason = f"the masks of two frames overlap by {out['mean_overlap']:.0%} on average"
    else:
        reason = ""
    return {"moved": not reason, "reason": reason, **out}


def _image_size(path: Path) -> tuple[int, int]:
    """``(height, width)`` from the file header (no decoding)."""
    return image_size(path)


def find_user_masks(mask_dir: str | Path, image_paths: Sequence[str | Path],
                    root: str | Path | None = None) -> list[Path]:
    """Mask files of ``image_paths`` in ``mask_dir``, matched by the one mask rule
    (:func:`cyclecorr.data.images.match_masks`: at the image's path relative to ``root`` with a
    mask suffix, else by file stem at the top of ``mask_dir``), checked for size.

    Raises:
        FileNotFoundError: ``mask_dir`` is missing, or masks are missing (names them).
        ValueError: several masks for one image, two images sharing one mask, or a mask's size
            differs from its image's (names them).
    """
    mask_dir = Path(mask_dir)
    image_paths = [Path(p) for p in image_paths]
    found = match_masks(mask_dir, image_paths, root=root)
    problems = []
    for img, mask in zip(image_paths, found):
        mh, mw = _image_size(mask)
        ih, iw = _image_size(img)
        if (mh, mw) != (ih, iw):
            problems.append(f"{mask.relative_to(mask_dir).as_posix()} is {mw}x{mh} but {img.name} is {iw}x{ih}")
    if problems:
        shown = "; ".join(problems[:10]) + (f"; and {len(problems) - 10} more" if len(problems) > 10 else "")
        raise ValueError(f"{mask_dir}: mask size differs from image size for {len(problems)} images: {shown}")
    return found


def load_user_masks(mask_dir: str | Path, image_paths: Sequence[str | Path],
                    root: str | Path | None = None) -> list[np.ndarray]:
    """Read the masks of ``image_paths`` from ``mask_dir`` (see :func:`find_user_masks`); ``H, W`` bool
    each, by the one mask rule (``data.images.read_mask``, the reader training uses too)."""
    return [read_mask(p) for p in find_user_masks(mask_dir, image_paths, root=root)]
