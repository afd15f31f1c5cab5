"""The keypoint benchmark output: many scenes x a few random views, with mesh keypoints in COCO
keypoints JSON (``cyclecorr sim benchmark``)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cyclecorr.data import sim_layout
from cyclecorr.sim.assets import ObjectAsset, load_obj
from cyclecorr.sim.keypoints import OUTSIDE, boundary_distance, keypoint_names, mesh_keypoints, visibility
from cyclecorr.sim.render import Camera, project
from cyclecorr.sim.scene import TabletopSim, quat_to_matrix
from cyclecorr.sim.writers.output import contact_sheet, object_assets, progress_bar, save_mask, save_png

BENCHMARK_CONF = {"place_radius": 0.15, "camera_elevation": (20.0, 80.0), "num_distractors": (1, 3)}


class KeypointBank:
    """Keypoints of each asset (mesh frame, scaled), computed once and cached."""

    def __init__(self, num: int, object_scale: float = 1.0):
        self.num, self.object_scale = num, object_scale
        self._cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, asset: ObjectAsset) -> tuple[np.ndarray, np.ndarray]:
        if asset.name not in self._cache:
            v, f = load_obj(asset.mesh)
            v = v * np.asarray(asset.scale) * self.object_scale
            self._cache[asset.name] = mesh_keypoints(v, f, self.num, seed=asset.seed)
        return self._cache[asset.name]


def annotate_view(sim: TabletopSim, camera: Camera, frame: dict, bank: KeypointBank) -> list[dict]:
    """Keypoint annotations of every placed object in one rendered view (pixel-centre coordinates).

    Each item: ``category`` (asset index), ``instance_id``, ``keypoints (K, 3)`` x, y, v,
    ``boundary_distance (K,)``, ``bbox`` [x0, y0, w, h] (pixel extents), ``area`` (mask pixels).
    """
    anns = []
    for inst in sim.instances:
        if not inst.visible:
            continue
        local, _ = bank(inst.asset)
        world = local @ quat_to_matrix(inst.quaternion).T + inst.position
        uv, z = project(world, camera)
        v = visibility(uv, z, frame["depth"], frame["instance"], inst.instance_id)
        mask = frame["instance"] == inst.instance_id
        area = int(mask.sum())
        if area == 0 and not (v > OUTSIDE).any():
            continue
        if area:
            rows, cols = np.nonzero(mask)
            bbox = [cols.min() - 0.5, rows.min() - 0.5, cols.max() - cols.min() + 1.0, rows.max() - rows.min() + 1.0]
        else:  # fully hidden: box of the projected keypoints inside the image
            q = uv[v > OUTSIDE]
            bbox = [q[:, 0].min(), q[:, 1].min(), np.ptp(q[:, 0]), np.ptp(q[:, 1])]
        kps = np.concatenate([uv, v[:, None]], 1)
        kps[v == OUTSIDE, :2] = 0.0  # COCO: unlabelled points carry x = y = 0
        anns.append(
            {
                "asset": inst.asset,
                "instance_id": inst.instance_id,
                "keypoints": kps,
                "boundary_distance": boundary_distance(uv, mask),
                "depth": z,
                "bbox": [float(b) for b in bbox],
                "area": area,
                "T_world_object": inst.T_wo,
            }
        )
    return anns


CORNER_SHIFT = 0.5  # pixel-centre coordinates (internal) + 0.5 = COCO's corner-origin coordinates


def to_corner_origin(keypoints: np.ndarray) -> np.ndarray:
    """``(K, 3)`` x, y, v in pixel-centre coordinates -> COCO corner-origin coordinates: labelled
    points (``v > 0``) move by +0.5; unlabelled ones keep COCO's ``x = y = 0``."""
    out = np.array(keypoints, dtype=np.float64, copy=True)
    labelled = out[:, 2] > 0
    out[labelled, :2] += CORNER_SHIFT
    return out


def _draw_keypoints(rgb: np.ndarray, anns: list[dict]) -> np.ndarray:
    import cv2

    img = rgb.copy()
    for ann in anns:
        for x, y, v in ann["keypoints"]:
            if v == 2:
                cv2.circle(img, (round(x), round(y)), 2, (0, 255, 0), -1)
            elif v == 1:
                cv2.circle(img, (round(x), round(y)), 2, (255, 0, 0), 1)
    return img

