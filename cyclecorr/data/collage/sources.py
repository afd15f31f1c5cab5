"""Collage crop sources: object crops cut out of folders (``images/`` + ``masks/``, the simulator's
benchmark and multi-view folders, an image folder with ``conf["mask_dir"]``) or of arrays.

The names of the simulator's files (``annotations.json`` with ``mask_value``, ``frame-NNNNNN.mask.png``,
``objects.json``) come from :mod:`cyclecorr.data.sim_layout`, which the simulator's writers use too.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cyclecorr.conf import merge_conf
from cyclecorr.data import sim_layout
from cyclecorr.data.collage.conf import default_conf
from cyclecorr.data.images import find_images, load_image, match_masks, read_raw


@dataclass
class ObjectCrop:
    """One object cut out of an image.

    Attributes:
        image: ``(h, w, 3)`` uint8 RGB (the object's bounding box plus ``padding``).
        mask: ``(h, w)`` bool, True on the object.
        source: where it came from, for messages (``path#component`` or ``objects[i]``).
        object_id: identity: crops with the same id show the same object and are never combined.
        origin: ``(x0, y0)`` of the crop in its source image (crop pixel + origin = image pixel).
        view: ``(folder, frame number, instance id)`` for crops of an RGB-D frame folder, else None.
        image_path: the image file it was cut from (None for crops of arrays).
    """

    image: np.ndarray
    mask: np.ndarray
    source: str
    object_id: str
    origin: tuple[int, int] = (0, 0)
    view: tuple[str, int, int] | None = None
    image_path: Path | None = None
    _pixels: np.ndarray | None = field(default=None, repr=False)
    _centroid: np.ndarray | None = field(default=None, repr=False)

    @property
    def area(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def pixels(self) -> np.ndarray:
        """``(P, 2)`` float64 ``(x, y)`` of the mask's pixel centres."""
        if self._pixels is None:
            ys, xs = np.nonzero(self.mask)
            self._pixels = np.stack([xs, ys], -1).astype(np.float64)
        return self._pixels

    @property
    def centroid(self) -> np.ndarray:
        """``(2,)`` mean ``(x, y)`` of the mask pixels: the pivot of the paste transforms."""
        if self._centroid is None:
            self._centroid = self.pixels.mean(0)
        return self._centroid


def _cut(image: np.ndarray, mask: np.ndarray, padding: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Cut the bounding box of ``mask`` (plus ``padding``) out of ``image`` and ``mask``; also its ``(x0, y0)``."""
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    y0, y1 = max(ys.min() - padding, 0), min(ys.max() + padding + 1, h)
    x0, x1 = max(xs.min() - padding, 0), min(xs.max() + padding + 1, w)
    return np.ascontiguousarray(image[y0:y1, x0:x1]), np.ascontiguousarray(mask[y0:y1, x0:x1]), (int(x0), int(y0))


def _as_rgb_uint8(image: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(image.detach().cpu().numpy() if hasattr(image, "detach") else image)
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[2] != 3:  # (3, H, W) tensor layout
        arr = np.moveaxis(arr, 0, -1)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"{name}: expected an (H, W, 3) image, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        if not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"{name}: expected uint8 or float in [0, 1], got dtype {arr.dtype}")
        if arr.size and not (np.isfinite(arr).all() and arr.min() >= 0.0 and arr.max() <= 1.0):
            raise ValueError(f"{name}: float images must lie in [0, 1], got [{arr.min():.3g}, {arr.max():.3g}]")
        arr = np.clip(np.rint(arr * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(arr)


def _object_masks(raw: np.ndarray, kind: str, conf: dict[str, Any]) -> list[tuple[str, np.ndarray]]:
    """Split one mask image into ``(label, bool mask)`` per object."""
    if raw.ndim == 3:  # colour-stored masks: brightest channel
        raw = raw[..., :3].max(axis=2)
    if kind == "auto":
        kind = "instance" if raw.dtype == np.uint16 else "binary"
    if kind == "instance":
        ids = np.unique(raw)
        ids = ids[ids > 0]
        if not conf["sim_distractors"]:
            ids = ids[ids < sim_layout.FIRST_DISTRACTOR_ID]
        return [(f"id{int(i)}", raw == i) for i in ids]
    fg = raw > 0 if raw.max(initial=0) <= 1 else raw > 127
    if not conf["split_components"]:
        return [("mask", fg)] if fg.any() else []
    n, labels = cv2.connectedComponents(fg.astype(np.uint8), connectivity=8)
    return [(f"c{i}", labels == i) for i in range(1, n)]


class _Loader:
    """Collects crops and the reasons crops were skipped."""

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = conf
        self.crops: list[ObjectCrop] = []
        self.skipped: list[str] = []
        self.counts = {"images": 0, "unreadable": 0, "empty_masks": 0, "small": 0}

    def add_image(self, image_path: Path, mask_path: Path, identity: Callable[[str], str] | None = None,
                  frame: tuple[str, int] | None = None) -> None:
        """Add the objects of one image; ``identity(label)`` names an object (default: the crop itself)."""
        self.counts["images"] += 1
        try:
            raw = read_raw(mask_path, channels=None)  # colour-stored masks too
            image = load_image(image_path)
        except (ValueError, OSError) as err:  # ImageReadError is a ValueError
            self.counts["unreadable"] += 1
            self.skipped.append(f"{image_path}: {err}")
            return
        if raw.shape[:2] != image.shape[:2]:
            raise ValueError(
                f"{mask_path}: mask size {raw.shape[1]}x{raw.shape[0]} differs from image {image_path} "
                f"({image.shape[1]}x{image.shape[0]})"
            )
        objects = _object_masks(raw, self.conf["mask_kind"], self.conf)
        if not objects:
            self.counts["empty_masks"] += 1
            self.skipped.append(f"{mask_path}: empty mask (no object pixels)")
            return
        for label, mask in objects:
            source = f"{image_path}#{label}"
            area = int(mask.sum())
            if area < self.conf["min_area"]:
                self.counts["small"] += 1
                self.skipped.append(f"{source}: {area} mask pixels < min_area {self.conf['min_area']}")
                continue
            crop_image, crop_mask, origin = _cut(image, mask, int(self.conf["padding"]))
            object_id = identity(label) if identity is not None else source
            view = (frame[0], frame[1], int(label[2:])) if frame is not None and label.startswith("id") else None
            self.crops.append(ObjectCrop(crop_image, crop_mask, source, object_id, origin, view, Path(image_path)))


def _labelled(names: dict[int, str]) -> dict[str, str]:
    """Instance id -> name, keyed by the labels :func:`_object_masks` gives instance masks (``id3``)."""
    return {f"id{i}": name for i, name in names.items()}


def load_crops(root: str | Path, conf: dict[str, Any] | None = None) -> tuple[list[ObjectCrop], list[str], dict[str, int]]:
    """Cut object crops out of a crop-source folder (layouts in the module docstring).

    Returns:
        ``(crops, skipped, counts)``: the crops, one message per skipped image or crop, and counts
        ``{"images", "unreadable", "empty_masks", "small", "crops"}``.

    Raises:
        FileNotFoundError: ``root`` or a mask is missing (names them).
        ValueError: unknown layout, a mask whose size differs from its image's (names both files),
            or no usable object at all (with the reasons).
    """
    conf = merge_conf(default_conf, conf)
    if conf["mask_kind"] not in ("auto", "binary", "instance"):
        raise ValueError(f"conf['mask_kind'] must be 'auto', 'binary' or 'instance', got {conf['mask_kind']!r}")
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"collage source not found: {root}")
    loader = _Loader(conf)
    if conf["mask_dir"] is not None or (root / sim_layout.IMAGES).is_dir():
        image_dir = root if conf["mask_dir"] is not None else root / sim_layout.IMAGES
        mask_dir = Path(conf["mask_dir"]) if conf["mask_dir"] is not None else root / sim_layout.MASKS
        if not mask_dir.is_dir():
            raise FileNotFoundError(f"{root}: mask folder {mask_dir} not found (collage crops need masks)")
        images = [p for p in find_images(image_dir) if mask_dir.resolve() not in p.resolve().parents]
        masks = match_masks(mask_dir, images, root=image_dir)
        coco = sim_layout.benchmark_object_names(root)  # sim benchmark: object names per image and mask value
        for image_path, mask_path in zip(images, masks):
            names = _labelled(coco.get(image_path.stem, {}))

            def identity(label: str, n: dict[str, str] = names, src: str = f"{image_path}") -> str:
                return f"sim:{n[label]}" if label in n else f"{src}#{label}"

            loader.add_image(image_path, mask_path, identity if names else None)
    else:
        sim_masks = sorted(p for p in root.rglob("*.mask.png") if sim_layout.MASK_NAME_RE.match(p.name))
        if not sim_masks:
            raise ValueError(
                f"{root}: not a collage crop source: expected images/ + masks/ (cyclecorr prepare), "
                "frame-NNNNNN.mask.png + .color.png files (cyclecorr sim multiview), or conf['mask_dir']"
            )
        by_folder: dict[Path, list[Path]] = {}
        for p in sim_masks:
            by_folder.setdefault(p.parent, []).append(p)
        for folder, paths in sorted(by_folder.items()):
            names = _labelled(sim_layout.multiview_object_names(folder))
            for mask_path in paths[:: max(1, int(conf["frame_stride"]))]:
                stem = sim_layout.MASK_NAME_RE.match(mask_path.name).group(1)
                colours = [folder / f"{stem}.color.{ext}" for ext in ("png", "jpg", "jpeg")]
                colour = next((c for c in colours if c.is_file()), None)
                if colour is None:
                    raise FileNotFoundError(f"{mask_path}: no colour image {stem}.color.png/.jpg beside it")
                # the same object in every frame (and, by name, in every scene) has one identity
                loader.add_image(
                    colour, mask_path, lambda label, f=folder, n=names: f"sim:{n[label]}" if label in n else f"{f}#{label}",
                    frame=(str(folder), int(stem.split("-")[1])),
                )
    crops = _limit(loader.crops, conf["max_crops"])
    counts = {**loader.counts, "crops": len(crops)}
    if not crops:
        shown = "; ".join(loader.skipped[:5]) + (" ..." if len(loader.skipped) > 5 else "")
        raise ValueError(
            f"{root}: no usable object crops in {counts['images']} images (unreadable {counts['unreadable']}, "
            f"empty masks {counts['empty_masks']}, below min_area {counts['small']}): {shown}"
        )
    return crops, loader.skipped, counts


def _limit(crops: list[ObjectCrop], max_crops: int | None) -> list[ObjectCrop]:
    if max_crops is None or len(crops) <= max_crops:
        return crops
    keep = np.linspace(0, len(crops) - 1, int(max_crops)).round().astype(int)
    return [crops[i] for i in np.unique(keep)]


def shrink_crop(crop: ObjectCrop, factor: float) -> ObjectCrop:
    """The crop reduced by ``factor`` (area averaging) when ``factor < 1``; the same crop otherwise."""
    if factor >= 1.0:
        return crop
    h, w = crop.mask.shape
    size = (max(1, round(w * factor)), max(1, round(h * factor)))
    image = cv2.resize(crop.image, size, interpolation=cv2.INTER_AREA)
    mask = cv2.resize(crop.mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5
    if not mask.any():
        return crop
    # no origin / view: a new pixel grid (the file it came from stays)
    return ObjectCrop(image, mask, crop.source, crop.object_id, image_path=crop.image_path)


def crops_from_arrays(objects: Sequence[Any], min_area: int = 1, padding: int = 2) -> list[ObjectCrop]:
    """Crops from ``(image, mask)`` pairs (or :class:`ObjectCrop`); every item is its own object.

    ``image``: ``(h, w, 3)`` uint8 or float in ``[0, 1]``; ``mask``: ``(h, w)`` bool / 0-1 / 0-255.
    The crop is the mask's bounding box plus ``padding``.

    Raises:
        ValueError: wrong shapes, mask and image sizes differ, or an empty mask (names the item).
    """
    out = []
    for i, item in enumerate(objects):
        name = f"objects[{i}]"
        if isinstance(item, ObjectCrop):
            out.append(item)
            continue
        try:
            image, mask = item
        except (TypeError, ValueError):
            raise ValueError(f"{name}: expected an (image, mask) pair, got {type(item).__name__}") from None
        image = _as_rgb_uint8(image, name)
        mask = np.asarray(mask.detach().cpu().numpy() if hasattr(mask, "detach") else mask)
        if mask.ndim == 3 and 1 in (mask.shape[0], mask.shape[2]):
            mask = mask.reshape(mask.shape[0], -1) if mask.shape[2] == 1 else mask[0]
        if mask.shape != image.shape[:2]:
            raise ValueError(f"{name}: mask shape {mask.shape} differs from the image's {image.shape[:2]}")
        mask = mask > (0.5 if mask.dtype != np.uint8 or mask.max(initial=0) <= 1 else 127)
        if int(mask.sum()) < max(1, min_area):
            problem = "empty mask" if not mask.any() else f"{int(mask.sum())} mask pixels < min_area {min_area}"
            raise ValueError(f"{name}: {problem}")
        crop_image, crop_mask, origin = _cut(image, mask, padding)
        out.append(ObjectCrop(crop_image, crop_mask, name, name, origin))
    if not out:
        raise ValueError("no objects given (empty list)")
    return out
