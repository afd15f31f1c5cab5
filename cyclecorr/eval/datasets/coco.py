"""Annotated keypoints in COCO keypoints JSON (as CVAT and Label Studio export them).

Expected content::

    {"images": [{"id": 1, "file_name": "a.jpg", "width": 640, "height": 480}, ...],
     "annotations": [{"image_id": 1, "category_id": 3, "keypoints": [x1, y1, v1, x2, ...],
                      "attributes": {"track_id": 7}}, ...],
     "categories": [{"id": 3, "name": "mug", "keypoints": ["handle", "rim", ...]}, ...]}

**Object identity.** Two annotations in different images are the same object when they have the
same identity: with ``identity="auto"`` (default) the track / instance id when the annotation has
one (``track_id`` or ``instance_id``, top level or inside ``attributes``, as CVAT writes for
tracks), otherwise the category. ``"category"`` and ``"track"`` force one of them. An identity
that occurs twice in one image is ambiguous there and skipped (counted).

**Pairs.** Every ordered pair of different images sharing an object gives one ``PairRecord``
per object, holding the keypoints (by index in the category's keypoint list) visible in both.
"Visible" is ``v >= min_visibility``: COCO's ``v = 2`` (labelled and visible) by default;
``min_visibility=1`` also admits ``v = 1`` (labelled but occluded).

**Coordinates.** COCO puts ``(0, 0)`` at the top-left *corner* of the top-left pixel (its centre
is ``(0.5, 0.5)``), and so do CVAT ("COCO Keypoints 1.0", float coordinates), Label Studio (its
COCO export rounds keypoints to whole numbers of that convention) and ``cyclecorr sim
benchmark``. With ``pixel_origin="corner"`` 0.5 is subtracted to reach the pixel-centre
convention of ``docs/conventions.md``; ``"center"`` is for files already in pixel-centre
coordinates. The default ``"auto"`` takes the file's ``info.pixel_origin`` when it has one (sim
files written before the switch to corner carry ``"center"``), else ``"corner"``. A file's own
``info.pixel_origin`` always wins over a different explicit option (with a warning): it
describes that file.
"""

from __future__ import annotations

import json
import logging
from collections import defaultdict
from pathlib import Path

import numpy as np

from cyclecorr.conf import merge_conf
from cyclecorr.eval.datasets.base import (
    EvalDataset,
    ImageRecord,
    PairRecord,
    image_read_errors,
    read_image_size,
)
from cyclecorr.geometry.homography import inside_image_np

IDENTITY_KEYS = ("track_id", "instance_id")
log = logging.getLogger(__name__)


class COCOFormatError(ValueError):
    """A COCO keypoints file that cannot be used at all (the message names the file)."""