def generate_benchmark(
    out: str | Path,
    scenes: int,
    views: int = 3,
    seed: int = 0,
    assets: list[ObjectAsset] | None = None,
    scene_conf: dict | None = None,
    num_keypoints: int = 10,
    write_masks: bool = True,
    progress: bool = True,
    stream: int | None = None,
) -> dict:
    """Many scenes x a few random views, with mesh keypoints in COCO keypoints JSON.

    Writes ``out/images/scene-SSSS-view-VV.png``, ``out/masks/...png`` (16-bit instance ids),
    ``out/annotations.json`` and ``out/contact_sheet.png`` (green: visible, red: occluded).
    Coordinates in the JSON follow the COCO convention (``info.pixel_origin = "corner"``): ``(0, 0)``
    is the top-left *corner* of the top-left pixel, whose centre is ``(0.5, 0.5)``, as annotation
    tools write them; ``cyclecorr.eval.datasets.coco`` subtracts 0.5 on reading. (Files written
    before carry ``info.pixel_origin = "center"`` and are still read correctly.) The identity of an object across images is its
    category (each object appears at most once per scene), so cross-scene pairs are object-pose
    changes and same-scene pairs are viewpoint changes. ``stream`` (optional) gives the scenes a
    random stream of their own, so a benchmark written beside a training set of the same seed
    never repeats its scenes.
    """
    if scenes < 1 or views < 1:
        raise ValueError(f"need at least one scene and one view, got scenes={scenes}, views={views}")
    out = Path(out)
    (out / sim_layout.IMAGES).mkdir(parents=True, exist_ok=True)
    if write_masks:
        (out / sim_layout.MASKS).mkdir(exist_ok=True)
    assets = object_assets(assets)
    conf = {**BENCHMARK_CONF, **(scene_conf or {})}
    with TabletopSim(assets, conf) as sim, progress_bar(progress) as bar:
        bank = KeypointBank(num_keypoints, sim.conf["object_scale"])
        written = _write_views(sim, bank, assets, out, scenes, views, seed, stream, write_masks, bar)
        categories = _categories(assets, bank, num_keypoints, sim.conf["object_scale"])
    (out / sim_layout.ANNOTATIONS).write_text(json.dumps(_coco(seed, written, categories)))
    contact = contact_sheet(written.sheet, out / "contact_sheet.png")
    counts = written.counts
    return {
        "mode": "benchmark",
        "images": len(written.images),
        "annotations": len(written.annotations),
        "keypoints_visible": int(counts[2]),
        "keypoints_occluded": int(counts[1]),
        "keypoints_outside": int(counts[0]),
        "annotations_file": str(out / sim_layout.ANNOTATIONS),
        "contact_sheet": str(contact),
    }


@dataclass
class _Written:
    """What :func:`_write_views` gathered: COCO images and annotations, the contact sheet's
    images, and the keypoint counts by visibility (0 outside, 1 occluded, 2 visible)."""

    images: list[dict] = field(default_factory=list)
    annotations: list[dict] = field(default_factory=list)
    sheet: list[np.ndarray] = field(default_factory=list)
    counts: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.int64))


def _write_views(sim: TabletopSim, bank: KeypointBank, assets: list[ObjectAsset], out: Path, scenes: int,
                 views: int, seed: int, stream: int | None, write_masks: bool, bar) -> _Written:
    """Render ``views`` random views of each of ``scenes`` new scenes (a random subset of the
    objects each), write their images (and masks) and gather their COCO entries."""
    written = _Written()
    index = {a.name: k + 1 for k, a in enumerate(assets)}
    task = bar.add_task("sim benchmark", total=scenes * views)
    hi = sim.conf["num_objects"][1]
    for s in range(scenes):
        rng = np.random.default_rng([seed, s] if stream is None else [seed, stream, s])
        subset = np.sort(rng.choice(len(assets), size=min(hi, len(assets)), replace=False)).tolist()
        sim.new_scene(rng, objects=subset)
        for vi in range(views):
            cam = sim.random_camera(rng)
            frame = sim.render(cam)
            name = sim_layout.benchmark_image_name(s, vi)
            save_png(out / sim_layout.IMAGES / name, frame["rgb"])
            if write_masks:
                save_mask(out / sim_layout.MASKS / name, frame["instance"])
            image_id = len(written.images) + 1
            written.images.append(_image_entry(image_id, name, s, vi, cam, write_masks))
            anns = annotate_view(sim, cam, frame, bank)
            for ann in anns:
                kps = to_corner_origin(ann["keypoints"])
                written.counts += np.bincount(kps[:, 2].astype(int), minlength=3)
                written.annotations.append(
                    _annotation_entry(ann, kps, len(written.annotations) + 1, image_id, index[ann["asset"].name]))
            if len(written.sheet) < 16:
                written.sheet.append(_draw_keypoints(frame["rgb"], anns))
            bar.advance(task)
    return written


