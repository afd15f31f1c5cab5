"""Unordered image folders: pairs of two *different* random images for training.

CCL trains on pairs ``(A, B)`` of distinct images drawn from an unordered collection (the view
``A^`` is made later on the batch by :class:`cyclecorr.geometry.augment.PairAugmentation`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from cyclecorr.data.images import (
    ImageReadError,
    apply_resize,
    find_images,
    load_image,
    load_mask,
    match_masks,
    plan_resize,
    to_tensor,
)

logger = logging.getLogger(__name__)


def read_pair_list(path: str | os.PathLike) -> list[tuple[Path, Path]]:
    """Read a pair-list file: two image paths per line (relative to the file's folder), ``#`` comments."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pair list not found: {path}")
    out = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != 2:
            raise ValueError(f"{path}:{number}: expected two image paths, got {len(fields)} fields: {line.strip()!r}")
        out.append(tuple(p if p.is_absolute() else path.parent / p for p in map(Path, fields)))
    if not out:
        raise ValueError(f"{path}: no pairs listed")
    return out


# PIL modes of single-channel 16-bit PNGs: depth maps, or 16-bit grayscale photos
_DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I")


def _looks_like_depth(path: Path, source: Path, colour_stems: set[str]) -> bool:
    """A single-channel 16-bit PNG is taken for an RGB-D depth image when its path says ``depth``
    or a colour image shares its frame name (``frame-000000.depth.png`` next to
    ``frame-000000.color.jpg``)."""
    try:
        rel = path.relative_to(source) if source.is_dir() else Path(path.name)
    except ValueError:
        rel = Path(path.name)
    return "depth" in str(rel).lower() or path.name.split(".")[0] in colour_stems


def _refuse_depth_images(source: Path, paths: Sequence[Path], pattern: str | None) -> None:
    """``ValueError`` when ``paths`` hold the depth images of an RGB-D folder (single-channel 16-bit
    PNGs named as depth, next to colour frames of the same name, or half the set): decoded as
    photos they would train the network on depth noise. Other 16-bit grayscale PNGs are photos:
    read, scaled to 8 bit and repeated to three channels (:func:`cyclecorr.data.images.load_image`).
    Reads only the PNG headers."""
    from PIL import Image

    sixteen = []
    for path in paths:
        if path.suffix.lower() != ".png":
            continue
        try:
            with Image.open(path) as img:
                if img.mode in _DEPTH_MODES:
                    sixteen.append(path)
        except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
            continue  # unreadable files are the scan's business (skipped and counted)
    if not sixteen:
        return
    others = {p.name.split(".")[0] for p in set(paths) - set(sixteen)}
    depth = [p for p in sixteen if _looks_like_depth(p, source, others)]
    if not depth and 2 * len(sixteen) >= len(paths) and len(sixteen) > 1:
        depth = sixteen
    if depth:
        hint = (f"the pattern {pattern!r} lets them through: narrow it" if pattern else
                "pass --pattern GLOB for the colour images only (e.g. --pattern '*.color.jpg')")
        raise ValueError(
            f"{source}: {len(depth)} of {len(paths)} images are single-channel 16-bit PNGs (depth images, "
            f"e.g. {depth[0].name}): this looks like an RGB-D folder; {hint}, or use --kind rgbd for "
            "supervised RGB-D training"
        )
    logger.info("%s: %d of %d images are 16-bit grayscale PNGs (e.g. %s): read as 8-bit grey in three channels",
                source, len(sixteen), len(paths), sixteen[0].name)


def _short(path: Path, source: Path) -> str:
    try:
        return str(path.relative_to(source)) if source.is_dir() else str(path)
    except ValueError:
        return str(path)


def report_unreadable(source: Path, total: int, problems: dict[str, str]) -> None:
    """One warning line: how many of ``total`` images are unreadable, each named with its reason
    (the first 20; then how many more)."""
    if not problems:
        return
    named = [f"{_short(Path(p), source)} ({reason})" for p, reason in list(problems.items())[:20]]
    more = f"; and {len(problems) - 20} more" if len(problems) > 20 else ""
    logger.warning("%d of %d images unreadable in %s, skipped: %s%s", len(problems), total, source,
                   "; ".join(named), more)


@dataclass
class ImageScan:
    """The one scan of a training folder (:func:`scan_images`): ``paths`` the readable images,
    ``skipped`` the unreadable ones (path -> reason), ``total`` how many files were found.
    The fixed-camera test, the mask computation and the dataset all take ``paths`` from it."""

    source: Path
    pattern: str | None
    paths: list[Path]
    skipped: dict[str, str] = field(default_factory=dict)
    total: int = 0


def scan_images(source: str | os.PathLike, pattern: str | None = None, num_threads: int = 4) -> ImageScan:
    """Find the images of ``source`` (:func:`~cyclecorr.data.images.find_images`) and decode each
    once: unreadable files (empty, truncated, not an image, too large to decode safely) are left
    out and named in one warning line with their count."""
    source = Path(source)
    paths = find_images(source, pattern=pattern)

    def check(path: Path) -> str | None:
        try:
            load_image(path)
        except ImageReadError as err:
            return err.reason
        return None

    with ThreadPoolExecutor(max_workers=max(1, num_threads)) as pool:
        problems = list(pool.map(check, paths))
    skipped = {str(p): why for p, why in zip(paths, problems) if why is not None}
    report_unreadable(source, len(paths), skipped)
    return ImageScan(source, pattern, [p for p, why in zip(paths, problems) if why is None], skipped, len(paths))


def _prepare_masks_hint(folder: Path) -> str:
    """Why a ``cyclecorr prepare`` output has no masks, from its prepare.json (empty otherwise)."""
    import json

    summary = folder.parent / "prepare.json"
    try:
        decision = json.loads(summary.read_text()).get("masks_decision") if summary.is_file() else None
    except (OSError, ValueError):
        return ""
    if not isinstance(decision, dict) or decision.get("written"):
        return ""
    return (f" (cyclecorr prepare wrote no masks: {decision.get('reason', '?')}; run it again with "
            "--masks always to write them)")


def _log_sizes(source: Path, paths: Sequence[Path]) -> dict[str, int]:
    """Log once when the images differ in size (crops mixed with full frames, several cameras).
    Reads only the file headers (PIL opens lazily); unreadable files are left to the scan."""
    from collections import Counter

    from PIL import Image

    counts: Counter = Counter()
    for path in paths:
        try:
            with Image.open(path) as img:
                counts[f"{img.size[0]}x{img.size[1]}"] += 1
        except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
            continue
    if len(counts) > 1:
        shown = ", ".join(f"{size} ({n} images)" for size, n in counts.most_common(5))
        more = f" and {len(counts) - 5} more sizes" if len(counts) > 5 else ""
        logger.info("%s: images of %d different sizes: %s%s; each is resized to cover the training size and "
                    "cropped, so crops of a view and full frames show objects at different scales",
                    source, len(counts), shown, more)
    return dict(counts)


class UnorderedImageDataset(Dataset):
    """Pairs of different images from a folder (recursive) or an image list file.

    Each item is a dict::

        image_a, image_b: (3, H, W) float in [0, 1]   (resized to cover `size`, then cropped)
        index_a, index_b: int (into `dataset.paths`), never equal
        path_a, path_b:   str
        mask_a, mask_b:   (1, H, W) float in {0, 1}   (only with `masks=`)

    Args:
        source: folder or list file (see :func:`cyclecorr.data.images.find_images`).
        size: output ``(H, W)``.
        pairs: ``None``: ``B`` is a random image other than ``A``; or a list of index pairs
            ``(i, j)`` into ``paths``; or a pair-list file of two image paths per line (images not
            under ``source`` are added to ``paths``).
        length: number of items per epoch (default: number of images, or of pairs). Larger values
            reuse images (index modulo); the paper's 2000 batches per epoch is
            ``length = 2000 * batch_size``.
        seed: with :meth:`set_epoch`, makes item ``k`` a function of ``(seed, epoch, k)`` only.
        random_crop: random crop position (training) instead of the centre.
        masks: optional folder of user masks, matched by :func:`~cyclecorr.data.images.match_masks`:
            at the image's path relative to ``source`` with a mask suffix (``.png``, ...), else by
            file stem at the top of the folder.
        verify: decode every file up front (:meth:`scan`), dropping unreadable ones.
        max_retries: how many replacement images to try after unreadable files before giving up.
        pattern: only files whose name matches this shell pattern (folders only), e.g. ``"*.color.jpg"``.
        scanned: the :func:`scan_images` of ``source`` (same pattern): its readable images are the
            dataset's, its skipped ones count as skipped, and ``verify`` decodes only the masks.

    Unreadable files met while loading are skipped: logged as a warning naming the file, added to
    ``dataset.skipped`` (per process; each DataLoader worker keeps its own), and another image
    takes their place.

    :meth:`set_candidates` restricts B to given candidates per A (retrieval pairing,
    ``cyclecorr.train.pairing``).
    """

    def __init__(
        self,
        source: str | os.PathLike,
        size: Sequence[int] = (240, 320),
        pairs: Sequence[tuple[int, int]] | str | os.PathLike | None = None,
        length: int | None = None,
        seed: int = 0,
        random_crop: bool = True,
        masks: str | os.PathLike | None = None,
        verify: bool = False,
        max_retries: int = 10,
        pattern: str | None = None,
        scanned: ImageScan | None = None,
    ) -> None:
        self.source = Path(source)
        self.size = (int(size[0]), int(size[1]))
        self.seed = int(seed)
        self.epoch = 0
        self.random_crop = random_crop
        self.max_retries = int(max_retries)
        self.skipped: set[str] = set()
        self._images_checked = False
        if scanned is not None and Path(scanned.source) == self.source and scanned.pattern == pattern:
            self.paths: list[Path] = list(scanned.paths)
            self.skipped.update(scanned.skipped)
            self._images_checked = True
        else:
            self.paths = find_images(self.source, pattern=pattern)
        _refuse_depth_images(self.source, self.paths, pattern)
        self.pairs: list[tuple[int, int]] | None = None
        self.candidates: list[list[int]] | None = None  # per image, the images B may be (set_candidates)
        if pairs is not None:
            self.pairs = self._resolve_pairs(pairs)
        self.mask_paths: list[Path] | None = None
        self.masks_dir = Path(masks) if masks is not None else None
        if self.masks_dir is not None:
            self.mask_paths = self._find_masks(self.masks_dir)
        if verify:
            self.scan()
        self._check_enough_images()
        self.sizes = _log_sizes(self.source, self.paths)
        default_length = len(self.pairs) if self.pairs is not None else len(self.paths)
        self.length = int(length) if length is not None else default_length
        if self.length < 1:
            raise ValueError(f"length must be >= 1, got {self.length}")

    # ----------------------------------------------------------------------------- setup
    def _check_enough_images(self) -> None:
        if len(self.paths) < 2:
            found = f": {self.paths[0]}" if self.paths else ""
            raise ValueError(
                f"found {len(self.paths)} usable image(s) in {self.source}{found}; "
                "training pairs need at least two different images"
            )
        if self.pairs is not None and not self.pairs:
            raise ValueError(f"no usable pairs left for {self.source}")

    def _resolve_pairs(self, pairs) -> list[tuple[int, int]]:
        if isinstance(pairs, (str, os.PathLike)):
            lookup = {p.resolve(): i for i, p in enumerate(self.paths)}
            index_pairs = []
            for pa, pb in read_pair_list(pairs):
                ij = []
                for p in (pa, pb):
                    if not p.is_file():
                        raise FileNotFoundError(f"{pairs}: listed image not found: {p}")
                    key = p.resolve()
                    if key not in lookup:  # allow pair lists reaching outside `source`
                        lookup[key] = len(self.paths)
                        self.paths.append(p)
                    ij.append(lookup[key])
                index_pairs.append(tuple(ij))
        else:
            index_pairs = [(int(i), int(j)) for i, j in pairs]
        n = len(self.paths)
        for k, (i, j) in enumerate(index_pairs):
            if not (0 <= i < n and 0 <= j < n):
                raise ValueError(f"pair {k} = {(i, j)} is out of range for {n} images")
            if i == j:
                raise ValueError(f"pair {k} lists the same image twice ({self.paths[i]}); pairs need different images")
        if not index_pairs:
            raise ValueError("the pair list is empty")
        return index_pairs

    def _find_masks(self, folder: Path) -> list[Path]:
        if not folder.is_dir():
            raise FileNotFoundError(f"mask folder not found: {folder}{_prepare_masks_hint(folder)}")
        return match_masks(folder, self.paths, root=self.source if self.source.is_dir() else None)

    def scan(self, num_threads: int = 4) -> int:
        """Decode every image (and mask) now; drop unreadable ones. Returns how many were dropped."""

        def check(i: int) -> str | None:
            try:
                if not self._images_checked:  # a scan_images result has decoded them already
                    load_image(self.paths[i])
                if self.mask_paths is not None:
                    load_mask(self.mask_paths[i])
            except ImageReadError as err:
                return err.reason if err.path == Path(self.paths[i]) else str(err)
            return None

        with ThreadPoolExecutor(max_workers=max(1, num_threads)) as pool:
            problems = list(pool.map(check, range(len(self.paths))))
        bad = [i for i, p in enumerate(problems) if p is not None]
        for i in bad:
            self.skipped.add(str(self.paths[i]))
        report_unreadable(self.source, len(problems), {str(self.paths[i]): problems[i] for i in bad})
        self.keep_images([i for i in range(len(self.paths)) if problems[i] is None])
        return len(bad)

    def keep_images(self, indices: Sequence[int]) -> None:
        """Keep only the images at ``indices`` (a validation split holds the others out, the scan
        drops unreadable ones): their masks with them, and only the pairs between kept images."""
        keep = [int(i) for i in indices]
        remap = {old: new for new, old in enumerate(keep)}
        self.paths = [self.paths[i] for i in keep]
        if self.mask_paths is not None:
            self.mask_paths = [self.mask_paths[i] for i in keep]
        if self.pairs is not None:
            self.pairs = [(remap[i], remap[j]) for i, j in self.pairs if i in remap and j in remap]
        if self.candidates is not None:
            self.candidates = [[remap[j] for j in self.candidates[i] if j in remap] for i in keep]
        self._check_enough_images()

    def set_candidates(self, candidates: Sequence[Sequence[int]] | None) -> None:
        """Draw B uniformly among ``candidates[i]`` (indices into ``paths``) for A = image ``i``;
        ``None``: among all other images (the default). An image whose list is empty, or whose
        candidates are all unreadable, falls back to the default draw. Lists with A itself or an
        index out of range are errors (B is never A); not with a pair list (``pairs``)."""
        if candidates is None:
            self.candidates = None
            return
        if self.pairs is not None:
            raise ValueError("candidate lists and a pair list (data.pairs) exclude each other: the pair list fixes B")
        n = len(self.paths)
        if len(candidates) != n:
            raise ValueError(f"{len(candidates)} candidate lists for {n} images")
        lists = [[int(j) for j in row] for row in candidates]
        for i, row in enumerate(lists):
            if any(not 0 <= j < n for j in row):
                raise ValueError(f"candidates of image {i} ({self.paths[i]}): an index out of range for {n} images")
            if i in row:
                raise ValueError(f"candidates of image {i} ({self.paths[i]}) list the image itself; B must differ from A")
        self.candidates = lists

    # ----------------------------------------------------------------------------- items
    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose random draws ``__getitem__`` makes (B choice, crop positions)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.length

    @property
    def num_skipped(self) -> int:
        """Unreadable files met so far in this process."""
        return len(self.skipped)

    def _load(self, index: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        image = load_image(self.paths[index])
        mask = load_mask(self.mask_paths[index]) if self.mask_paths is not None else None
        if mask is not None and mask.shape != image.shape[:2]:
            raise ImageReadError(
                self.mask_paths[index], f"mask size {mask.shape} differs from image size {image.shape[:2]}"
            )
        plan = plan_resize(image.shape[:2], self.size, "random_crop" if self.random_crop else "crop", rng)
        out = {"image": to_tensor(apply_resize(image, plan))}
        if mask is not None:
            out["mask"] = (to_tensor(apply_resize(mask, plan, interpolation="nearest")) > 0.5).float()
        return out

    def _skip(self, index: int, err: ImageReadError) -> None:
        """Record image ``index`` as unusable (its file, or its mask, is unreadable)."""
        path = str(self.paths[index])
        if path not in self.skipped:
            logger.warning("skipping unreadable image (%d so far): %s", len(self.skipped) + 1, err)
        self.skipped.add(path)

    def _usable(self, index: int) -> bool:
        return str(self.paths[index]) not in self.skipped

    def _draw_pair(self, item: int, rng: np.random.Generator, attempt: int) -> tuple[int, int]:
        n = len(self.paths)
        if self.pairs is not None:
            # a pair with an unreadable image is replaced by another random pair
            return self.pairs[item % len(self.pairs) if attempt == 0 else int(rng.integers(len(self.pairs)))]
        i = item % n
        if not self._usable(i):
            i = int(rng.integers(n))
        if self.candidates is not None:
            usable = [j for j in self.candidates[i] if self._usable(j)]
            if usable:
                return i, usable[int(rng.integers(len(usable)))]
            # no readable candidate left: any other image, as without candidates
        j = (i + int(rng.integers(1, n))) % n  # uniform over the other n - 1 images
        return i, j

    def __getitem__(self, item: int) -> dict[str, Any]:
        if not 0 <= item < self.length:
            raise IndexError(f"index {item} out of range for dataset of length {self.length}")
        rng = np.random.default_rng([self.seed, self.epoch, item])
        loaded: dict[int, dict[str, torch.Tensor]] = {}
        last_error = None
        for attempt in range(self.max_retries + 1):
            i, j = self._draw_pair(item, rng, attempt)
            for index in (i, j):
                if index in loaded or not self._usable(index):
                    continue
                try:
                    loaded[index] = self._load(index, rng)
                except ImageReadError as err:
                    self._skip(index, err)
                    last_error = err
            if i not in loaded or j not in loaded:
                continue
            a, b = loaded[i], loaded[j]
            out: dict[str, Any] = {
                "image_a": a["image"],
                "image_b": b["image"],
                "index_a": i,
                "index_b": j,
                "path_a": str(self.paths[i]),
                "path_b": str(self.paths[j]),
            }
            if "mask" in a:
                out["mask_a"], out["mask_b"] = a["mask"], b["mask"]
            return out
        raise RuntimeError(
            f"item {item}: no readable pair after {self.max_retries + 1} tries "
            f"({len(self.skipped)} unreadable files so far; last: {last_error})"
        )
