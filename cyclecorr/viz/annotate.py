"""Keypoint annotation with proposals from a model (``cyclecorr annotate``).

A session labels named points on a few frames of a recording and writes COCO keypoints (the file
``cyclecorr evaluate --format coco``, ``cyclecorr train --val-keypoints`` and ``cyclecorr grasp``
read):

* **Frames.** ``choose_frames``: each image's global descriptor (the mean of its stride-8 unit
  descriptors, L2-normalised) and farthest-point selection by cosine distance, starting from the
  first image of the recording; the chosen frames are annotated in recording order.
* **Proposals.** A point labelled visible on one frame is proposed on every other frame where its
  descriptor matches best (``cyclecorr.api.match_queries``: the argmax of the cosine heatmap over
  the full-resolution descriptor image, all points of a frame in one batched call), with the
  match's cosine similarity and the spread of its matching distribution as confidence. A point's
  query is the mean (L2-normalised) of its descriptors on every other frame where it is labelled
  visible, so each correction improves the next proposals (``reference="first"``: the descriptor
  on the first such frame only).
  Every frame is described once, when the session starts.
* **File.** COCO keypoints, corner pixel origin (``info.pixel_origin = "corner"``: the pixel centre
  of the top-left pixel is (0.5, 0.5)), visibility 2 (visible) or 0 (not visible or not labelled),
  one category per object (a session started here: one category ``object`` whose keypoints are the
  names). What COCO cannot say (a point marked *not visible* versus one not labelled yet, the frame
  being worked on) is kept in ``info.cyclecorr_annotate``, which other readers ignore. A COCO
  keypoints file from CVAT or Label Studio opens for correction: its images are the frames, its
  categories' keypoint names the points; ``v = 1`` (labelled, occluded) opens as not visible and
  is written back as 0; other fields of its images, annotations and categories are kept.

Coordinates inside this module are pixel centres (``docs/conventions.md``), in the original image's
pixels; the model sees each frame scaled so that its longer side is at most ``max_side``.
"""

from __future__ import annotations

import copy
import json
import os
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from cyclecorr.api import DescriptorModel, match_queries, reference_descriptors
from cyclecorr.viz.viewer import _png_bytes, image_response

INFO_KEY = "cyclecorr_annotate"
DEFAULT_CATEGORY = "object"


# -- frames ------------------------------------------------------------------------------------
def _scaled(image: np.ndarray, max_side: int | None) -> tuple[np.ndarray, float]:
    """``image`` scaled so its longer side is at most ``max_side``, and the scale factor."""
    h, w = image.shape[:2]
    if not max_side or max(h, w) <= max_side:
        return image, 1.0
    s = max_side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return np.asarray(Image.fromarray(image).resize(size, Image.BILINEAR)), size[0] / w


@torch.no_grad()
def global_descriptors(model: DescriptorModel, images: Sequence[np.ndarray], max_side: int = 160) -> torch.Tensor:
    """``(F, D)`` one unit vector per image: its stride-8 descriptors mean-pooled, L2-normalised."""
    out = []
    for img in images:
        small, _ = _scaled(np.asarray(img), max_side)
        coarse, _ = model.describe_coarse_with_size(small)
        out.append(F.normalize(coarse.mean(dim=(2, 3)), dim=1)[0].cpu())
    return torch.stack(out)


def choose_frames(descriptors: torch.Tensor, count: int) -> list[int]:
    """``count`` indices of mutually different images, sorted: farthest-point selection by cosine
    distance of the global descriptors ``(F, D)``, starting from image 0 (ties: the earlier image)."""
    total = descriptors.shape[0]
    if not 1 <= count <= total:
        raise ValueError(f"cannot choose {count} frames from {total} images")
    d = F.normalize(descriptors.double(), dim=1)
    chosen = [0]
    distance = 1.0 - d @ d[0]
    distance[0] = -np.inf
    while len(chosen) < count:
        i = int(torch.argmax(distance))  # argmax returns the first of equal values
        chosen.append(i)
        distance = torch.minimum(distance, 1.0 - d @ d[i])
        distance[chosen] = -np.inf
    return sorted(chosen)


