"""Collage scenes: object crops pasted on random backgrounds, with exact correspondences.

The "MO Collage Scenes" baseline of the paper trains a descriptor network with the distributional
loss on synthetic scenes composed from masked object crops. Here each item builds **two** scenes,
A and B, from the same ``K`` objects: every crop is pasted into each scene with its own random
similarity (optionally affine) transform, on a different background, in a random depth order,
with optional distractor crops of *other* objects that may cover them. A point on a crop's mask
moves with the crop's ``3 x 3`` matrices ``M_A`` and ``M_B``, so the correspondence
``M_A p <-> M_B p`` is exact; it is *valid* where the point is visible in both scenes (its own
pasted mask, not covered by a later paste).

Crop sources (see ``docs/collage.md``):

* a folder with ``images/`` and ``masks/`` (same file stems, masks 0/255: what ``cyclecorr
  prepare`` writes); each connected component of a binary mask is one object. 16-bit masks (the
  simulator's ``benchmark`` layout) are instance ids: one object per id, named by the category
  of ``annotations.json`` when the folder has one.
* a simulator multi-view folder (``scene-SSS/frame-NNNNNN.color.png`` + ``frame-NNNNNN.mask.png``
  with 16-bit instance ids, ``docs/sim.md``): one crop per instance id and frame; the object
  identity is its name from ``objects.json`` (else ``(scene folder, id)``), so two crops of the
  same object never meet in one item. With ``conf["cross_view"]`` scene B pastes the object's crop
  from another frame and the correspondences come from depth reprojection.
* a folder of images with ``conf["mask_dir"]`` naming the mask folder (matched by stem).
* in code: a list of ``(image, mask)`` arrays (or :class:`ObjectCrop`).

Pixel convention: ``(x, y)``, ``(0, 0)`` the centre of the top-left pixel. OpenCV's
``warpAffine`` uses the same convention, so a crop warped with ``M`` puts crop pixel ``p`` at
``M p`` (checked in ``tests/data/test_collage.py``).
"""

from __future__ import annotations

import json
import math
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.utils.data

from cyclecorr.data.images import ImageReadError, apply_resize, find_images, load_image, plan_resize
from cyclecorr.geometry.homography import inside_image_np, transform_points_np
from cyclecorr.utils import merge_conf

__all__ = [
    "ObjectCrop",
    "Collage",
    "CollageDataset",
    "load_crops",
    "crops_from_arrays",
    "similarity_matrix",
    "apply_matrix",
    "warp_crop",
    "compose",
]

_SIM_MASK_RE = re.compile(r"^(frame-\d+)\.mask\.png$", re.IGNORECASE)

default_conf: dict[str, Any] = {
    "num_objects": (2, 5),  # K per item, inclusive range
    "num_distractors": (0, 2),  # distractor crops per scene (other objects), inclusive range
    "distractor_order": "random",  # "random": anywhere in the depth order; "top": above all objects
    "object_size": (0.12, 0.3),  # sqrt(pasted mask area) / sqrt(H * W), drawn per object and scene
    "max_upscale": 2.5,  # never enlarge a crop more than this (blur)
    "rotation": 180.0,  # degrees, uniform in [-r, r]
    "shear": 0.0,  # degrees, uniform in [-s, s] (0: similarity transforms)
    "aspect": 0.0,  # log aspect-ratio change, uniform in [-a, a]
    "flip": False,  # mirror each paste with probability 0.5 (descriptors would have to be mirror-invariant)
    "margin": 0.1,  # object centres lie at least this fraction of the size inside the image
    "distractor_spread": 0.6,  # distractor centre: an object's centre + this x object size, random
    "visibility_threshold": 0.5,  # a point is visible where its own paste weighs more than this
    "oversample": 2,  # candidate points per wanted point
    # chance of a random texture instead of a background image; None: 1 without backgrounds, else 0
    "texture_probability": None,
    "return_masks": True,  # add mask_a, mask_b (1, H, W): union of everything pasted
    # sim multi-view / RGB-D sources only: scene B pastes a crop of the same object from another
    # frame, correspondences by depth reprojection with the occlusion test (cyclecorr.geometry.reproject)
    "cross_view": False,
    "view_gap": (1, 30),  # frame-number distance of the two crops, inclusive range
    "occlusion_tolerance": 0.01,  # metres (see reproject_points)
    "occlusion_relative": 0.01,
    # crop extraction
    "mask_dir": None,  # masks for a plain image folder (same stems)
    "mask_kind": "auto",  # "auto" (16-bit: instance ids, 8-bit: binary), "binary", "instance"
    "split_components": True,  # binary masks: one object per connected component
    "min_area": 100,  # crops with fewer mask pixels are skipped (and counted)
    "padding": 2,  # pixels of context kept around a crop's bounding box
    "sim_distractors": False,  # sim masks: also use distractor instances (ids >= 1000) as objects
    "frame_stride": 1,  # sim multi-view: use every n-th frame
    "max_crops": None,  # keep at most this many crops (evenly spaced), None: all
}