class COCOKeypoints(EvalDataset):
    """Pairs of images sharing annotated objects in a COCO keypoints JSON file.

    Args:
        path: the JSON file, or a folder holding exactly one ``*.json`` (or ``annotations.json``).
        conf: options, see ``default_conf``:
            ``image_root``: folder the ``file_name`` entries are relative to (default: the JSON's
            folder, then its ``images/`` subfolder);
            ``identity``: ``"auto" | "category" | "track"`` (module docstring);
            ``min_visibility``: 1 or 2;
            ``objects``: keep only these objects (category names or ids, or identity strings);
            ``max_pairs`` / ``seed``: seeded random sample of the pairs;
            ``pixel_origin``: ``"corner" | "center" | "auto"`` (auto: the file's ``info.pixel_origin``
            when it has one, as `cyclecorr sim benchmark` writes, else ``"corner"``; a declared
            ``info.pixel_origin`` wins over an explicit option);
            ``min_points``: pairs with fewer common visible keypoints are skipped.
    """

    default_conf = {
        "image_root": None,
        "identity": "auto",
        "min_visibility": 2,
        "objects": None,
        "max_pairs": None,
        "seed": 0,
        "pixel_origin": "auto",
        "min_points": 1,
    }

    def __init__(self, path: str | Path, conf: dict | None = None, **kwargs) -> None:
        super().__init__()
        self.conf = conf = merge_conf(self.default_conf, {**(conf or {}), **kwargs})
        if conf["identity"] not in ("auto", "category", "track"):
            raise ValueError(f"identity must be 'auto', 'category' or 'track', got {conf['identity']!r}")
        if conf["min_visibility"] not in (1, 2):
            raise ValueError(f"min_visibility must be 1 or 2, got {conf['min_visibility']!r}")
        if conf["pixel_origin"] not in ("corner", "center", "auto"):
            raise ValueError(f"pixel_origin must be 'corner', 'center' or 'auto', got {conf['pixel_origin']!r}")
        self.path = _find_json(Path(path))
        self.name = self.path.stem
        data = _read_json(self.path)
        conf["pixel_origin"] = _pixel_origin(data, conf["pixel_origin"], self.path)
        self._roots = [Path(conf["image_root"])] if conf["image_root"] else _image_roots(self.path)

        categories = {c.get("id"): c for c in data.get("categories", []) if isinstance(c, dict)}
        records = self._read_images(data["images"])
        keypoints = self._read_annotations(data["annotations"], records, categories)
        self._build_pairs(keypoints, categories)
        self.limit_pairs(conf["max_pairs"], conf["seed"])

    # -- images --------------------------------------------------------------------------------
    def _resolve(self, file_name: str) -> Path:
        return _resolve_in(self._roots, file_name)

    def _read_images(self, entries: list) -> dict:
        records = {}
        for index, entry in enumerate(entries):
            item = f"{self.path.name}: images[{index}]"
            if not isinstance(entry, dict) or "id" not in entry or "file_name" not in entry:
                self.skipped.add("malformed image entry", item, "needs 'id' and 'file_name'")
                continue
            item = f"{self.path.name}: image {entry['id']} ({entry['file_name']})"
            if entry["id"] in records:
                self.skipped.add("duplicate image id", item, "the first entry is kept")
                continue
            path = self._resolve(str(entry["file_name"]))
            try:
                size = read_image_size(path)
            except image_read_errors() as err:
                reason = "missing image file" if not path.is_file() else "unreadable image file"
                self.skipped.add(reason, item, str(err))
                continue
            declared = (entry.get("height"), entry.get("width"))
            if all(isinstance(d, (int, float)) for d in declared) and tuple(int(d) for d in declared) != size:
                self.skipped.add(
                    "image size mismatch",
                    item,
                    f"file is {size[1]}x{size[0]} but the JSON says {int(declared[1])}x{int(declared[0])}",
                )
                continue
            meta = {"scene_id": entry["scene_id"]} if "scene_id" in entry else {}
            records[entry["id"]] = ImageRecord(id=str(entry["id"]), path=path, size=size, meta=meta)
        return records

    # -- annotations ---------------------------------------------------------------------------
    def _identity(self, ann: dict) -> str:
        if self.conf["identity"] in ("auto", "track"):
            attributes = ann.get("attributes") if isinstance(ann.get("attributes"), dict) else {}
            for key in IDENTITY_KEYS:
                for holder in (ann, attributes):
                    if holder.get(key) is not None:
                        return f"{ann.get('category_id')}/{key}={holder[key]}"
            if self.conf["identity"] == "track":
                raise KeyError("annotation has no track_id / instance_id")
        return str(ann.get("category_id"))

    def _read_annotations(self, entries: list, records: dict, categories: dict) -> dict:
        """``{identity: {image_id: (K, 3) array x, y, v}}`` after all per-annotation checks."""
        out: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
        ambiguous: set[tuple[str, str]] = set()
        shift = 0.5 if self.conf["pixel_origin"] == "corner" else 0.0
        wanted = None if self.conf["objects"] is None else {str(o) for o in _as_list(self.conf["objects"])}
        for index, ann in enumerate(entries):
            item = f"{self.path.name}: annotations[{index}]"
            if not isinstance(ann, dict) or "image_id" not in ann or "keypoints" not in ann:
                self.skipped.add("malformed annotation", item, "needs 'image_id' and 'keypoints'")
                continue
            if ann.get("id") is not None:
                item = f"{self.path.name}: annotation {ann['id']} (image {ann['image_id']})"
            if ann["image_id"] not in records:
                self.skipped.add("annotation of a skipped or unknown image", item, f"image id {ann['image_id']}")
                continue
            kps = ann["keypoints"]
            try:
                kps = np.asarray(kps, dtype=np.float64)
            except (TypeError, ValueError):
                kps = np.zeros(1)
            if kps.ndim != 1 or kps.size == 0 or kps.size % 3 or not np.isfinite(kps).all():
                self.skipped.add("malformed keypoints", item, "'keypoints' must be a flat list x, y, v, x, y, v, ...")
                continue
            kps = kps.reshape(-1, 3).copy()
            category = categories.get(ann.get("category_id"), {})
            names = category.get("keypoints")
            if isinstance(names, list) and names and len(names) != len(kps):
                self.skipped.add(
                    "malformed keypoints", item, f"{len(kps)} keypoints but category has {len(names)} names"
                )
                continue
            try:
                identity = self._identity(ann)
            except KeyError as err:
                self.skipped.add("annotation without track id", item, str(err))
                continue
            if wanted is not None and not ({identity, str(ann.get("category_id")), str(category.get("name"))} & wanted):
                continue
            record = records[ann["image_id"]]
            kps[:, :2] -= shift
            labelled = kps[:, 2] > 0
            outside = labelled & ~inside_image_np(kps[:, :2], record.size)
            if outside.any():
                self.skipped.add(
                    "keypoint outside the image",
                    item,
                    f"{int(outside.sum())} keypoint(s) outside the {record.size[1]}x{record.size[0]} image",
                    count=int(outside.sum()),
                )
                kps[outside, 2] = 0
            key = (identity, record.id)
            if key in ambiguous:
                continue
            if record.id in out[identity]:
                ambiguous.add(key)
                del out[identity][record.id]
                self.skipped.add(
                    "ambiguous object",
                    f"{self.path.name}: image {record.id}",
                    f"object {identity} is annotated more than once (give tracks/instance ids, or use identity='track')",
                )
                continue
            out[identity][record.id] = kps
        self.images = [records[k] for k in records]
        return out

    # -- pairs ---------------------------------------------------------------------------------
    def _build_pairs(self, keypoints: dict, categories: dict) -> None:
        min_vis = self.conf["min_visibility"]
        used: set[str] = set()
        for identity in sorted(keypoints):
            per_image = keypoints[identity]
            ids = [r.id for r in self.images if r.id in per_image]  # dataset order
            for source in ids:
                for target in ids:
                    if source == target:
                        continue
                    ks, kt = per_image[source], per_image[target]
                    if len(ks) != len(kt):
                        self.skipped.add(
                            "malformed keypoints",
                            f"{self.path.name}: object {identity}, images {source}/{target}",
                            f"{len(ks)} vs {len(kt)} keypoints",
                        )
                        continue
                    common = (ks[:, 2] >= min_vis) & (kt[:, 2] >= min_vis)
                    if common.sum() < max(self.conf["min_points"], 1):
                        self.skipped.add(
                            "no common visible keypoint",
                            f"{self.path.name}: object {identity}, image {source} -> {target}",
                            f"{int(common.sum())} keypoints visible in both",
                        )
                        continue
                    self.pairs.append(
                        PairRecord(
                            source=source,
                            target=target,
                            points_source=ks[common, :2],
                            points_target=kt[common, :2],
                            object_id=identity,
                            name=f"{source}->{target} [{_object_name(identity, categories)}]",
                        )
                    )
                    used.update((source, target))
        self.images = [r for r in self.images if r.id in used]


