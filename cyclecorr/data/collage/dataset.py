"""``CollageDataset``: pairs of collage scenes with exact correspondences, for supervised training."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.utils.data

from cyclecorr.cache import LRUCache
from cyclecorr.conf import merge_conf
from cyclecorr.data.collage.conf import default_conf
from cyclecorr.data.collage.scene import Collage, compose
from cyclecorr.data.collage.sources import ObjectCrop, crops_from_arrays, load_crops, shrink_crop
from cyclecorr.data.images import ImageReadError, apply_resize, find_images, load_image, plan_resize
from cyclecorr.geometry.homography import inside_image_np, transform_points_np
from cyclecorr.geometry.warp import sample_map, similarity_matrix


class CollageDataset(torch.utils.data.Dataset):
    """Pairs of collage scenes with exact correspondences, for supervised training.

    Item (same keys as :class:`~cyclecorr.data.pairs.CorrespondenceDataset` and
    :class:`~cyclecorr.data.rgbd.RGBDCorrespondenceDataset`)::

        image_a, image_b:   (3, H, W) float32 in [0, 1]
        points_a, points_b: (N, 2) float32, (x, y) pixels
        valid:              (N,) bool; padding (zeros) is False
        mask_a, mask_b:     (1, H, W) float32 union of pasted crops (conf["return_masks"])
        index: int, num_objects: int

    Item ``i`` is the same for the same ``(seed, i)`` (``numpy.random.default_rng([seed, i])``),
    whatever the worker or the order of access.

    Args:
        root: a crop-source folder (module docstring), several of them in a list, or a list of
            ``(image, mask)`` arrays / :class:`ObjectCrop`.
        size: output ``(H, W)``.
        num_points: ``N``.
        length: items per epoch (default: the number of crops).
        seed: seed of every random choice.
        backgrounds: a folder (or list file) of background images; ``None``: random textures
            (``cyclecorr.data.textures.random_textures``).
        conf: overrides of :data:`default_conf`.

    Attributes:
        crops: the object crops; ``skipped``: one message per skipped image, crop or background;
        counts: ``{"images", "unreadable", "empty_masks", "small", "crops"}``.
    """

    default_conf = default_conf

    def __init__(
        self,
        root: str | Path | Sequence[Any],
        size: Sequence[int] = (240, 320),
        num_points: int = 500,
        length: int | None = None,
        seed: int = 0,
        backgrounds: str | Path | None = None,
        conf: dict[str, Any] | None = None,
    ) -> None:
        self.conf = conf = merge_conf(default_conf, conf)
        if num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {num_points}")
        for key in ("num_objects", "num_distractors", "object_size"):
            lo, hi = conf[key]
            if not 0 <= lo <= hi:
                raise ValueError(f"conf[{key!r}] must be a range (min, max) with 0 <= min <= max, got {conf[key]}")
        if conf["num_objects"][1] < 1:
            raise ValueError(f"conf['num_objects'] must allow at least one object, got {conf['num_objects']}")
        if conf["distractor_order"] not in ("random", "top"):
            raise ValueError(f"conf['distractor_order'] must be 'random' or 'top', got {conf['distractor_order']!r}")
        self.size = (int(size[0]), int(size[1]))
        self.num_points = int(num_points)
        self.seed = int(seed)
        self.skipped: list[str] = []
        self.counts = {"images": 0, "unreadable": 0, "empty_masks": 0, "small": 0, "crops": 0}
        # crops larger than the largest paste are shrunk once, so no item pays for their size
        largest = float(conf["object_size"][1]) * math.sqrt(self.size[0] * self.size[1])
        # (cross-view crops keep their pixel grid: their points come from the frame's depth)
        self.crops = [
            c if conf["cross_view"] and c.view is not None else shrink_crop(c, largest / math.sqrt(c.area))
            for c in self._load(root)
        ]
        self._index_crops()
        self.backgrounds = find_images(backgrounds) if backgrounds is not None else []
        self._bad_backgrounds: set[int] = set()
        p = conf["texture_probability"]
        self.texture_probability = float((0.0 if self.backgrounds else 1.0) if p is None else p)
        if not self.backgrounds and self.texture_probability < 1.0:
            raise ValueError("texture_probability < 1 needs a backgrounds folder")
        self.length = int(length) if length is not None else len(self.crops)
        if self.length < 1:
            raise ValueError(f"length must be >= 1, got {self.length}")

    def _index_crops(self) -> None:
        """The crop count, the object index of every crop and, in cross-view mode, its partners."""
        self.counts["crops"] = len(self.crops)
        if self.conf["cross_view"]:
            self._init_views()
        ids = {name: i for i, name in enumerate(sorted({c.object_id for c in self.crops}))}
        self._object_index = np.array([ids[c.object_id] for c in self.crops])
        self.num_distinct = len(ids)

    @property
    def paths(self) -> list[Path]:
        """The image files the crops were cut from, sorted (none for crops of arrays)."""
        return sorted({c.image_path for c in self.crops if c.image_path is not None})

    def keep_images(self, indices: Sequence[int]) -> None:
        """Keep only the crops cut from ``paths[i]`` for ``i`` in ``indices`` (and crops of arrays):
        the images left out are never pasted (``train --val-keypoints`` takes its labelled frames
        out this way, as it does from an unordered image set)."""
        paths = self.paths
        kept = {paths[i] for i in indices}
        crops = [c for c in self.crops if c.image_path is None or c.image_path in kept]
        if not crops:
            raise ValueError(f"no collage crops left after keeping {len(kept)} of the {len(paths)} source images")
        self.crops = crops
        self._index_crops()

    def _init_views(self) -> None:
        """Cross-view mode: the RGB-D folders of the crops and, per crop, the crops of the same
        instance in other frames within ``view_gap``."""
        from cyclecorr.data.rgbd import RGBDFolder

        g0, g1 = (int(g) for g in self.conf["view_gap"])
        if not 0 <= g0 <= g1:
            raise ValueError(f"conf['view_gap'] must be a range (min, max) with 0 <= min <= max, got {self.conf['view_gap']}")
        folders = sorted({c.view[0] for c in self.crops if c.view is not None})
        if not folders:
            raise ValueError("cross_view needs crops of RGB-D frame folders (cyclecorr sim multiview: frame-*.mask.png "
                             "with depth, poses and camera-intrinsics.txt)")
        self._rgbd = {f: RGBDFolder(f) for f in folders}  # errors name a missing intrinsics file
        self._depth_cache = LRUCache(max_items=32)  # (folder, frame) -> depth; one item reads two frames
        groups: dict[tuple[str, int], list[int]] = {}
        for i, c in enumerate(self.crops):
            if c.view is not None and c.view[1] in self._rgbd[c.view[0]].frames:
                groups.setdefault((c.view[0], c.view[2]), []).append(i)
        self._partners: dict[int, list[int]] = {}
        for members in groups.values():
            for i in members:
                fi = self.crops[i].view[1]
                self._partners[i] = [j for j in members if j != i and g0 <= abs(self.crops[j].view[1] - fi) <= g1]

    def _depth(self, folder: str, frame: int) -> np.ndarray:
        return self._depth_cache.get_or_load((folder, frame), lambda: self._rgbd[folder].depth(frame))

    def _cross_view(self, crop_a: ObjectCrop, crop_b: ObjectCrop, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Crop-``a`` pixels -> crop-``b`` pixels through depth, poses and the occlusion test.

        Returns ``(points_b (M, 2), ok (M,))``; ``ok`` also needs the point on ``b``'s own mask.
        """
        from cyclecorr.geometry.reproject import reproject_points

        folder, fa, _ = crop_a.view
        fb = crop_b.view[1]
        rgbd = self._rgbd[folder]

        def t(array: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float64))[None]

        K = t(rgbd.K)
        frame_b, ok = reproject_points(
            t(points + np.asarray(crop_a.origin, np.float64)), t(self._depth(folder, fa)), K, t(rgbd.pose(fa)),
            K, t(rgbd.pose(fb)), depth_b=t(self._depth(folder, fb)),
            occlusion_tolerance=self.conf["occlusion_tolerance"], occlusion_relative=self.conf["occlusion_relative"],
        )
        pts = frame_b[0].numpy() - np.asarray(crop_b.origin, np.float64)
        ok = ok[0].numpy()
        q = np.floor(pts + 0.5).astype(np.int64)  # nearest crop pixel: must be the same instance
        h, w = crop_b.mask.shape
        on = ok & (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        on[on] = crop_b.mask[q[on, 1], q[on, 0]]
        return np.where(on[:, None], pts, 0.0), on

    def _load(self, root: Any) -> list[ObjectCrop]:
        if isinstance(root, (str, Path)):
            root = [root]
        root = list(root)
        if not root:
            raise ValueError("no crop source given (empty list)")
        if all(isinstance(r, (str, Path)) for r in root):
            crops: list[ObjectCrop] = []
            for r in root:
                found, skipped, counts = load_crops(r, self.conf)
                crops += found
                self.skipped += skipped
                for k in ("images", "unreadable", "empty_masks", "small"):
                    self.counts[k] += counts[k]
            if self.skipped:
                warnings.warn(
                    f"collage: skipped {len(self.skipped)} images/crops (see .skipped), e.g. {self.skipped[0]}", stacklevel=3
                )
            return crops
        return crops_from_arrays(root, int(self.conf["min_area"]), int(self.conf["padding"]))

    def __len__(self) -> int:
        return self.length

    # -- drawing ----------------------------------------------------------------------------------
    def _background(self, rng: np.random.Generator, avoid: int | None) -> tuple[np.ndarray, int | None]:
        H, W = self.size
        if rng.random() < self.texture_probability:
            from cyclecorr.data.textures import random_textures

            gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
            return random_textures(1, H, W, generator=gen)[0].permute(1, 2, 0).numpy(), None
        n = len(self.backgrounds)
        candidates = [i for i in range(n) if i != avoid] or list(range(n))
        # the draws do not depend on which files are already known to be bad: item i stays a
        # function of (seed, i) whatever was loaded before
        for _ in range(10 + 3 * n):
            i = candidates[int(rng.integers(len(candidates)))]
            if i in self._bad_backgrounds:
                continue
            try:
                image = load_image(self.backgrounds[i])
            except ImageReadError as err:
                self._bad_backgrounds.add(i)
                self.skipped.append(f"background {err}")
                warnings.warn(f"collage: skipping background {err}", stacklevel=4)
                continue
            plan = plan_resize(image.shape[:2], self.size, "random_crop", rng)
            out = apply_resize(image, plan).astype(np.float32) / 255.0
            if rng.random() < 0.5:
                out = out[:, ::-1]
            return np.ascontiguousarray(out), i
        raise RuntimeError(
            f"collage: no readable background image found in {10 + 3 * n} draws ({len(self._bad_backgrounds)} of {n} "
            f"unreadable): {self.skipped[-3:]}"
        )

    def _placement(self, crop: ObjectCrop, rng: np.random.Generator, centre: np.ndarray | None = None) -> np.ndarray:
        c = self.conf
        H, W = self.size
        size = rng.uniform(*c["object_size"]) * math.sqrt(H * W)
        scale = min(size / math.sqrt(max(crop.area, 1)), float(c["max_upscale"]))
        angle = rng.uniform(-c["rotation"], c["rotation"])
        shear = rng.uniform(-c["shear"], c["shear"])
        aspect = math.exp(rng.uniform(-c["aspect"], c["aspect"]))
        flip = bool(c["flip"]) and rng.random() < 0.5
        if centre is None:
            m = c["margin"]
            centre = np.array([rng.uniform(m * (W - 1), (1 - m) * (W - 1)), rng.uniform(m * (H - 1), (1 - m) * (H - 1))])
        return similarity_matrix(crop.centroid, centre, angle, scale, shear, aspect, flip)

    def _scene(self, objects: list[int], rng: np.random.Generator, avoid_background: int | None
               ) -> tuple[np.ndarray, np.ndarray, list[tuple[int, np.ndarray, bool]], np.ndarray, int | None]:
        """One scene: background, object and distractor layers in depth order, composed."""
        background, bg_index = self._background(rng, avoid_background)
        matrices = [self._placement(self.crops[k], rng) for k in objects]
        layers = [(k, M, True) for k, M in zip(objects, matrices)]
        layers = [layers[i] for i in rng.permutation(len(layers))]
        others = np.flatnonzero(~np.isin(self._object_index, self._object_index[objects]))
        lo, hi = self.conf["num_distractors"]
        count = int(rng.integers(lo, hi + 1)) if len(others) else 0
        H, W = self.size
        for _ in range(count):
            d = int(others[rng.integers(len(others))])
            # near a random object, so that it actually covers parts of objects
            h = int(rng.integers(len(matrices)))
            host, host_crop = matrices[h], self.crops[objects[h]]
            spread = self.conf["distractor_spread"] * math.sqrt(abs(np.linalg.det(host[:2, :2])) * host_crop.area)
            centre = transform_points_np(host, host_crop.centroid[None])[0] + rng.uniform(-spread, spread, 2)
            layer = (d, self._placement(self.crops[d], rng, centre), False)
            pos = len(layers) if self.conf["distractor_order"] == "top" else int(rng.integers(len(layers) + 1))
            layers.insert(pos, layer)
        image, vis = compose(background, [(self.crops[k], M) for k, M, _ in layers])
        return image, vis, layers, np.stack(matrices), bg_index

    def make(self, index: int) -> Collage:
        """The full :class:`Collage` of item ``index`` (what ``__getitem__`` is built from)."""
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for dataset of length {self.length}")
        rng = np.random.default_rng([self.seed, index])
        lo, hi = self.conf["num_objects"]
        k = max(1, min(int(rng.integers(lo, hi + 1)), self.num_distinct))
        # K crops of K different objects: one random crop per chosen object
        chosen_ids = rng.choice(self.num_distinct, size=k, replace=False)
        objects = [int(rng.choice(np.flatnonzero(self._object_index == i))) for i in chosen_ids]

        objects_b = list(objects)
        if self.conf["cross_view"]:  # the same objects seen from other cameras
            for j, c in enumerate(objects):
                partners = self._partners.get(c, [])
                if partners:
                    objects_b[j] = int(partners[int(rng.integers(len(partners)))])

        image_a, vis_a, layers_a, mats_a, bg = self._scene(objects, rng, None)
        image_b, vis_b, layers_b, mats_b, _ = self._scene(objects_b, rng, bg)

        per_object = math.ceil(max(1, int(self.conf["oversample"])) * self.num_points / k)
        src, owner = [], []
        for j, c in enumerate(objects):
            pix = self.crops[c].pixels
            pick = rng.choice(len(pix), size=min(per_object, len(pix)), replace=False)
            src.append(pix[pick])
            owner.append(np.full(len(pick), j))
        src_points, src_object = np.concatenate(src), np.concatenate(owner)
        # crop points of scene B's crops: the same points, or their reprojection into the other view
        crop_points_b, found = src_points.copy(), np.ones(len(src_points), bool)
        for j, (c, cb) in enumerate(zip(objects, objects_b)):
            if cb != c:
                sel = src_object == j
                crop_points_b[sel], found[sel] = self._cross_view(self.crops[c], self.crops[cb], src_points[sel])
        points, visible = {}, {}
        for scene, objs, crop_pts, mats, layers, vis in (
            ("a", objects, src_points, mats_a, layers_a, vis_a),
            ("b", objects_b, crop_points_b, mats_b, layers_b, vis_b),
        ):
            pts = np.empty_like(src_points)
            seen = np.zeros(len(src_points), bool)
            for j, c in enumerate(objs):
                sel = src_object == j
                pts[sel] = transform_points_np(mats[j], crop_pts[sel])
                layer = next(i for i, (kk, _, is_obj) in enumerate(layers) if is_obj and kk == c)
                weight = sample_map(vis[layer], pts[sel])
                seen[sel] = (weight > self.conf["visibility_threshold"]) & inside_image_np(pts[sel], self.size)
            points[scene], visible[scene] = pts, seen
        return Collage(
            image_a, image_b, vis_a, vis_b, layers_a, layers_b, objects, mats_a, mats_b,
            src_points, src_object, points["a"], points["b"], visible["a"], visible["b"] & found,
            objects_b, crop_points_b,
        )

    def __getitem__(self, index: int) -> dict[str, Any]:
        collage = self.make(index)
        n = self.num_points
        usable = np.flatnonzero(collage.valid)
        if len(usable) > n:
            rng = np.random.default_rng([self.seed, index, 1])
            usable = np.sort(rng.choice(usable, size=n, replace=False))
        points_a = np.zeros((n, 2), np.float32)
        points_b = np.zeros((n, 2), np.float32)
        valid = np.zeros(n, dtype=bool)
        points_a[: len(usable)] = collage.points_a[usable]
        points_b[: len(usable)] = collage.points_b[usable]
        valid[: len(usable)] = True

        def chw(image: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32))

        item: dict[str, Any] = {
            "image_a": chw(collage.image_a),
            "image_b": chw(collage.image_b),
            "points_a": torch.from_numpy(points_a),
            "points_b": torch.from_numpy(points_b),
            "valid": torch.from_numpy(valid),
        }
        if self.conf["return_masks"]:
            item["mask_a"] = torch.from_numpy(collage.foreground("a")[None].astype(np.float32))
            item["mask_b"] = torch.from_numpy(collage.foreground("b")[None].astype(np.float32))
        item["index"] = index
        item["num_objects"] = len(collage.objects)
        return item
