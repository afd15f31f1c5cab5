"""The supervised training dataset of an RGB-D frame folder: random frame pairs at a training size with
their ground-truth correspondences."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cyclecorr.cache import LRUCache
from cyclecorr.conf import merge_conf
from cyclecorr.data.rgbd.correspondences import pair_correspondences, scale_points
from cyclecorr.data.rgbd.folder import RGBDFolder, RGBDFrameError


class RGBDCorrespondenceDataset(torch.utils.data.Dataset):
    """Random frame pairs of an RGB-D folder with ground-truth correspondences, for supervised training.

    Each item is a pair ``(a, b)`` with ``b = a +- gap``, ``gap`` drawn uniformly in
    ``conf["gap_range"]`` (both directions), and ``conf["num_points"]`` correspondences found by
    depth reprojection with the occlusion test (``pair_correspondences``). Images are resized to
    ``conf["size"]`` and the points scaled with ``scale_points``. A fixed number of points, padded
    with zeros and flagged by ``valid``, lets the default collate stack items.

    Options are ``default_conf`` keys, given as a dict ``conf`` and/or as keyword arguments.

    Item: ``{"image_a": (3, H, W) float [0, 1], "image_b": (3, H, W), "points_a": (N, 2),
    "points_b": (N, 2), "valid": (N,) bool, "frames": (2,) int64}`` with points in pixels of the
    resized images.

    Randomness: with ``conf["deterministic"]`` False (training) pairs and points come from torch's
    random state, which the DataLoader seeds differently per worker and epoch; with True item ``i``
    is always the same (seeded by ``(conf["seed"], i)``), for validation and tests.

    Frames that fail to load are skipped: the item falls back to another random pair (at most
    ``conf["max_retries"]`` times) and the problem is recorded in ``self.skipped`` and warned about
    once per frame.
    """

    default_conf: dict[str, Any] = {
        "size": (240, 320),  # (H, W) training size
        "num_points": 256,
        "gap_range": (1, 10),  # frame gaps, inclusive; keep small on 7-Scenes (docs/rgbd.md)
        "frames": None,  # subset of frame numbers, e.g. range(0, 400)
        "length": None,  # items per epoch; default: number of usable frames
        "depth_scale": 1000.0,
        "invalid_depth": (0, 65535),
        "occlusion_tolerance": 0.02,
        "occlusion_relative": 0.02,
        "photometric_threshold": None,  # e.g. 0.15 to also drop colour mismatches
        "min_points": 1,  # pairs with fewer correspondences are redrawn
        "deterministic": False,
        "seed": 0,
        "max_retries": 10,
        "cache_frames": 8,
    }

    def __init__(self, root: str | Path, conf: dict[str, Any] | None = None, **kwargs: Any) -> None:
        self.conf = conf = merge_conf(self.default_conf, {**(conf or {}), **kwargs})
        self.folder = RGBDFolder(root, conf["frames"], conf["depth_scale"], conf["invalid_depth"])
        self.indices = list(self.folder.frames)
        g0, g1 = (int(g) for g in conf["gap_range"])
        if not 1 <= g0 <= g1:
            raise ValueError(f"gap_range must satisfy 1 <= min <= max, got {conf['gap_range']}")
        # Every frame that has at least one partner within the gap range can start an item.
        present = set(self.indices)
        self.partners = {
            i: [i + s * g for g in range(g0, g1 + 1) for s in (1, -1) if i + s * g in present] for i in self.indices
        }
        self.starts = [i for i in self.indices if self.partners[i]]
        if not self.starts:
            raise ValueError(
                f"{root}: no frame pair with a gap in {conf['gap_range']} among {len(self.indices)} usable frames"
            )
        self.skipped = list(self.folder.skipped)
        self._bad: set[int] = set()
        self._cache = LRUCache(max_items=int(conf["cache_frames"]))

    def __len__(self) -> int:
        return int(self.conf["length"] or len(self.starts))

    def _random(self, index: int, attempt: int):
        if self.conf["deterministic"]:
            return np.random.default_rng([int(self.conf["seed"]), index, attempt])
        return np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))

    def _frame(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        return self._cache.get_or_load(index, lambda: (self.folder.color(index), self.folder.depth(index)))

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        for attempt in range(int(self.conf["max_retries"]) + 1):
            rng = self._random(index, attempt)
            a = self.starts[index % len(self.starts)] if attempt == 0 else self.starts[rng.integers(len(self.starts))]
            partners = [p for p in self.partners[a] if p not in self._bad]
            if a in self._bad or not partners:
                continue
            b = partners[rng.integers(len(partners))]
            try:
                color_a, depth_a = self._frame(a)
                color_b, depth_b = self._frame(b)
                pa, pb, _ = pair_correspondences(
                    self.folder, a, b, int(self.conf["num_points"]), rng, depth_a, depth_b,
                    self.conf["occlusion_tolerance"], self.conf["occlusion_relative"],
                    self.conf["photometric_threshold"], (color_a, color_b),
                )
            except RGBDFrameError as err:
                self._mark_bad(err)
                continue
            if len(pa) < int(self.conf["min_points"]):
                continue
            return self._item(a, b, color_a, color_b, pa, pb)
        raise RuntimeError(
            f"{self.folder.root}: no usable frame pair found for item {index} after "
            f"{int(self.conf['max_retries']) + 1} tries; skipped so far: {self.skipped[-5:]}"
        )

    def _mark_bad(self, err: RGBDFrameError) -> None:
        if err.frame is None:  # not tied to one frame: nothing to exclude, the retry redraws
            return
        self._bad.add(err.frame)
        message = f"{self.folder.frames[err.frame].name}: {err}"
        self.skipped.append(message)
        warnings.warn(f"skipping RGB-D frame {message}", stacklevel=3)

    def _item(self, a, b, color_a, color_b, pa, pb) -> dict[str, torch.Tensor]:
        size = tuple(int(s) for s in self.conf["size"])
        n = int(self.conf["num_points"])

        def image(color: np.ndarray) -> torch.Tensor:
            tensor = torch.from_numpy(color).permute(2, 0, 1)[None]
            if tuple(tensor.shape[-2:]) != size:
                tensor = F.interpolate(tensor, size=size, mode="bilinear", align_corners=False, antialias=True)
            return tensor[0].clamp(0, 1).contiguous()

        def padded(points: np.ndarray, size_from: tuple[int, int]) -> torch.Tensor:
            out = torch.zeros(n, 2, dtype=torch.float32)
            out[: len(points)] = scale_points(torch.from_numpy(points), size_from, size).float()
            return out

        valid = torch.zeros(n, dtype=torch.bool)
        valid[: len(pa)] = True
        return {
            "image_a": image(color_a),
            "image_b": image(color_b),
            "points_a": padded(pa, color_a.shape[:2]),
            "points_b": padded(pb, color_b.shape[:2]),
            "valid": valid,
            "frames": torch.tensor([a, b], dtype=torch.int64),
        }