def _resolve_in(roots: list[Path], file_name: str) -> Path:
    """Where ``file_name`` is: absolute as it is, else below the first root holding it, else the
    bare name below a root (exports often flatten folders), else below the first root (missing)."""
    candidate = Path(file_name)
    if candidate.is_absolute():
        return candidate
    for root in roots:
        if (root / candidate).is_file():
            return root / candidate
    for root in roots:
        if (root / candidate.name).is_file():
            return root / candidate.name
    return roots[0] / candidate


def labelled_images(path: str | Path, image_root: str | Path | None = None) -> list[tuple[str, Path]]:
    """``(file_name, path)`` of every image entry of a COCO keypoints file, each ``file_name``
    resolved as :class:`COCOKeypoints` resolves it (the path may not exist). ``COCOFormatError``
    for a file that is not COCO keypoints JSON."""
    json_path = _find_json(Path(path))
    data = _read_json(json_path)
    roots = [Path(image_root)] if image_root else _image_roots(json_path)
    return [(str(e["file_name"]), _resolve_in(roots, str(e["file_name"])))
            for e in data["images"] if isinstance(e, dict) and "file_name" in e]


def _image_roots(path: Path) -> list[Path]:
    """Folders ``file_name`` may be relative to: the JSON's folder and its ``images/``; for a JSON
    inside ``annotations/`` (CVAT: ``annotations/person_keypoints_<subset>.json`` beside
    ``images/<subset>/``) also the export's root, its ``images/`` and ``images/<subset>/``."""
    roots = [path.parent, path.parent / "images"]
    if path.parent.name == "annotations":
        root = path.parent.parent
        roots += [root, root / "images"]
        subset = path.stem.rpartition("_")[2] if "_" in path.stem else ""
        if subset:
            roots.append(root / "images" / subset)
    return roots