def parse_names(text: str | None) -> list[str]:
    """``--names a,b,c``: names without blanks around them, none empty, none repeated."""
    if text is None:
        return []
    names = [n.strip() for n in text.split(",")]
    if not any(names):
        raise ValueError(f"--names {text!r}: give point names separated by commas, e.g. --names handle,rim,base")
    if any(not n for n in names):
        raise ValueError(f"--names {text!r}: an empty name (two commas in a row, or a comma at an end)")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"--names {text!r}: {', '.join(repeated)} given more than once; each point needs its own name")
    return names


def match_frame_names(wanted: Sequence[str], images: Sequence[Path], source: str) -> list[int]:
    """Indices into ``images`` of the frames named in ``wanted`` (paths or file names)."""
    by_path = {p.resolve(): i for i, p in enumerate(images)}
    by_name: dict[str, list[int]] = {}
    for i, p in enumerate(images):
        by_name.setdefault(p.name, []).append(i)
    out = []
    for name in wanted:
        index = by_path.get(Path(name).resolve())
        if index is None:
            hits = by_name.get(Path(name).name, [])
            if len(hits) > 1:
                raise ValueError(f"{source}: {name!r} names {len(hits)} images ({images[hits[0]]}, ...); give its path")
            if not hits:
                raise ValueError(f"{source}: {name!r} is not one of the images given")
            index = hits[0]
        if index in out:
            raise ValueError(f"{source}: {name!r} is named twice")
        out.append(index)
    return out


# -- the labels file ---------------------------------------------------------------------------
def read_labels(path: str | Path) -> dict | None:
    """The COCO keypoints JSON at ``path``, checked enough to annotate on; None when the file does
    not exist or is empty. ``ValueError`` naming the file for anything else."""
    path = Path(path)
    if not path.exists() or (path.is_file() and path.stat().st_size == 0):
        return None
    if path.is_dir():
        raise ValueError(f"--out {path}: is a folder; give a .json file name")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"--out {path}: not a readable labels file (malformed JSON: {err}); "
                         "fix it, or give another --out") from None
    problem = _coco_problem(data)
    if problem:
        raise ValueError(f"--out {path}: not a COCO keypoints file ({problem}); fix it, or give another --out")
    return data