def _image_entry(image_id: int, name: str, scene: int, view: int, cam: Camera, write_masks: bool) -> dict:
    """The COCO ``images`` entry of one view: file, size, scene and view, mask file, camera."""
    return {
        "id": image_id,
        "file_name": f"{sim_layout.IMAGES}/{name}",
        "width": cam.width,
        "height": cam.height,
        "scene_id": scene,
        "view_id": view,
        **({sim_layout.MASK_FILE: f"{sim_layout.MASKS}/{name}"} if write_masks else {}),
        "K": cam.K.tolist(),
        "T_world_camera": cam.T_wc.tolist(),
    }


def _annotation_entry(ann: dict, kps: np.ndarray, ann_id: int, image_id: int, category_id: int) -> dict:
    """The COCO ``annotations`` entry of one object in one view (:func:`annotate_view`'s ``ann``),
    ``kps`` its keypoints in corner-origin coordinates (:func:`to_corner_origin`)."""
    bd = ann["boundary_distance"]
    return {
        "id": ann_id,
        "image_id": image_id,
        "category_id": category_id,
        "keypoints": [round(float(x), 3) for x in kps.reshape(-1)],
        "num_keypoints": int((kps[:, 2] > 0).sum()),
        "bbox": [round(b + CORNER_SHIFT * (i < 2), 3) for i, b in enumerate(ann["bbox"])],
        "area": ann["area"],
        "iscrowd": 0,
        sim_layout.MASK_VALUE: ann["instance_id"],
        "boundary_distance": [None if np.isnan(d) else round(float(d), 2) for d in bd],
        "keypoints_depth": [round(float(d), 5) for d in ann["depth"]],
        "T_world_object": ann["T_world_object"].tolist(),
    }


def _categories(assets: list[ObjectAsset], bank: KeypointBank, num_keypoints: int, object_scale: float) -> list[dict]:
    """The COCO ``categories``: one per asset, with its keypoints on the mesh and where it came from."""
    categories = []
    for k, asset in enumerate(assets):
        local, boundary = bank(asset)
        categories.append(
            {
                "id": k + 1,
                "name": asset.name,
                "supercategory": "object",
                "keypoints": keypoint_names(num_keypoints),
                "skeleton": [],
                "keypoints_3d": np.round(local, 6).tolist(),
                "keypoint_is_boundary": boundary.tolist(),
                "mesh": str(asset.mesh),
                "mesh_scale": [float(x) * object_scale for x in asset.scale],
                "source": asset.source,
                "licence": asset.licence,
            }
        )
    return categories


def _coco(seed: int, written: _Written, categories: list[dict]) -> dict:
    """The whole ``annotations.json`` document, with its coordinate and pose conventions in ``info``."""
    return {
        "info": {
            "description": "cyclecorr sim benchmark",
            "seed": seed,
            "pixel_origin": "corner",
            "coordinates": "x, y in pixels, COCO convention: (0, 0) = top-left corner of the top-left pixel, "
            "(0.5, 0.5) its centre; bbox [x0, y0, w, h] covers pixel extents; v: 2 visible, 1 occluded, "
            "0 outside the image (x = y = 0)",
            "poses": "T_world_camera camera-to-world (OpenCV axes), T_world_object object-to-world, metres",
        },
        "images": written.images,
        "annotations": written.annotations,
        "categories": categories,
    }
