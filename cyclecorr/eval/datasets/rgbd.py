"""RGB-D frames with camera poses (7-Scenes layout): correspondences by depth reprojection.

Frame pairs ``(i, i + gap)`` for each gap in ``gaps``; in each pair ``num_points`` query
points are drawn (seeded) among the source pixels with a valid depth and carried into the target
frame by reprojection (``cyclecorr.geometry.reproject``), keeping those in front of the target
camera, inside the target image and agreeing with the target's own depth (the occlusion test).
An optional photometric test drops points whose colour disagrees strongly (blurred RGB, mean
absolute difference above ``photometric_threshold``), which removes most of what moving objects
and the colour/depth misregistration of 7-Scenes get wrong.

The folder layout, the conventions and measured numbers on 7-Scenes are in ``docs/rgbd.md``; the
frame reader and the per-pair code are shared with the supervised training dataset
(``cyclecorr.data.rgbd``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cyclecorr.cache import LRUCache
from cyclecorr.conf import ConfigKeyError, merge_conf
from cyclecorr.data.rgbd import RGBDFolder, RGBDFrameError, pair_correspondences
from cyclecorr.eval.datasets.base import EvalDataset, ImageRecord, PairRecord

__all__ = ["RGBDPairs", "RGBDPairRecord"]


@dataclass
class RGBDPairRecord(PairRecord):
    """A ``PairRecord`` that also knows its frame ``gap`` (for per-gap reports)."""

    gap: int | None = None


class RGBDPairs(EvalDataset):
    """Evaluation pairs from an RGB-D frame folder.

    Args:
        root: the folder (``camera-intrinsics.txt``, ``frame-NNNNNN.{color.jpg,depth.png,pose.txt}``).
        conf: options (``default_conf``), also accepted as keyword arguments:
            ``gaps``: frame gaps; pair ``(i, i + g)`` for each ``g`` and each frame ``i`` where both
            frames are usable;
            ``max_pairs``: at most this many pairs in total, split evenly over the gaps that have
            frame pairs (a gap with fewer pairs than its share passes the rest on to the others)
            and drawn (seeded) at random within each gap before any correspondence is computed;
            a gap without any frame pair is reported in ``skipped`` ("gap without frame pairs");
            ``num_points``: wanted correspondences per pair (fewer when fewer pass the tests; the
            training datasets' and ``data.rgbd.num_points``' name; formerly ``points_per_pair``);
            ``frames``: subset of frame numbers (e.g. ``range(400, 600)`` for a test split);
            ``depth_scale``: depth-file units per metre; ``invalid_depth``: raw "no data" values;
            ``occlusion_tolerance`` (metres) and ``occlusion_relative``: a point is visible in the
            target when ``|target depth - projected depth| < max(tolerance, relative * depth)``;
            ``photometric_check`` / ``photometric_threshold``: the colour test;
            ``min_points``: pairs with fewer correspondences are skipped (counted);
            ``seed``: seeds pair sampling and query points (each pair's points depend only on
            the seed and the two frame numbers, not on which other pairs are present).

    Images are identified by frame name (``"frame-000005"``); points are in pixels of the
    original colour images. ``skipped`` counts frames with missing or malformed files, frames
    whose depth is unreadable or of the wrong size, and pairs without enough correspondences.
    """

    name = "rgbd"
    default_conf = {
        "gaps": (5, 10),
        "max_pairs": None,
        "num_points": 200,  # per pair (the dataset's num_points property counts all pairs' points)
        "frames": None,
        "depth_scale": 1000.0,
        "invalid_depth": (0, 65535),
        "occlusion_tolerance": 0.02,
        "occlusion_relative": 0.02,
        "photometric_check": True,
        "photometric_threshold": 0.15,
        "min_points": 1,
        "seed": 0,
    }

    def __init__(self, root: str | Path, conf: dict | None = None, **kwargs) -> None:
        super().__init__()
        given = {**(conf or {}), **kwargs}
        if "points_per_pair" in given:
            raise ConfigKeyError("rgbd option 'points_per_pair' was renamed to 'num_points' (the same "
                                 "correspondences per pair): pass num_points instead")
        self.conf = conf = merge_conf(self.default_conf, given)
        gaps = [int(g) for g in (conf["gaps"] if np.iterable(conf["gaps"]) else [conf["gaps"]])]
        if not gaps or min(gaps) < 1:
            raise ValueError(f"gaps must be positive frame offsets, got {conf['gaps']!r}")
        if conf["max_pairs"] is not None and conf["max_pairs"] < 1:
            raise ValueError(f"max_pairs must be positive, got {conf['max_pairs']}")
        if conf["num_points"] < 1:
            raise ValueError(f"num_points must be positive, got {conf['num_points']}")
        self.folder = folder = RGBDFolder(root, conf["frames"], conf["depth_scale"], conf["invalid_depth"])
        self.root = folder.root
        self.name = f"rgbd:{folder.root.name}"
        for message in folder.skipped:
            name, _, detail = message.partition(": ")
            self.skipped.add("unusable frame", name, detail)

        sizes = {index: folder.image_size(index) for index in folder.frames}
        candidates = {g: [(i, i + g) for i in sizes if i + g in sizes] for g in gaps}
        self.candidates = {g: len(pairs) for g, pairs in candidates.items()}
        for g, pairs in candidates.items():
            if not pairs:
                self.skipped.add("gap without frame pairs", f"gap {g}",
                                 f"no two usable frames are {g} apart ({self._frames_text()})")
        chosen = self._choose(candidates)
        threshold = conf["photometric_threshold"] if conf["photometric_check"] else None
        # Pairs run in source-frame order, so a window of ~2 x the largest gap reuses most decodes;
        # capped to bound memory (a 640x480 frame is ~5 MB as float colour + depth).
        cache = min(2 * max(gaps) + 4, 64)
        depth_cache, color_cache = LRUCache(max_items=cache), LRUCache(max_items=cache)
        bad: set[int] = set()

        def depth(i: int) -> np.ndarray:
            return depth_cache.get_or_load(i, lambda: folder.depth(i))

        def color(i: int) -> np.ndarray:
            return color_cache.get_or_load(i, lambda: folder.color(i))

        self.stats = {"candidates": 0, "geometric": 0, "photometric": 0}
        for source, target in sorted(chosen):  # frame order keeps the caches warm
            if source in bad or target in bad:
                continue
            label = f"{folder.frames[source].name} -> {folder.frames[target].name}"
            rng = np.random.default_rng([int(conf["seed"]), source, target])
            try:
                colors = (color(source), color(target)) if threshold is not None else None
                pa, pb, stats = pair_correspondences(
                    folder, source, target, int(conf["num_points"]), rng, depth(source), depth(target),
                    conf["occlusion_tolerance"], conf["occlusion_relative"], threshold, colors,
                )
            except RGBDFrameError as err:
                frame = folder.frames[err.frame].name if err.frame is not None else label
                self.skipped.add("unusable frame", frame, str(err))
                bad.add(err.frame if err.frame is not None else source)
                continue
            for key in self.stats:
                self.stats[key] += stats[key]
            if len(pa) < int(conf["min_points"]):
                self.skipped.add(
                    "pair without enough correspondences", label,
                    f"{len(pa)} of {stats['candidates']} query points passed (need {conf['min_points']})",
                )
                continue
            self.pairs.append(
                RGBDPairRecord(folder.frames[source].name, folder.frames[target].name, pa, pb,
                               name=f"{label} (gap {target - source})", gap=target - source)
            )
        # Pairs sorted by gap, then by frame, for readable per-pair reports.
        self.pairs.sort(key=lambda p: (p.gap, p.source))
        used = {p.source for p in self.pairs} | {p.target for p in self.pairs}
        self.images = [
            ImageRecord(frame.name, frame.color, sizes[i]) for i, frame in folder.frames.items() if frame.name in used
        ]

    def _frames_text(self) -> str:
        """``"N usable frames, numbers a..b, spacing d"`` for messages."""
        numbers = sorted(self.folder.frames)
        if not numbers:
            return "no usable frames"
        steps = sorted(set(np.diff(numbers).tolist()))
        spacing = f", spacing {steps[0]}" if len(steps) == 1 else (f", spacings {steps[:5]}" if steps else "")
        return f"{len(numbers)} usable frame(s), numbers {numbers[0]}..{numbers[-1]}{spacing}"

    def why_no_pairs(self) -> str:
        """Why ``pairs`` is empty, for the error message: frames, candidate pairs per gap, skips."""
        per_gap = ", ".join(f"gap {g}: {n} frame pair(s)" for g, n in self.candidates.items())
        return f"{self._frames_text()}; {per_gap}; skipped: {dict(self.skipped.counts)}"

    @staticmethod
    def split_budget(available: dict[int, int], budget: int) -> dict[int, int]:
        """``budget`` pairs split as evenly as possible over the gaps, never more than a gap has:
        what a small gap cannot use goes to the others (gaps without pairs get 0)."""
        take = {g: 0 for g in available}
        open_gaps = [g for g, n in available.items() if n > 0]
        while budget > 0 and open_gaps:
            share, extra = divmod(budget, len(open_gaps))
            for k, g in enumerate(open_gaps):
                add = min(share + (k < extra), available[g] - take[g])
                take[g] += add
                budget -= add
            open_gaps = [g for g in open_gaps if take[g] < available[g]]
        return take

    def _choose(self, candidates: dict[int, list[tuple[int, int]]]) -> list[tuple[int, int]]:
        """All candidate pairs, or a seeded sample of ``max_pairs`` split over the gaps (``split_budget``)."""
        max_pairs = self.conf["max_pairs"]
        if max_pairs is None:
            return [pair for pairs in candidates.values() for pair in pairs]
        rng = np.random.default_rng(int(self.conf["seed"]))
        quota = self.split_budget({g: len(p) for g, p in candidates.items()}, int(max_pairs))
        chosen = []
        for g, pairs in candidates.items():
            if quota[g]:
                chosen += [pairs[i] for i in np.sort(rng.choice(len(pairs), size=quota[g], replace=False))]
        return chosen