def _pixel_origin(data: dict, option: str, path: Path) -> str:
    """The file's ``info.pixel_origin`` when it declares one, else ``option`` (``auto``: corner)."""
    info = data.get("info") if isinstance(data.get("info"), dict) else {}
    declared = info.get("pixel_origin")
    if declared not in ("corner", "center"):
        return "corner" if option == "auto" else option
    if option not in ("auto", declared):
        log.warning("%s: the file declares info.pixel_origin=%r; using it instead of pixel_origin=%r",
                    path.name, declared, option)
    return declared


def _object_name(identity: str, categories: dict) -> str:
    category_id, _, rest = identity.partition("/")
    for key, category in categories.items():
        if str(key) == category_id and category.get("name"):
            return category["name"] + (f"/{rest}" if rest else "")
    return identity


def _as_list(value) -> list:
    if isinstance(value, str):
        return [v for v in value.split(",") if v]
    return list(value) if isinstance(value, (list, tuple, set)) else [value]


def _find_json(path: Path) -> Path:
    if path.is_file():
        return path
    if path.is_dir():
        for name in ("annotations.json", "person_keypoints_default.json"):
            if (path / name).is_file():
                return path / name
        found = sorted(path.glob("*.json")) or sorted(path.glob("annotations/*.json"))
        if len(found) == 1:
            return found[0]
        if found:
            raise COCOFormatError(f"{path}: several JSON files ({', '.join(p.name for p in found)}); pass one")
        raise FileNotFoundError(f"{path}: no COCO keypoints JSON file in this folder")
    raise FileNotFoundError(f"COCO keypoints file not found: {path}")


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise COCOFormatError(f"{path}: malformed JSON ({err})") from err
    if not isinstance(data, dict):
        raise COCOFormatError(f"{path}: expected a JSON object with 'images' and 'annotations'")
    for key in ("images", "annotations"):
        if not isinstance(data.get(key), list):
            raise COCOFormatError(f"{path}: missing list {key!r} (is this a COCO keypoints export?)")
    return data