def _coco_problem(data: Any) -> str | None:
    if not isinstance(data, dict):
        return "expected a JSON object"
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            return f"missing list {key!r}"
    ids = set()
    for i, entry in enumerate(data["images"]):
        if not isinstance(entry, dict) or "id" not in entry or "file_name" not in entry:
            return f"images[{i}] needs 'id' and 'file_name'"
        ids.add(entry["id"])
    categories = {}
    for i, c in enumerate(data["categories"]):
        if not isinstance(c, dict) or "id" not in c or not isinstance(c.get("keypoints"), list):
            return f"categories[{i}] needs 'id' and a 'keypoints' list of names"
        categories[c["id"]] = c
    for i, ann in enumerate(data["annotations"]):
        if not isinstance(ann, dict) or ann.get("image_id") not in ids or ann.get("category_id") not in categories:
            return f"annotations[{i}] needs an 'image_id' of images and a 'category_id' of categories"
        kps = ann.get("keypoints")
        k = len(categories[ann["category_id"]]["keypoints"])
        if not isinstance(kps, list) or len(kps) != 3 * k or not all(isinstance(v, (int, float)) for v in kps):
            return f"annotations[{i}]: 'keypoints' must be {k} x (x, y, v) numbers"
    info = data.get("info")
    if isinstance(info, dict) and info.get("pixel_origin", "corner") != "corner":
        return f"info.pixel_origin is {info['pixel_origin']!r}; annotate writes and reads the corner origin"
    return None


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (``cyclecorr.files.atomic_write_text``)."""
    from cyclecorr.files import atomic_write_text

    atomic_write_text(path, text)


# -- the session -------------------------------------------------------------------------------
class AnnotationSession:
    """Frames, named points, labels, proposals, undo and the autosaved COCO file.

    ``labels[f][j]`` is ``None`` (not labelled yet) or ``[x, y, v]`` (pixel centres of frame f's
    original image, ``v`` 2 visible or 0 not visible).
    """

    def __init__(self, model: DescriptorModel, frames: Sequence[Path], out: str | Path,
                 names: Sequence[str] = (), data: dict | None = None, max_side: int | None = 640,
                 temperature: float | None = None, reference: str = "mean"):
        if reference not in ("first", "mean"):
            raise ValueError(f"reference must be 'first' or 'mean', got {reference!r}")
        # None: the temperature the model was trained with (its file's, 0.03 for older files)
        temperature = model.temperature if temperature is None else temperature
        self.model, self.out, self.temperature, self.reference = model, Path(out), temperature, reference
        self.frames = [Path(p) for p in frames]
        from cyclecorr.data.images import load_image

        self.images = [load_image(p) for p in self.frames]
        for p, img in zip(self.frames, self.images):
            if min(img.shape[:2]) < model.stride:
                raise ValueError(f"{p}: {img.shape[1]}x{img.shape[0]} pixels is smaller than one descriptor cell")
        self.pngs = [_png_bytes(img) for img in self.images]
        self.coarse, self.scale = [], []
        for img in self.images:  # each frame described once
            small, s = _scaled(img, max_side)
            self.coarse.append(model.describe_coarse_with_size(small)[0])
            self.scale.append((s, small.shape[:2]))
        self.lock = threading.RLock()
        self.history: list[tuple[list, int, list]] = []
        self.current = 0
        self._load(data, list(names))
        self.save()

    # -- file <-> state --------------------------------------------------------------------------
    def _load(self, data: dict | None, names: list[str]) -> None:
        self.top: dict[str, Any] = {}
        self.image_entries: list[dict] = []
        self.extras: dict[tuple[int, Any], dict] = {}
        self.identity: dict[Any, dict] = {}  # category -> the track / instance id its annotations carry
        if data is None:
            self.categories = [{"id": 1, "name": DEFAULT_CATEGORY, "supercategory": DEFAULT_CATEGORY,
                                "keypoints": list(names), "skeleton": []}]
            self.points = [(1, k) for k in range(len(names))]
            self.labels = [[None] * len(self.points) for _ in self.frames]
            for f, p in enumerate(self.frames):
                self.image_entries.append({"id": f + 1, "file_name": self._file_name(p)})
            return
        self.top = {k: v for k, v in data.items() if k not in ("images", "annotations", "categories")}
        self.categories = copy.deepcopy(data["categories"])
        self.points = [(c["id"], k) for c in self.categories for k in range(len(c["keypoints"]))]
        if names and names != self.names:
            raise ValueError(f"--names {','.join(names)}: {self.out} holds the points {', '.join(self.names)}; "
                             "leave --names out to continue it")
        self.image_entries = [dict(e) for e in data["images"]]
        row = {e["id"]: f for f, e in enumerate(self.image_entries)}
        column = {pt: j for j, pt in enumerate(self.points)}
        self.labels = [[None] * len(self.points) for _ in self.frames]
        info = data.get("info") if isinstance(data.get("info"), dict) else {}
        own = info.get(INFO_KEY) if isinstance(info.get(INFO_KEY), dict) else {}
        hidden = {tuple(h) for h in own.get("hidden", []) if isinstance(h, list) and len(h) == 2}
        for ann in data["annotations"]:
            f = row[ann["image_id"]]
            if (f, ann["category_id"]) in self.extras:
                raise ValueError(f"--out {self.out}: image {self.image_entries[f]['file_name']} has several annotations "
                                 f"of category {ann['category_id']}; annotate labels one object per category")
            self.extras[(f, ann["category_id"])] = {k: v for k, v in ann.items() if k not in ("keypoints",)}
            self.identity.setdefault(ann["category_id"], _identity_fields(ann))
            kps = np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
            for k, (x, y, v) in enumerate(kps):
                j = column[(ann["category_id"], k)]
                if v > 1:
                    self.labels[f][j] = [float(x) - 0.5, float(y) - 0.5, 2]
                elif v == 1 or (f, j) in hidden:
                    self.labels[f][j] = [float(x) - 0.5, float(y) - 0.5, 0]
        current = own.get("current", 0)
        self.current = current if isinstance(current, int) and 0 <= current < len(self.frames) else 0

    def _file_name(self, path: Path) -> str:
        try:
            return os.path.relpath(path.resolve(), self.out.resolve().parent)
        except ValueError:  # another drive (Windows)
            return str(path.resolve())

    @property
    def names(self) -> list[str]:
        single = len(self.categories) == 1
        by_id = {c["id"]: c for c in self.categories}
        return [by_id[c]["keypoints"][k] if single else f"{by_id[c].get('name', c)}/{by_id[c]['keypoints'][k]}"
                for c, k in self.points]

    def to_coco(self) -> dict[str, Any]:
        info = dict(self.top.get("info") or {}) if isinstance(self.top.get("info"), dict) else {}
        info.setdefault("description", "keypoints labelled with cyclecorr annotate")
        info["pixel_origin"] = "corner"
        info[INFO_KEY] = {"version": 1, "current": self.current,
                          "hidden": [[f, j] for f, row in enumerate(self.labels) for j, lab in enumerate(row)
                                     if lab is not None and lab[2] == 0]}
        images = []
        for f, entry in enumerate(self.image_entries):
            h, w = self.images[f].shape[:2]
            images.append({**entry, "width": w, "height": h})
        annotations, next_id = [], 1 + max([int(e.get("id", 0)) for e in self.extras.values()
                                            if isinstance(e.get("id"), int)] + [0])
        for f, entry in enumerate(self.image_entries):
            for c in self.categories:
                cols = [j for j, (cid, _) in enumerate(self.points) if cid == c["id"]]
                labs = [self.labels[f][j] for j in cols]
                if all(lab is None for lab in labs) and (f, c["id"]) not in self.extras:
                    continue
                kps, visible = [], []
                for lab in labs:
                    if lab is None or lab[2] == 0:
                        kps += [0.0, 0.0, 0]
                    else:
                        kps += [round(lab[0] + 0.5, 2), round(lab[1] + 0.5, 2), 2]
                        visible.append(lab[:2])
                ann = dict(self.extras.get((f, c["id"]), {}))
                if "id" not in ann:  # new: the same track id as the category's other annotations
                    ann = {"id": next_id, **copy.deepcopy(self.identity.get(c["id"], {}))}
                    next_id += 1
                    self.extras[(f, c["id"])] = dict(ann)
                ann.update({"image_id": entry["id"], "category_id": c["id"], "keypoints": kps,
                            "num_keypoints": len(visible), "iscrowd": ann.get("iscrowd", 0)})
                if not visible:
                    ann.pop("bbox", None)
                    ann.pop("area", None)
                else:
                    v = np.asarray(visible) + 0.5
                    x0, y0 = v.min(0)
                    bw, bh = v.max(0) - v.min(0)
                    ann["bbox"] = [round(float(x0), 2), round(float(y0), 2), round(float(bw), 2), round(float(bh), 2)]
                    ann["area"] = round(float(bw * bh), 2)
                annotations.append(ann)
        rest = {k: v for k, v in self.top.items() if k != "info"}
        return {"info": info, **rest, "images": images, "annotations": annotations, "categories": self.categories}

    def save(self) -> None:
        write_atomic(self.out, json.dumps(self.to_coco(), indent=1))

    # -- proposals -------------------------------------------------------------------------------
    def references_of(self, j: int, exclude: int | None = None) -> list[int]:
        """The frames (not ``exclude``) where point ``j`` is labelled visible, in frame order."""
        return [f for f, row in enumerate(self.labels) if f != exclude and row[j] is not None and row[j][2] > 0]

    def _to_model(self, f: int, xy: Sequence[float]) -> list[float]:
        s = self.scale[f][0]
        return [(xy[0] + 0.5) * s - 0.5, (xy[1] + 0.5) * s - 0.5]

    def _from_model(self, f: int, xy: Sequence[float]) -> list[float]:
        s = self.scale[f][0]
        h, w = self.images[f].shape[:2]
        return [float(min(max((xy[0] + 0.5) / s - 0.5, -0.5), w - 0.5)),
                float(min(max((xy[1] + 0.5) / s - 0.5, -0.5), h - 0.5))]

    @torch.no_grad()
    def proposals(self, f: int) -> dict[int, dict[str, float]]:
        """Point index -> ``{x, y, score, variance}`` for every point not labelled on frame ``f`` that
        is labelled visible on another frame: one batched match of all of them."""
        todo = [(j, self.references_of(j, exclude=f)) for j, lab in enumerate(self.labels[f]) if lab is None]
        todo = [(j, r) for j, r in todo if r]
        if not todo:
            return {}
        queries = []
        for j, refs in todo:
            found = []
            for r in refs:
                point = torch.tensor([[self._to_model(r, self.labels[r][j][:2])]], dtype=torch.float32)
                found.append(reference_descriptors(self.coarse[r], point, self.model.stride)[0, 0])
            queries.append(F.normalize(torch.stack(found).mean(0), dim=0) if self.reference == "mean" else found[0])
        q = torch.stack(queries)[None]
        best, variance, score = match_queries(q, self.coarse[f], self.scale[f][1], self.model.stride,
                                              self.temperature)
        s = self.scale[f][0]
        out = {}
        for n, (j, _) in enumerate(todo):
            x, y = self._from_model(f, best[0, n].tolist())
            out[j] = {"x": x, "y": y, "score": float(score[0, n]), "variance": float(variance[0, n]) / (s * s)}
        return out

    # -- actions ---------------------------------------------------------------------------------
    def _frame(self, value: Any) -> int:
        f = int(value)
        if not 0 <= f < len(self.frames):
            raise ValueError(f"no frame {value}")
        return f

    def _point(self, value: Any) -> int:
        j = int(value)
        if not 0 <= j < len(self.points):
            raise ValueError(f"no point {value}")
        return j

    def _remember(self) -> None:
        self.history.append((copy.deepcopy(self.labels), self.current, copy.deepcopy(self.categories)))
        del self.history[:-200]

    def act(self, action: dict[str, Any]) -> dict[str, Any]:
        """Apply one user action, save the file, return :meth:`state`.

        ``{"op": "place", "frame", "point", "x", "y"}`` (a click or a drag: visible there),
        ``{"op": "hide", "frame", "point"}`` (not visible), ``{"op": "accept", "frame"}`` (every
        proposal of the frame becomes a label, and the next frame opens), ``{"op": "undo"}``,
        ``{"op": "goto", "frame"}``, ``{"op": "names", "names": [...]}`` (adds points).
        """
        op = action.get("op")
        with self.lock:
            if op == "undo":
                if self.history:
                    self.labels, self.current, self.categories = self.history.pop()
                    self.points = [(c["id"], k) for c in self.categories for k in range(len(c["keypoints"]))]
            elif op == "goto":
                self.current = self._frame(action["frame"])
            elif op == "place":
                f, j = self._frame(action["frame"]), self._point(action["point"])
                h, w = self.images[f].shape[:2]
                x, y = float(action["x"]), float(action["y"])
                if not (np.isfinite(x) and np.isfinite(y)):
                    raise ValueError("x and y must be numbers")
                self._remember()
                self.labels[f][j] = [min(max(x, -0.5), w - 0.5), min(max(y, -0.5), h - 0.5), 2]
            elif op == "hide":
                f, j = self._frame(action["frame"]), self._point(action["point"])
                self._remember()
                old = self.labels[f][j]
                self.labels[f][j] = [old[0], old[1], 0] if old is not None else [0.0, 0.0, 0]
            elif op == "accept":
                f = self._frame(action["frame"])
                proposed = self.proposals(f)
                self._remember()
                for j, p in proposed.items():
                    self.labels[f][j] = [p["x"], p["y"], 2]
                self.current = min(f + 1, len(self.frames) - 1)
            elif op == "names":
                new = [str(n).strip() for n in action.get("names", [])]
                if any(not n for n in new) or len(set(new)) != len(new) or set(new) & set(self.names):
                    raise ValueError("names must be non-empty, different from each other and from the existing names")
                if not new:
                    raise ValueError("no names given")
                self._remember()
                category = self.categories[-1]
                for n in new:
                    category["keypoints"].append(n)
                    j = [i for i, (cid, _) in enumerate(self.points) if cid == category["id"]]
                    at = (j[-1] + 1) if j else len(self.points)
                    self.points.insert(at, (category["id"], len(category["keypoints"]) - 1))
                    for row in self.labels:
                        row.insert(at, None)
            else:
                raise ValueError(f"unknown action {op!r}")
            self.save()
            return self.state()

    def progress(self) -> str:
        done = sum(lab is not None for row in self.labels for lab in row)
        total = len(self.frames) * len(self.points)
        return f"frame {self.current + 1} of {len(self.frames)}, {done} of {total} points"

    def state(self) -> dict[str, Any]:
        with self.lock:
            f = self.current
            proposed = self.proposals(f)
            points = []
            for j, name in enumerate(self.names):
                lab = self.labels[f][j]
                if lab is not None:
                    points.append({"name": name, "x": lab[0], "y": lab[1],
                                   "status": "labelled" if lab[2] > 0 else "hidden"})
                elif j in proposed:
                    points.append({"name": name, "status": "proposed", **proposed[j]})
                else:
                    points.append({"name": name, "status": "none"})
            return {
                "frames": [{"name": p.name, "width": img.shape[1], "height": img.shape[0]}
                           for p, img in zip(self.frames, self.images)],
                "current": f, "points": points, "progress": self.progress(), "out": str(self.out),
                "can_undo": bool(self.history),
            }

    # -- the web app (cyclecorr.viz.viewer.make_server) ------------------------------------------
    def respond(self, method: str, path: str, query: dict[str, list[str]], body: bytes) -> tuple[int, bytes, str]:
        if method == "GET" and path == "/":
            return 200, PAGE.encode(), "text/html; charset=utf-8"
        if method == "GET" and path.startswith("/image/") and path.endswith(".png"):
            return image_response(self.pngs, path)
        if method == "GET" and path == "/state":
            return 200, json.dumps(self.state()).encode(), "application/json"
        if method == "POST" and path == "/action":
            try:
                action = json.loads(body or b"{}")
            except (json.JSONDecodeError, UnicodeDecodeError) as err:
                raise ValueError(f"the action is not JSON ({err})") from None
            if not isinstance(action, dict):
                raise ValueError("the action must be a JSON object")
            return 200, json.dumps(self.act(action)).encode(), "application/json"
        return 404, b"not found", "text/plain"


def _identity_fields(ann: dict) -> dict:
    """The object identity of a COCO annotation (``track_id`` / ``instance_id``, top level or in
    ``attributes``, as the COCO reader takes it), for new annotations of the same object."""
    from cyclecorr.eval.datasets.coco import IDENTITY_KEYS

    out: dict[str, Any] = {k: ann[k] for k in IDENTITY_KEYS if ann.get(k) is not None}
    attributes = ann.get("attributes") if isinstance(ann.get("attributes"), dict) else {}
    kept = {k: attributes[k] for k in IDENTITY_KEYS if attributes.get(k) is not None}
    if kept:
        out["attributes"] = kept
    return out


def frames_from_labels(data: dict, labels_path: Path, images: Sequence[Path]) -> list[Path]:
    """The frames of an existing labels file, each found among ``images``: by the path the COCO
    reader resolves its ``file_name`` to, else by file name."""
    from cyclecorr.eval.datasets.coco import labelled_images

    found = []
    by_path = {p.resolve(): p for p in images}
    for file_name, resolved in labelled_images(labels_path):
        path = by_path.get(resolved.resolve()) if resolved.exists() else None
        if path is None:
            index = match_frame_names([Path(file_name).name], list(images), f"--out {labels_path}")[0]
            path = images[index]
        found.append(path)
    if not found:
        raise ValueError(f"--out {labels_path}: holds no images; delete it, or give another --out")
    return found


def open_session(model: DescriptorModel, images: Sequence[Path], out: str | Path, frames: int | Sequence[str] = 8,
                 names: Sequence[str] = (), data: dict | None = None, max_side: int | None = 640,
                 log=print) -> AnnotationSession:
    """A session on ``images`` (a recording) writing ``out``: continued from ``data`` (the existing
    labels file, ``read_labels(out)``) when given, else on ``frames`` (a count: chosen by
    :func:`choose_frames`; or names of images)."""
    from cyclecorr.data.images import load_image

    out = Path(out)
    images = [Path(p) for p in images]
    if data is not None:
        chosen = frames_from_labels(data, out, images)
        log(f"continuing {out}: {len(chosen)} frames")
        return AnnotationSession(model, chosen, out, names, data, max_side)
    if isinstance(frames, int):
        if len(images) < frames:
            raise ValueError(f"IMAGES: {len(images)} image(s), fewer than the {frames} frames asked for (--frames)")
        g = global_descriptors(model, [load_image(p) for p in images])
        chosen = [images[i] for i in choose_frames(g, frames)]
        log(f"chose {frames} of {len(images)} images, different from each other: "
            + ", ".join(p.name for p in chosen))
    else:
        chosen = [images[i] for i in match_frame_names(list(frames), images, "--frames")]
        chosen = sorted(chosen, key=images.index)
    return AnnotationSession(model, chosen, out, names, None, max_side)


PAGE = r"""<!doctype html>
<html><head><meta charset="utf-8"><title>cyclecorr annotate</title>
<style>
body { font-family: sans-serif; margin: 12px; background: #222; color: #eee; }
#main { display: flex; gap: 16px; align-items: flex-start; }
#cell { position: relative; user-select: none; }
#frame { display: block; max-width: 800px; min-width: 320px; cursor: crosshair; }
.mark { position: absolute; width: 12px; height: 12px; margin: -8px 0 0 -8px; border: 2px solid; border-radius: 50%; cursor: move; }
.mark.labelled { border-color: lime; background: rgba(0,255,0,0.25); }
.mark.proposed { border-color: orange; border-style: dashed; }
.mark.selected { box-shadow: 0 0 0 3px white; }
.tag { position: absolute; font-size: 11px; color: #fff; text-shadow: 0 0 2px #000; pointer-events: none; }
#list div { padding: 2px 4px; cursor: pointer; font-size: 13px; }
#list div.selected { background: #555; }
.labelled { color: lime; } .proposed { color: orange; } .hidden { color: #999; } .none { color: #fff; }
#keys { font-size: 12px; color: #bbb; margin-top: 8px; }
button { margin: 2px; }
</style></head>
<body>
<div id="progress">loading</div>
<div id="hint"></div>
<div id="main">
 <div id="cell"><img id="frame" draggable="false"></div>
 <div>
  <div id="list"></div>
  <div id="namesbox">names: <input id="names" placeholder="handle, rim, base" size="24"> <button id="addnames">add</button></div>
  <div><button id="accept">accept all (A)</button><button id="hide">not visible (H)</button>
   <button id="undo">undo (U)</button><button id="prev">&larr; (P)</button><button id="next">&rarr; (N)</button></div>
  <div id="keys">Click the image: put the selected point there (the first one not labelled yet when none is
   selected). Drag a mark to correct it. Keys: <b>A</b> or <b>Enter</b> accept all proposals and open the next frame;
   <b>H</b> the selected point is not visible; <b>U</b> or <b>Ctrl+Z</b> undo; <b>N</b> / <b>&rarr;</b> next frame,
   <b>P</b> / <b>&larr;</b> previous frame; <b>1</b>-<b>9</b> select a point. Orange dashed: a proposal (its match
   score and spread in the list); green: labelled; grey in the list: not visible. Every change is saved.</div>
  <div id="saved" style="font-size:12px;color:#8c8"></div>
 </div>
</div>
<script>
let S = null, selected = null, drag = null;
const img = document.getElementById('frame'), cell = document.getElementById('cell');
async function post(action) {
  const r = await fetch('/action', {method: 'POST', headers: {'Content-Type': 'application/json'}, body: JSON.stringify(action)});
  const data = await r.json();
  if (!r.ok) { document.getElementById('hint').textContent = data.error || 'error'; return; }
  show(data);
}
async function load() { const r = await fetch('/state'); show(await r.json()); }
function scale() { return img.clientWidth / img.naturalWidth; }
function target() {
  if (selected !== null && S.points[selected]) return selected;
  const i = S.points.findIndex(p => p.status === 'none');
  return i >= 0 ? i : null;
}
function show(data) {
  const frameChanged = !S || S.current !== data.current;
  S = data;
  if (frameChanged) selected = null;
  const src = '/image/' + S.current + '.png';
  if (img.getAttribute('src') !== src) { img.onload = draw; img.setAttribute('src', src); } else draw();
  document.getElementById('progress').textContent = S.progress + '  (' + S.frames[S.current].name + ')';
  document.getElementById('saved').textContent = 'saved to ' + S.out.split('/').pop();
  const list = document.getElementById('list'); list.innerHTML = '';
  S.points.forEach((p, i) => {
    const d = document.createElement('div'); d.id = 'item' + i; d.className = p.status + (i === selected ? ' selected' : '');
    let text = (i + 1) + '. ' + p.name + ': ' + (p.status === 'none' ? 'click it' : p.status);
    if (p.status === 'proposed') text += ` (score ${p.score.toFixed(2)}, spread ${Math.sqrt(p.variance).toFixed(0)} px)`;
    d.textContent = text; d.onclick = () => { selected = i; show(S); };
    list.appendChild(d);
  });
  const t = target();
  document.getElementById('hint').textContent = S.points.length === 0 ? 'type the point names, then click them' :
    (t !== null ? 'click: ' + S.points[t].name : 'accept (A) or drag a mark to correct it');
  document.body.dataset.ready = '1';
}
function draw() {
  document.querySelectorAll('.mark, .tag').forEach(e => e.remove());
  const s = scale();
  S.points.forEach((p, i) => {
    if (p.status !== 'labelled' && p.status !== 'proposed') return;
    const m = document.createElement('div'); m.className = 'mark ' + p.status + (i === selected ? ' selected' : '');
    m.id = 'mark' + i; m.dataset.point = i;
    m.style.left = (p.x + 0.5) * s + 'px'; m.style.top = (p.y + 0.5) * s + 'px';
    m.addEventListener('mousedown', ev => { ev.preventDefault(); ev.stopPropagation(); drag = {point: i, el: m, moved: false}; });
    cell.appendChild(m);
    const tag = document.createElement('div'); tag.className = 'tag'; tag.textContent = p.name;
    tag.style.left = (p.x + 0.5) * s + 8 + 'px'; tag.style.top = (p.y + 0.5) * s - 6 + 'px'; cell.appendChild(tag);
  });
}
function pixel(ev) {
  const r = img.getBoundingClientRect(), k = img.naturalWidth / img.clientWidth;
  const x = Math.min(Math.max((ev.clientX - r.left) * k - 0.5, -0.5), img.naturalWidth - 0.5);
  const y = Math.min(Math.max((ev.clientY - r.top) * k - 0.5, -0.5), img.naturalHeight - 0.5);
  return [x, y];
}
document.addEventListener('mousemove', ev => {
  if (!drag) return;
  drag.moved = true;
  const r = img.getBoundingClientRect();
  drag.el.style.left = (ev.clientX - r.left) + 'px'; drag.el.style.top = (ev.clientY - r.top) + 'px';
});
document.addEventListener('mouseup', ev => {
  if (!drag) return;
  const d = drag; drag = null; selected = d.point;
  if (!d.moved) { show(S); return; }
  const [x, y] = pixel(ev);
  post({op: 'place', frame: S.current, point: d.point, x: x, y: y});
});
img.addEventListener('click', ev => {
  const t = target();
  if (t === null) return;
  const [x, y] = pixel(ev);
  selected = null;
  post({op: 'place', frame: S.current, point: t, x: x, y: y});
});
function hide() { const t = target(); if (t !== null) { selected = null; post({op: 'hide', frame: S.current, point: t}); } }
function accept() { post({op: 'accept', frame: S.current}); }
function undo() { post({op: 'undo'}); }
function go(d) { const f = S.current + d; if (f >= 0 && f < S.frames.length) post({op: 'goto', frame: f}); }
document.getElementById('accept').onclick = accept;
document.getElementById('hide').onclick = hide;
document.getElementById('undo').onclick = undo;
document.getElementById('prev').onclick = () => go(-1);
document.getElementById('next').onclick = () => go(1);
document.getElementById('addnames').onclick = () => {
  const names = document.getElementById('names').value.split(',').map(n => n.trim()).filter(n => n);
  if (names.length) { document.getElementById('names').value = ''; post({op: 'names', names: names}); }
};
document.addEventListener('keydown', ev => {
  if (ev.target.tagName === 'INPUT') { if (ev.key === 'Enter') document.getElementById('addnames').click(); return; }
  const k = ev.key.toLowerCase();
  if ((ev.ctrlKey || ev.metaKey) && k === 'z') { ev.preventDefault(); undo(); return; }
  if (ev.ctrlKey || ev.metaKey || ev.altKey) return;
  if (k === 'a' || k === 'enter') accept();
  else if (k === 'h') hide();
  else if (k === 'u') undo();
  else if (k === 'n' || k === 'arrowright') go(1);
  else if (k === 'p' || k === 'arrowleft') go(-1);
  else if (k >= '1' && k <= '9' && S.points[+k - 1]) { selected = +k - 1; show(S); }
  else return;
  ev.preventDefault();
});
window.addEventListener('resize', () => S && draw());
load();
</script></body></html>
"""

__all__ = ["AnnotationSession", "choose_frames", "frames_from_labels", "global_descriptors", "match_frame_names",
           "open_session", "parse_names", "read_labels", "write_atomic"]