# -- crops ----------------------------------------------------------------------------------------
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
    """

    image: np.ndarray
    mask: np.ndarray
    source: str
    object_id: str
    origin: tuple[int, int] = (0, 0)
    view: tuple[str, int, int] | None = None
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
            ids = ids[ids < 1000]
        return [(f"id{int(i)}", raw == i) for i in ids]
    fg = raw > 0 if raw.max(initial=0) <= 1 else raw > 127
    if not conf["split_components"]:
        return [("mask", fg)] if fg.any() else []
    n, labels = cv2.connectedComponents(fg.astype(np.uint8), connectivity=8)
    return [(f"c{i}", labels == i) for i in range(1, n)]


def _read_raw_mask(path: Path) -> np.ndarray:
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else np.empty(0, np.uint8)
    raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if raw is None:
        raise ValueError(f"{path}: not a readable mask image")
    return raw


class _Loader:
    """Collects crops and the reasons crops were skipped."""

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = conf
        self.crops: list[ObjectCrop] = []
        self.skipped: list[str] = []
        self.counts = {"images": 0, "unreadable": 0, "empty_masks": 0, "small": 0}

    def add_image(self, image_path: Path, mask_path: Path, identity: Any = None, frame: tuple[str, int] | None = None) -> None:
        """Add the objects of one image; ``identity(label)`` names an object (default: the crop itself)."""
        self.counts["images"] += 1
        try:
            raw = _read_raw_mask(mask_path)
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
            self.crops.append(ObjectCrop(crop_image, crop_mask, source, object_id, origin, view))


def _match_masks(images: list[Path], mask_dir: Path) -> list[Path]:
    """The mask of each image, by file stem; errors name missing or ambiguous masks."""
    by_stem: dict[str, list[Path]] = {}
    for p in sorted(mask_dir.iterdir()):
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in (".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"):
            by_stem.setdefault(p.stem, []).append(p)
    stems: dict[str, Path] = {}
    for img in images:
        if img.stem in stems:
            raise ValueError(f"two images share the stem {img.stem!r} ({stems[img.stem]}, {img}); masks are matched by stem")
        stems[img.stem] = img
    missing = [p.name for p in images if p.stem not in by_stem]
    if missing:
        shown = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
        raise FileNotFoundError(f"{mask_dir}: no mask for {len(missing)} of {len(images)} images: {shown}")
    several = [f"{p.name}: {', '.join(m.name for m in by_stem[p.stem])}" for p in images if len(by_stem[p.stem]) > 1]
    if several:
        raise ValueError(f"{mask_dir}: several masks for one image: {'; '.join(several[:5])}")
    return [by_stem[p.stem][0] for p in images]


def _sim_names(folder: Path) -> dict[str, str]:
    """``{"id3": "bread", ...}`` from a sim ``objects.json`` when present and readable."""
    path = folder / "objects.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    out = {}
    for item in meta.get("objects", []) if isinstance(meta, dict) else []:
        if isinstance(item, dict) and "instance_id" in item and "name" in item:
            out[f"id{int(item['instance_id'])}"] = str(item["name"])
    return out


def _coco_names(root: Path) -> dict[str, dict[str, str]]:
    """``{image stem: {"id3": "bread", ...}}`` from a sim benchmark ``annotations.json`` (COCO), if any."""
    try:
        meta = json.loads((root / "annotations.json").read_text())
        categories = {c["id"]: str(c["name"]) for c in meta["categories"]}
        stems = {im["id"]: Path(im["file_name"]).stem for im in meta["images"]}
        out: dict[str, dict[str, str]] = {}
        for ann in meta["annotations"]:
            if "mask_value" in ann:
                out.setdefault(stems[ann["image_id"]], {})[f"id{int(ann['mask_value'])}"] = categories[ann["category_id"]]
        return out
    except (OSError, ValueError, KeyError, TypeError):
        return {}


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
    if conf["mask_dir"] is not None or (root / "images").is_dir():
        image_dir = root if conf["mask_dir"] is not None else root / "images"
        mask_dir = Path(conf["mask_dir"]) if conf["mask_dir"] is not None else root / "masks"
        if not mask_dir.is_dir():
            raise FileNotFoundError(f"{root}: mask folder {mask_dir} not found (collage crops need masks)")
        images = [p for p in find_images(image_dir) if mask_dir.resolve() not in p.resolve().parents]
        masks = _match_masks(images, mask_dir)
        coco = _coco_names(root)  # sim benchmark: object names per image and mask value
        for image_path, mask_path in zip(images, masks):
            names = coco.get(image_path.stem, {})

            def identity(label, n=names, src=f"{image_path}"):
                return f"sim:{n[label]}" if label in n else f"{src}#{label}"

            loader.add_image(image_path, mask_path, identity if names else None)
    else:
        sim_masks = sorted(p for p in root.rglob("*.mask.png") if _SIM_MASK_RE.match(p.name))
        if not sim_masks:
            raise ValueError(
                f"{root}: not a collage crop source: expected images/ + masks/ (cyclecorr prepare), "
                "frame-NNNNNN.mask.png + .color.png files (cyclecorr sim multiview), or conf['mask_dir']"
            )
        by_folder: dict[Path, list[Path]] = {}
        for p in sim_masks:
            by_folder.setdefault(p.parent, []).append(p)
        for folder, paths in sorted(by_folder.items()):
            names = _sim_names(folder)
            for mask_path in paths[:: max(1, int(conf["frame_stride"]))]:
                stem = _SIM_MASK_RE.match(mask_path.name).group(1)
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


def _shrink(crop: ObjectCrop, factor: float) -> ObjectCrop:
    """The crop reduced by ``factor`` (area averaging) when ``factor < 1``; the same crop otherwise."""
    if factor >= 1.0:
        return crop
    h, w = crop.mask.shape
    size = (max(1, round(w * factor)), max(1, round(h * factor)))
    image = cv2.resize(crop.image, size, interpolation=cv2.INTER_AREA)
    mask = cv2.resize(crop.mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5
    if not mask.any():
        return crop
    return ObjectCrop(image, mask, crop.source, crop.object_id)  # no origin / view: a new pixel grid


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


# -- geometry -------------------------------------------------------------------------------------
def similarity_matrix(
    center_src: Sequence[float],
    center_dst: Sequence[float],
    angle: float = 0.0,
    scale: float = 1.0,
    shear: float = 0.0,
    aspect: float = 1.0,
    flip: bool = False,
) -> np.ndarray:
    """``3 x 3`` map that puts crop point ``center_src`` at ``center_dst``.

    Around the source centre it mirrors (``flip``: x -> -x), scales by ``scale * aspect`` in x and
    ``scale / aspect`` in y, shears by ``shear`` degrees and rotates by ``angle`` degrees
    (counter-clockwise on screen, as ``cv2.getRotationMatrix2D``).
    """
    a, s = math.radians(angle), math.radians(shear)
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    sh = np.array([[1.0, math.tan(s)], [0.0, 1.0]])
    st = np.diag([scale * aspect * (-1.0 if flip else 1.0), scale / aspect])
    A = rot @ sh @ st
    M = np.eye(3)
    M[:2, :2] = A
    M[:2, 2] = np.asarray(center_dst, np.float64) - A @ np.asarray(center_src, np.float64)
    return M


def apply_matrix(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a ``3 x 3`` homogeneous map to ``(N, 2)`` points (``geometry.transform_points_np``:
    a point sent to infinity comes back as NaN)."""
    return transform_points_np(matrix, points)


