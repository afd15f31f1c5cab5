"""Supervised image pairs with given point correspondences.

File format (plain text, whitespace separated):

* a **correspondence file** per image pair: one correspondence per line, ``x1 y1 x2 y2`` in pixels
  of the *original* images (our convention: ``(0, 0)`` is the centre of the top-left pixel). Blank
  lines and ``#`` comments are ignored.
* a **pair index file**: one pair per line, ``image1 image2 correspondences.txt``; relative paths
  are relative to the index file's folder.

``read_correspondences`` is the single parser of the correspondence format (the evaluation code
imports it as well).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.utils.data

from cyclecorr.data.images import apply_resize, load_image, plan_resize, text_lines, to_tensor
from cyclecorr.geometry.homography import inside_image_np, transform_points_np


class CorrespondenceFormatError(ValueError):
    """A malformed correspondence or pair index file; the message names the file and line."""


def _content_lines(path: Path):
    """Yield ``(line_number, fields)`` of non-empty, non-comment lines (1-based numbers)."""
    for number, line in text_lines(path, "text file", CorrespondenceFormatError):
        yield number, line.split()


def read_correspondences(path: str | Path) -> np.ndarray:
    """Read a correspondence file of lines ``x1 y1 x2 y2``.

    Args:
        path: the text file. Blank lines and ``#`` comments are skipped.

    Returns:
        ``(N, 4)`` float64 array of ``x1, y1, x2, y2`` (``N`` may be 0 for an empty file).

    Raises:
        FileNotFoundError: the file does not exist.
        CorrespondenceFormatError: a line does not hold exactly four finite numbers; the message
            names the file and the line number.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"correspondence file not found: {path}")
    rows = []
    for number, fields in _content_lines(path):
        if len(fields) != 4:
            raise CorrespondenceFormatError(
                f"{path}:{number}: expected 4 numbers 'x1 y1 x2 y2', got {len(fields)} fields: {' '.join(fields)!r}"
            )
        try:
            values = [float(f) for f in fields]
        except ValueError as err:
            raise CorrespondenceFormatError(f"{path}:{number}: not a number ({err}): {' '.join(fields)!r}") from err
        if not all(np.isfinite(values)):
            raise CorrespondenceFormatError(f"{path}:{number}: non-finite value in {' '.join(fields)!r}")
        rows.append(values)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4)


def read_pair_index(path: str | Path) -> list[tuple[Path, Path, Path]]:
    """Read a pair index file of lines ``image1 image2 correspondences.txt``.

    Relative paths are resolved against the index file's folder. Files are not opened here.

    Returns:
        A list of ``(image1, image2, correspondences)`` paths, in file order.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pair index file not found: {path}")
    base = path.parent
    out = []
    for number, fields in _content_lines(path):
        if len(fields) != 3:
            raise CorrespondenceFormatError(
                f"{path}:{number}: expected 'image1 image2 correspondences.txt', got {len(fields)} fields: "
                f"{' '.join(fields)!r}"
            )
        out.append(tuple(p if p.is_absolute() else base / p for p in map(Path, fields)))
    if not out:
        raise CorrespondenceFormatError(f"{path}: no pairs listed")
    return out


class CorrespondenceDataset(torch.utils.data.Dataset):
    """Image pairs with given point correspondences, resized to the training size.

    Each item is a dict::

        image_a, image_b:   (3, H, W) float in [0, 1]
        points_a, points_b: (N, 2) float32, (x, y) in pixels of the *resized* images
        valid:              (N,) bool; False for padding and for points cropped out of either image
        index: int (the pair's line in the index file), path_a, path_b: str

    ``N = num_points`` is fixed so the default collate works: pairs with more usable
    correspondences are subsampled (deterministically per ``(seed, index)``), pairs with fewer are
    padded with zeros flagged invalid.

    Args:
        index_file: pair index file (lines ``image1 image2 correspondences.txt``).
        size: output ``(H, W)``.
        num_points: ``N``.
        mode: resize mode of :func:`cyclecorr.data.images.plan_resize`: ``"crop"`` (aspect kept,
            centre crop; points in the cropped-away border become invalid) or ``"stretch"``.
        seed: seed of the subsampling.
        length: items per epoch (default: number of pairs); larger values reuse pairs (index modulo),
            each item with its own subsample.
    """

    def __init__(
        self,
        index_file: str | Path,
        size: Sequence[int] = (240, 320),
        num_points: int = 500,
        mode: str = "crop",
        seed: int = 0,
        length: int | None = None,
    ) -> None:
        if mode not in ("crop", "stretch"):
            raise ValueError(f"mode must be 'crop' or 'stretch' (deterministic), got {mode!r}")
        if num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {num_points}")
        self.index_file = Path(index_file)
        self.entries = read_pair_index(self.index_file)
        for a, b, c in self.entries:
            for p in (a, b, c):
                if not p.is_file():
                    raise FileNotFoundError(f"{self.index_file}: listed file not found: {p}")
        self.size = (int(size[0]), int(size[1]))
        self.num_points = int(num_points)
        self.mode = mode
        self.seed = int(seed)
        self.length = int(length) if length is not None else len(self.entries)
        if self.length < 1:
            raise ValueError(f"length must be >= 1, got {self.length}")

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for dataset of length {self.length}")
        path_a, path_b, path_c = self.entries[index % len(self.entries)]
        image_a, image_b = load_image(path_a), load_image(path_b)
        corr = read_correspondences(path_c)
        plan_a = plan_resize(image_a.shape[:2], self.size, self.mode)
        plan_b = plan_resize(image_b.shape[:2], self.size, self.mode)
        pts_a = transform_points_np(plan_a.matrix(), corr[:, :2])
        pts_b = transform_points_np(plan_b.matrix(), corr[:, 2:])
        inside = inside_image_np(pts_a, self.size) & inside_image_np(pts_b, self.size)
        usable = np.flatnonzero(inside)
        n = self.num_points
        if len(usable) > n:
            rng = np.random.default_rng([self.seed, index])
            usable = np.sort(rng.choice(usable, size=n, replace=False))
        points_a = np.zeros((n, 2), np.float32)
        points_b = np.zeros((n, 2), np.float32)
        valid = np.zeros(n, dtype=bool)
        points_a[: len(usable)] = pts_a[usable]
        points_b[: len(usable)] = pts_b[usable]
        valid[: len(usable)] = True
        return {
            "image_a": to_tensor(apply_resize(image_a, plan_a)),
            "image_b": to_tensor(apply_resize(image_b, plan_b)),
            "points_a": torch.from_numpy(points_a),
            "points_b": torch.from_numpy(points_b),
            "valid": torch.from_numpy(valid),
            "index": index % len(self.entries),
            "path_a": str(path_a),
            "path_b": str(path_b),
        }