def warp_crop(image: np.ndarray, matrix: np.ndarray, size: Sequence[int], prescale_below: float = 0.75) -> np.ndarray:
    """Warp ``image (h, w[, C])`` with the affine ``matrix`` into an ``(H, W[, C])`` canvas.

    Output pixel ``q`` takes the bilinear sample of the image at ``M^-1 q``, zero outside (OpenCV
    ``warpAffine``, pixel centres at integer coordinates). When the map shrinks by more than
    ``prescale_below``, the image is first reduced with area averaging (anti-aliasing) and the
    matrix corrected for that resize, so the geometry is unchanged.
    """
    H, W = int(size[0]), int(size[1])
    matrix = np.asarray(matrix, np.float64)
    if not np.allclose(matrix[2], [0, 0, 1]):
        raise ValueError(f"warp_crop needs an affine matrix (last row 0 0 1), got {matrix[2].tolist()}")
    image = np.ascontiguousarray(image, dtype=np.float32)
    s = math.sqrt(abs(np.linalg.det(matrix[:2, :2])))
    if s < prescale_below:
        h, w = image.shape[:2]
        nw, nh = max(1, round(w * s)), max(1, round(h * s))
        fx, fy = nw / w, nh / h
        # pixel-centre-aware resize map: x' = (x + 0.5) * fx - 0.5
        R = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5], [0.0, 0.0, 1.0]])
        shrunk = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        image = shrunk.reshape(nh, nw, *image.shape[2:])
        matrix = matrix @ np.linalg.inv(R)
    out = cv2.warpAffine(image, matrix[:2], (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(H, W, *image.shape[2:])


def compose(
    background: np.ndarray, layers: Sequence[tuple[ObjectCrop, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """Paste crops over a background, first layer at the bottom.

    Each crop is warped with premultiplied alpha (only mask pixels contribute colour, so nothing
    of the crop's surroundings bleeds into the edges): ``out = warp(c * m) + (1 - warp(m)) * out``.

    Args:
        background: ``(H, W, 3)`` float32 in ``[0, 1]``.
        layers: ``(crop, 3 x 3 matrix)`` from bottom to top.

    Returns:
        ``image (H, W, 3)`` float32 and ``visibility (L, H, W)`` float32: the weight of layer ``l``
        in each output pixel (its warped mask times one minus the masks of all later layers).
    """
    H, W = background.shape[:2]
    out = np.array(background, dtype=np.float32, copy=True)
    vis = np.zeros((len(layers), H, W), np.float32)
    for j, (crop, matrix) in enumerate(layers):
        h, w = crop.mask.shape
        # warp only into the window the crop can reach (its corners, plus a pixel for bilinear support)
        corners = apply_matrix(matrix, np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]]))
        x0, y0 = (max(int(math.floor(v)) - 1, 0) for v in corners.min(0))
        x1, y1 = min(int(math.ceil(corners[:, 0].max())) + 2, W), min(int(math.ceil(corners[:, 1].max())) + 2, H)
        if x0 >= x1 or y0 >= y1:
            continue  # entirely outside the image
        shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        m = crop.mask.astype(np.float32)
        rgba = np.concatenate([crop.image.astype(np.float32) * (m / 255.0)[..., None], m[..., None]], axis=2)
        warped = warp_crop(rgba, shift @ np.asarray(matrix, np.float64), (y1 - y0, x1 - x0))
        alpha = np.clip(warped[..., 3], 0.0, 1.0)
        window = out[y0:y1, x0:x1]
        out[y0:y1, x0:x1] = warped[..., :3] + (1.0 - alpha)[..., None] * window
        vis[:j, y0:y1, x0:x1] *= 1.0 - alpha
        vis[j, y0:y1, x0:x1] = alpha
    return np.clip(out, 0.0, 1.0), vis


def sample_map(values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``values (H, W)`` at ``(N, 2)`` points, 0 outside the image."""
    if len(points) == 0:
        return np.zeros(0, np.float32)
    mx = points[:, 0].astype(np.float32)[None]
    my = points[:, 1].astype(np.float32)[None]
    return cv2.remap(values.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)[0]


def inside(points: np.ndarray, size: Sequence[int]) -> np.ndarray:
    """``(N,)`` bool: the point lies in the image (``geometry.inside_image_np``: ``-0.5 <= x <= W - 0.5``
    and the same for ``y``)."""
    return inside_image_np(points, size)


# -- one item -------------------------------------------------------------------------------------
@dataclass
class Collage:
    """Everything about one collage pair (for tests, figures and debugging).

    Attributes:
        image_a, image_b: ``(H, W, 3)`` float32.
        visibility_a, visibility_b: ``(L, H, W)`` weight of each layer (see :func:`compose`).
        layers_a, layers_b: ``(crop index, matrix, is_object)`` per layer, bottom first.
        objects: the ``K`` crop indices; ``matrices_a``, ``matrices_b``: ``(K, 3, 3)`` their maps.
        source_points: ``(M, 2)`` candidate points in crop pixels, ``source_object``: ``(M,)``
            index into ``objects``; ``points_a``, ``points_b``: ``(M, 2)`` their images;
            ``visible_a``, ``visible_b``: ``(M,)`` bool.
        objects_b: the crops scene B pastes (``objects``, or other views of them with
            ``cross_view``); ``crop_points_b``: ``(M, 2)`` the source points in those crops.
    """

    image_a: np.ndarray
    image_b: np.ndarray
    visibility_a: np.ndarray
    visibility_b: np.ndarray
    layers_a: list
    layers_b: list
    objects: list[int]
    matrices_a: np.ndarray
    matrices_b: np.ndarray
    source_points: np.ndarray
    source_object: np.ndarray
    points_a: np.ndarray
    points_b: np.ndarray
    visible_a: np.ndarray
    visible_b: np.ndarray
    objects_b: list[int] = field(default_factory=list)
    crop_points_b: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        return self.visible_a & self.visible_b

    def foreground(self, scene: str) -> np.ndarray:
        """``(H, W)`` union of everything pasted in scene ``"a"`` or ``"b"``."""
        vis = self.visibility_a if scene == "a" else self.visibility_b
        return np.clip(vis.sum(0), 0.0, 1.0) if len(vis) else np.zeros(vis.shape[1:], np.float32)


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
            c if conf["cross_view"] and c.view is not None else _shrink(c, largest / math.sqrt(c.area))
            for c in self._load(root)
        ]
        self.counts["crops"] = len(self.crops)
        if conf["cross_view"]:
            self._init_views()
        ids = {name: i for i, name in enumerate(sorted({c.object_id for c in self.crops}))}
        self._object_index = np.array([ids[c.object_id] for c in self.crops])
        self.num_distinct = len(ids)
        self.backgrounds = find_images(backgrounds) if backgrounds is not None else []
        self._bad_backgrounds: set[int] = set()
        p = conf["texture_probability"]
        self.texture_probability = float((0.0 if self.backgrounds else 1.0) if p is None else p)
        if not self.backgrounds and self.texture_probability < 1.0:
            raise ValueError("texture_probability < 1 needs a backgrounds folder")
        self.length = int(length) if length is not None else len(self.crops)
        if self.length < 1:
            raise ValueError(f"length must be >= 1, got {self.length}")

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
        self._depth_cache: dict[tuple[str, int], np.ndarray] = {}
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
        key = (folder, frame)
        if key not in self._depth_cache:
            if len(self._depth_cache) >= 32:
                self._depth_cache.pop(next(iter(self._depth_cache)))
            self._depth_cache[key] = self._rgbd[folder].depth(frame)
        return self._depth_cache[key]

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

    def _scene(self, objects: list[int], rng: np.random.Generator, avoid_background: int | None):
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
            centre = apply_matrix(host, host_crop.centroid[None])[0] + rng.uniform(-spread, spread, 2)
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
                pts[sel] = apply_matrix(mats[j], crop_pts[sel])
                layer = next(i for i, (kk, _, is_obj) in enumerate(layers) if is_obj and kk == c)
                weight = sample_map(vis[layer], pts[sel])
                seen[sel] = (weight > self.conf["visibility_threshold"]) & inside(pts[sel], self.size)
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
