"""The three simulator outputs (unordered RGB, multi-view RGB-D, keypoint benchmark) and contact sheets.

Every generator takes a ``seed``; scene ``s`` draws from ``numpy.random.default_rng([seed, s, ...])``
so the same seed gives byte-identical files, and scene ``s`` does not depend on how many scenes
were asked for. Folder layouts are described in ``docs/sim.md``; the names of their files are those of
``cyclecorr.data.sim_layout``, where the readers of these folders find them too.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from cyclecorr.data import sim_layout
from cyclecorr.data.images import load_image, read_image_size, tile_images
from cyclecorr.sim.assets import ObjectAsset, builtin_assets, load_obj
from cyclecorr.sim.keypoints import OUTSIDE, VISIBLE, boundary_distance, keypoint_names, mesh_keypoints, visibility
from cyclecorr.sim.render import Camera, backproject, look_at, project
from cyclecorr.sim.scene import TabletopSim, quat_to_matrix

# Scene options per mode, on top of cyclecorr.sim.scene.default_conf.
UNORDERED_CONF: dict = {}
# Static background regime (docs/method.md, Pitfalls): fixed light and table, no walls, no distractors.
TOP_DOWN_CONF = {
    "num_distractors": (0, 0),
    "random_light": False,
    "walls": False,
    "place_radius": 0.18,
    "min_gap": 0.02,
}
SMALL_OBJECTS_CONF = {"num_objects": (1, 3), "object_scale": 0.7, "num_distractors": (0, 0)}
TOP_DOWN_HEIGHT = 0.7  # m above the table
MULTIVIEW_CONF: dict = {}
BENCHMARK_CONF = {"place_radius": 0.15, "camera_elevation": (20.0, 80.0), "num_distractors": (1, 3)}
# The paper's recording (generate_paper): one fixed top-down camera over 12 objects that are all on
# the table in every frame, shuffled between frames; at 0.55 m with a 60 degree field of view the
# image sees 0.64 m x 0.48 m of table, and objects at 1.3x cover about a third of it.
PAPER_NUM_OBJECTS = 12
PAPER_HEIGHT = 0.55
PAPER_BOX = (0.30, 0.225)  # m, placement rectangle: the visible table area, a little inside the borders
PAPER_TRAIN_CONF = {**TOP_DOWN_CONF, "all_objects": True, "object_scale": 1.3, "min_gap": 0.0, "place_box": PAPER_BOX}
PAPER_VAL = "val"  # generate_paper(val=N): labelled validation scenes, drawn like the test scenes
PAPER_VAL_STREAM = 3  # their random stream (the test scenes use 2): never a test scene
# Its test scenes differ in everything but the objects: table and wall textures, light, random subsets
# of the objects, distractors, overlapping placements (occlusion) and the camera (near top-down,
# other heights, any rotation about the vertical).
PAPER_TEST_CONF = {
    "num_objects": (4, 12),
    "num_distractors": (1, 4),
    "object_scale": 1.3,
    "place_box": PAPER_BOX,
    "min_gap": -0.02,
    "camera_distance": (0.45, 0.7),
    "camera_elevation": (60.0, 85.0),
    "target_jitter": 0.04,
    "shadow_prob": 0.3,
}


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), disable=not enabled
    )


def _assets(assets: list[ObjectAsset] | None) -> list[ObjectAsset]:
    assets = builtin_assets() if assets is None else assets
    if not assets:
        raise ValueError("no object assets: install pybullet (pybullet_data) or pass --objects DIR")
    return assets


def _save_png(path: Path, image: np.ndarray) -> None:
    Image.fromarray(image).save(path, compress_level=6)


def _save_mask(path: Path, instance: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), instance.astype(np.uint16)):
        raise OSError(f"{path}: cannot write mask image")


def contact_sheet(images: Iterable[np.ndarray], path: str | Path, cols: int = 4, max_images: int = 16) -> Path:
    """Tile up to ``max_images`` RGB images ``(H, W, 3)`` uint8 (same size) into one PNG."""
    sheet = tile_images(list(images)[:max_images], cols, gap=2)
    path = Path(path)
    _save_png(path, sheet)
    return path


def _jitter(T_wc: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    """Move the camera by ~``amount`` metres and turn it by ~``amount`` radians x 2."""
    if amount <= 0:
        return T_wc
    eye = T_wc[:3, 3] + rng.normal(0, amount, 3)
    target = T_wc[:3, 3] + T_wc[:3, 2] * 0.6 + rng.normal(0, amount, 3)
    return look_at(eye, target)


# -- unordered RGB ------------------------------------------------------------------------------
def unordered_frames(
    num: int,
    seed: int,
    assets: list[ObjectAsset],
    conf: dict,
    jitter: float = 0.0,
    top_down: bool = False,
    top_down_height: float = TOP_DOWN_HEIGHT,
) -> Iterator[tuple[int, Camera, dict, dict[int, np.ndarray]]]:
    """The frames of :func:`generate_unordered`, rendered: ``(i, camera, frame, poses)`` for
    ``i < num``; ``frame`` as :meth:`TabletopSim.render` returns it, ``poses`` the placed objects'
    ``instance_id -> T_world_object`` (4, 4). The one place that draws these frames, so a set can be
    rendered again exactly (its ground truth, :func:`write_paper_pairs`)."""
    with TabletopSim(assets, conf) as sim:
        rng = np.random.default_rng([seed, 0])
        sim.new_scene(rng)
        if top_down:
            camera = sim.camera(
                look_at(np.array([0.0, 0.0, top_down_height]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
            )
        else:
            camera = sim.random_camera(rng)
        for i in range(num):
            frng = np.random.default_rng([seed, 1, i])
            sim.rearrange(frng)
            cam = Camera(camera.K, _jitter(camera.T_wc, frng, jitter), camera.width, camera.height)
            poses = {inst.instance_id: inst.T_wo for inst in sim.instances if inst.visible}
            yield i, cam, sim.render(cam), poses


def generate_unordered(
    out: str | Path,
    num: int,
    seed: int = 0,
    assets: list[ObjectAsset] | None = None,
    scene_conf: dict | None = None,
    jitter: float = 0.0,
    top_down: bool = False,
    small_objects: bool = False,
    masks_dir: str | Path | None = None,
    progress: bool = True,
    top_down_height: float = TOP_DOWN_HEIGHT,
) -> dict:
    """One fixed camera (optionally jittered per frame), objects re-arranged every frame.

    Writes ``out/frame-NNNNNN.png`` (RGB only: this folder is a CCL training set). With
    ``top_down`` the static-background regime: a fixed top-down camera over a static table and
    light, 1-3 small objects. ``masks_dir`` (default for ``top_down``: ``<out>-masks`` beside
    ``out``) receives the true foreground masks ``frame-NNNNNN.png`` (255 = any object) for tests
    and benchmarks. A contact sheet goes beside the folder: ``<out>-contact.png``.
    """
    out = Path(out)
    if num < 1:
        raise ValueError(f"--num must be at least 1, got {num}")
    out.mkdir(parents=True, exist_ok=True)
    conf = {**UNORDERED_CONF, **(TOP_DOWN_CONF if top_down else {}), **(SMALL_OBJECTS_CONF if small_objects else {})}
    conf.update(scene_conf or {})
    if top_down and masks_dir is None:
        masks_dir = out.parent / f"{out.name}-masks"
    if masks_dir is not None:
        masks_dir = Path(masks_dir)
        masks_dir.mkdir(parents=True, exist_ok=True)
    sheet, fg_fraction = [], []
    with _progress(progress) as bar:
        task = bar.add_task("sim unordered" + (" (top-down)" if top_down else ""), total=num)
        for i, _, frame, _ in unordered_frames(num, seed, _assets(assets), conf, jitter, top_down, top_down_height):
            _save_png(out / sim_layout.unordered_frame_name(i), frame["rgb"])
            fg = frame["instance"] > 0
            fg_fraction.append(float(fg.mean()))
            if masks_dir is not None:
                _save_png(masks_dir / sim_layout.unordered_frame_name(i), (fg * 255).astype(np.uint8))
            if len(sheet) < 16:
                sheet.append(frame["rgb"])
            bar.advance(task)
    contact = contact_sheet(sheet, out.parent / f"{out.name}-contact.png")
    return {
        "mode": "unordered",
        "frames": num,
        "out": str(out),
        "masks": str(masks_dir) if masks_dir else None,
        "contact_sheet": str(contact),
        "mean_foreground_fraction": float(np.mean(fg_fraction)),
    }


# -- multi-view RGB-D -----------------------------------------------------------------------------
def orbit_cameras(sim: TabletopSim, rng: np.random.Generator, views: int) -> list[Camera]:
    """A smooth camera path around the table (consecutive frames are close, like a video)."""
    c = sim.conf
    t = np.linspace(0.0, 1.0, views)
    a0, sweep = rng.uniform(0, 2 * np.pi), rng.uniform(0.5, 1.0) * 2 * np.pi
    e_lo, e_hi = np.deg2rad(c["camera_elevation"])
    d_lo, d_hi = c["camera_distance"]
    ph = rng.uniform(0, 2 * np.pi, 3)
    elev = e_lo + (e_hi - e_lo) * (0.5 + 0.5 * np.sin(2 * np.pi * t + ph[0]))
    dist = d_lo + (d_hi - d_lo) * (0.5 + 0.5 * np.sin(2 * np.pi * 1.5 * t + ph[1]))
    azim = a0 + sweep * t
    tgt = c["target_jitter"] * np.stack([np.sin(2 * np.pi * t + ph[2]), np.cos(2 * np.pi * t + ph[2]), 0 * t], 1)
    eye = tgt + dist[:, None] * np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], 1)
    return [sim.camera(look_at(e, g)) for e, g in zip(eye, tgt, strict=True)]


def generate_multiview(
    out: str | Path,
    views: int,
    scenes: int = 1,
    seed: int = 0,
    assets: list[ObjectAsset] | None = None,
    scene_conf: dict | None = None,
    trajectory: str = "orbit",
    progress: bool = True,
) -> dict:
    """Static scenes seen from many cameras, in the 7-Scenes layout (one folder per scene).

    ``out/scene-SSS/``: ``frame-NNNNNN.color.png``, ``frame-NNNNNN.depth.png`` (16-bit mm, 0 =
    no surface), ``frame-NNNNNN.pose.txt`` (4x4 camera-to-world, metres, OpenCV axes),
    ``frame-NNNNNN.mask.png`` (16-bit instance ids: 0 background, 1.. objects, 1000+ distractors),
    ``camera-intrinsics.txt`` (3x3, pixel-centre convention), ``objects.json`` (object poses).
    ``trajectory``: ``orbit`` (smooth path: small motion between consecutive frames) or
    ``random`` (independent random views).
    """
    from cyclecorr.data.rgbd import write_rgbd_frame

    if trajectory not in ("orbit", "random"):
        raise ValueError(f"trajectory must be 'orbit' or 'random', got {trajectory!r}")
    if views < 1 or scenes < 1:
        raise ValueError(f"need at least one view and one scene, got views={views}, scenes={scenes}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    conf = {**MULTIVIEW_CONF, **(scene_conf or {})}
    sheet, folders = [], []
    with TabletopSim(_assets(assets), conf) as sim, _progress(progress) as bar:
        task = bar.add_task("sim multiview", total=views * scenes)
        for s in range(scenes):
            rng = np.random.default_rng([seed, s])
            sim.new_scene(rng)
            folder = out / sim_layout.scene_folder_name(s)
            folder.mkdir(exist_ok=True)
            if trajectory == "orbit":
                cams = orbit_cameras(sim, rng, views)
            else:
                cams = [sim.random_camera(rng) for _ in range(views)]
            for i, cam in enumerate(cams):
                frame = sim.render(cam)
                write_rgbd_frame(folder, i, frame["rgb"], frame["depth"], cam.T_wc, K=cam.K if i == 0 else None)
                _save_mask(folder / sim_layout.mask_name(i), frame["instance"])
                if i == 0 and len(sheet) < 16:
                    sheet.append(frame["rgb"])
                bar.advance(task)
            meta = {
                "objects": sim.object_poses(),
                "distractor_instance_ids": [sim_layout.FIRST_DISTRACTOR_ID + k for k in range(len(sim.distractor_bodies))],
                "width": sim.conf["width"],
                "height": sim.conf["height"],
                "K": sim.K.tolist(),
                "depth_scale": 1000.0,
                "conventions": "poses camera-to-world in metres, OpenCV camera axes (x right, y down, z forward); "
                "K in pixel-centre coordinates ((0, 0) = centre of the top-left pixel)",
                "seed": seed,
                "scene": s,
            }
            (folder / sim_layout.OBJECTS).write_text(json.dumps(meta, indent=1))
            folders.append(str(folder))
    contact = contact_sheet(sheet, out / "contact_sheet.png")
    return {"mode": "multiview", "scenes": folders, "views": views, "contact_sheet": str(contact)}


# -- keypoint benchmark ---------------------------------------------------------------------------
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
    assets = _assets(assets)
    conf = {**BENCHMARK_CONF, **(scene_conf or {})}
    images, annotations, sheet = [], [], []
    counts = np.zeros(3, dtype=np.int64)
    with TabletopSim(assets, conf) as sim, _progress(progress) as bar:
        bank = KeypointBank(num_keypoints, sim.conf["object_scale"])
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
                _save_png(out / sim_layout.IMAGES / name, frame["rgb"])
                if write_masks:
                    _save_mask(out / sim_layout.MASKS / name, frame["instance"])
                image_id = len(images) + 1
                images.append(
                    {
                        "id": image_id,
                        "file_name": f"{sim_layout.IMAGES}/{name}",
                        "width": cam.width,
                        "height": cam.height,
                        "scene_id": s,
                        "view_id": vi,
                        **({sim_layout.MASK_FILE: f"{sim_layout.MASKS}/{name}"} if write_masks else {}),
                        "K": cam.K.tolist(),
                        "T_world_camera": cam.T_wc.tolist(),
                    }
                )
                anns = annotate_view(sim, cam, frame, bank)
                for ann in anns:
                    kps, bd = to_corner_origin(ann["keypoints"]), ann["boundary_distance"]
                    counts += np.bincount(kps[:, 2].astype(int), minlength=3)
                    annotations.append(
                        {
                            "id": len(annotations) + 1,
                            "image_id": image_id,
                            "category_id": index[ann["asset"].name],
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
                    )
                if len(sheet) < 16:
                    sheet.append(_draw_keypoints(frame["rgb"], anns))
                bar.advance(task)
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
                    "mesh_scale": [float(x) * sim.conf["object_scale"] for x in asset.scale],
                    "source": asset.source,
                    "licence": asset.licence,
                }
            )
    coco = {
        "info": {
            "description": "cyclecorr sim benchmark",
            "seed": seed,
            "pixel_origin": "corner",
            "coordinates": "x, y in pixels, COCO convention: (0, 0) = top-left corner of the top-left pixel, "
            "(0.5, 0.5) its centre; bbox [x0, y0, w, h] covers pixel extents; v: 2 visible, 1 occluded, "
            "0 outside the image (x = y = 0)",
            "poses": "T_world_camera camera-to-world (OpenCV axes), T_world_object object-to-world, metres",
        },
        "images": images,
        "annotations": annotations,
        "categories": categories,
    }
    (out / sim_layout.ANNOTATIONS).write_text(json.dumps(coco))
    contact = contact_sheet(sheet, out / "contact_sheet.png")
    return {
        "mode": "benchmark",
        "images": len(images),
        "annotations": len(annotations),
        "keypoints_visible": int(counts[2]),
        "keypoints_occluded": int(counts[1]),
        "keypoints_outside": int(counts[0]),
        "annotations_file": str(out / sim_layout.ANNOTATIONS),
        "contact_sheet": str(contact),
    }


# -- the paper's regime -------------------------------------------------------------------------
def paper_assets(assets: list[ObjectAsset] | None = None, num: int = PAPER_NUM_OBJECTS) -> list[ObjectAsset]:
    """The first ``num`` objects of ``assets`` (default: the built-in ones), the flat tray last."""
    assets = _assets(assets)
    ordered = [a for a in assets if a.name != "tray"] + [a for a in assets if a.name == "tray"]
    if len(ordered) < num:
        raise ValueError(
            f"the paper mode needs {num} objects, found {len(ordered)} ({', '.join(a.name for a in ordered)}): "
            "install robosuite's meshes (pip install --no-deps robosuite==1.5.2) or add meshes with --objects DIR"
        )
    return ordered[:num]


def generate_paper(
    out: str | Path,
    num: int = 500,
    test: int = 80,
    seed: int = 0,
    assets: list[ObjectAsset] | None = None,
    scene_conf: dict | None = None,
    num_keypoints: int = 10,
    progress: bool = True,
    pairs: int = 0,
    pair_points: int = 500,
    val: int = 0,
) -> dict:
    """The paper's data regime: an unordered training set from one fixed top-down camera and a
    keypoint test set of other scenes.

    ``out/train/``: ``num`` frames; the 12 objects (:func:`paper_assets`) are all on the table in
    every frame, each at a new position and orientation; fixed table, light and camera.
    ``out/train-masks/`` the true foreground masks (for tests and benchmarks), ``out/train-contact.png``.
    ``out/test/``: ``test`` images in the benchmark layout (one view per scene, so every pair is a
    cross-scene pair), each a new scene (``PAPER_TEST_CONF``) with COCO keypoints, half near the
    object boundaries and half inside. ``out/paper.json`` records the counts. ``pairs > 0`` also
    writes ground-truth correspondences between training frames (:func:`write_paper_pairs`).
    ``val > 0`` also writes ``out/val/``: that many labelled validation scenes drawn like the test
    scenes from a random stream of their own (none of them is a test scene), for ``train
    --val-keypoints out/val/annotations.json``: a stand-in for a few annotated frames.
    """
    if num < 2 or test < 2:
        raise ValueError(f"need at least 2 training frames and 2 test images, got num={num}, test={test}")
    if val == 1 or val < 0:
        raise ValueError(f"val must be 0 (no validation scenes) or at least 2 (labelled pairs), got {val}")
    out = Path(out)
    objects = paper_assets(assets)
    size = {k: v for k, v in (scene_conf or {}).items() if k in ("width", "height", "hfov")}
    train = generate_unordered(
        out / "train", num, seed=seed, assets=objects, scene_conf={**PAPER_TRAIN_CONF, **(scene_conf or {})},
        top_down=True, masks_dir=out / "train-masks", progress=progress, top_down_height=PAPER_HEIGHT,
    )
    bench = generate_benchmark(
        out / "test", test, views=1, seed=seed, assets=objects, scene_conf={**PAPER_TEST_CONF, **size},
        num_keypoints=num_keypoints, progress=progress, stream=2,
    )
    if val:
        labelled = write_paper_val(out, val, seed=seed, assets=objects, scene_conf=size, num_keypoints=num_keypoints,
                                   progress=progress)
    summary = {
        "mode": "paper",
        "objects": [a.name for a in objects],
        "train": train["out"],
        "train_frames": num,
        "train_masks": train["masks"],
        "train_contact_sheet": train["contact_sheet"],
        "mean_foreground_fraction": train["mean_foreground_fraction"],
        "test": str(out / "test"),
        "test_images": bench["images"],
        "test_annotations": bench["annotations"],
        "test_keypoints_visible": bench["keypoints_visible"],
        "test_contact_sheet": bench["contact_sheet"],
        **({"val": str(out / PAPER_VAL), "val_images": labelled["images"], "val_annotations": labelled["annotations"]}
           if val else {}),
        "seed": seed,
        "train_scene": {k: v for k, v in {**PAPER_TRAIN_CONF, **(scene_conf or {})}.items()
                        if k in ("width", "height", "hfov")},
    }
    (out / "paper.json").write_text(json.dumps(summary, indent=1))
    if pairs > 0:
        summary["train_pairs"] = write_paper_pairs(out, pairs, pair_points, seed=seed, assets=assets,
                                                   progress=progress)["index"]
    return summary


def write_paper_val(
    out: str | Path,
    val: int,
    seed: int = 0,
    assets: list[ObjectAsset] | None = None,
    scene_conf: dict | None = None,
    num_keypoints: int = 10,
    progress: bool = True,
) -> dict:
    """``out/val/``: ``val`` labelled validation scenes for a paper-mode set (also on a set made
    before): drawn like its test scenes (``PAPER_TEST_CONF``; ``scene_conf`` may set ``height``,
    ``width`` and ``hfov``), one view each, with COCO keypoints, from the random stream
    ``PAPER_VAL_STREAM`` of ``seed``, so that none of them is a test scene. Returns
    :func:`generate_benchmark`'s summary."""
    if val < 2:
        raise ValueError(f"val must be at least 2 (labelled pairs), got {val}")
    size = {k: v for k, v in (scene_conf or {}).items() if k in ("width", "height", "hfov")}
    return generate_benchmark(Path(out) / PAPER_VAL, val, views=1, seed=seed, assets=paper_assets(assets),
                              scene_conf={**PAPER_TEST_CONF, **size}, num_keypoints=num_keypoints,
                              progress=progress, stream=PAPER_VAL_STREAM)


# -- ground truth between the paper-mode training frames ------------------------------------------
FrameGeometry = tuple[Camera, dict, dict[int, np.ndarray]]  # camera, frame (depth, instance), poses


def object_correspondences(a: FrameGeometry, b: FrameGeometry, num: int, rng: np.random.Generator) -> np.ndarray:
    """Pixels on the objects of frame A and where the same surface points are seen in frame B.

    ``a``, ``b``: ``(camera, frame, poses)`` of two renders of the same objects, ``frame`` with
    ``depth`` and ``instance`` (H, W) as :meth:`TabletopSim.render` gives them and ``poses``
    ``instance_id -> T_world_object``. A pixel's surface point moves with its object:
    ``x_B = T_B T_A^-1 x_A``; it is kept where B shows the same object at that depth (not hidden,
    inside the image). Returns ``(N, 4)`` ``x1 y1 x2 y2`` (pixel-centre convention), ``N <= num``,
    in random order.
    """
    cam_a, fa, pa = a
    cam_b, fb, pb = b
    rows, cols = np.nonzero((fa["instance"] > 0) & (fa["depth"] > 0))
    pick = rng.permutation(len(rows))[: 4 * num]  # more than needed: some points are hidden in B
    rows, cols = rows[pick], cols[pick]
    ids = fa["instance"][rows, cols]
    world = backproject(fa["depth"], cam_a)[rows, cols]
    uv_b = np.zeros((len(ids), 2))
    keep = np.zeros(len(ids), dtype=bool)
    for k in np.unique(ids):
        if int(k) not in pa or int(k) not in pb:
            continue
        sel = ids == k
        move = pb[int(k)] @ np.linalg.inv(pa[int(k)])
        uv, z = project(world[sel] @ move[:3, :3].T + move[:3, 3], cam_b)
        uv_b[sel] = uv
        keep[sel] = visibility(uv, z, fb["depth"], fb["instance"], int(k)) == VISIBLE
    xy_a = np.stack([cols, rows], 1).astype(np.float64)
    return np.concatenate([xy_a, uv_b], 1)[keep][:num]


def write_paper_pairs(
    out: str | Path,
    pairs: int = 1000,
    points: int = 500,
    seed: int = 0,
    assets: list[ObjectAsset] | None = None,
    progress: bool = True,
) -> dict:
    """Ground-truth correspondences between the training frames of a paper-mode set ``out``.

    The supervised reference of the paper's comparison: ``pairs`` random pairs of different frames,
    each with up to ``points`` pixels on the objects of the first frame and their true positions in
    the second (:func:`object_correspondences`). The frames are rendered again from ``seed`` (the
    one :func:`generate_paper` was given, with the same objects); each must equal its saved PNG, or
    this stops naming the file. Writes ``out/train-pairs/pairs.txt`` (a pair index of
    ``cyclecorr.data.pairs``: ``data.kind correspondences``), one ``NNNNNN.txt`` per pair and
    ``pairs.json`` (counts).
    """
    out = Path(out)
    train = out / "train"
    frames = sorted(train.glob("frame-*.png"))
    if len(frames) < 2:
        raise ValueError(f"{train}: a paper-mode training folder with at least 2 frames is needed, found {len(frames)}")
    if [f.name for f in frames] != [sim_layout.unordered_frame_name(i) for i in range(len(frames))]:
        raise ValueError(f"{train}: the frames must be frame-000000.png ... without gaps, as cyclecorr sim paper writes them")
    if pairs < 1 or points < 1:
        raise ValueError(f"pairs and points must be at least 1, got pairs={pairs}, points={points}")
    height, width = read_image_size(frames[0])
    info = out / "paper.json"  # the training scene's size and field of view (older sets: the frame size)
    scene = json.loads(info.read_text()).get("train_scene", {}) if info.is_file() else {}
    conf = {**PAPER_TRAIN_CONF, "height": height, "width": width, **scene}
    geometry: list[FrameGeometry] = []
    with _progress(progress) as bar:
        task = bar.add_task("sim paper pairs (rendering)", total=len(frames))
        for i, cam, frame, poses in unordered_frames(len(frames), seed, paper_assets(assets), conf, top_down=True,
                                                     top_down_height=PAPER_HEIGHT):
            saved = load_image(frames[i])
            if saved.shape != frame["rgb"].shape or not np.array_equal(saved, frame["rgb"]):
                raise ValueError(f"{frames[i]}: differs from the frame that seed {seed} renders; the ground truth needs "
                                 "the seed and the objects the set was made with")
            geometry.append((cam, {"depth": frame["depth"], "instance": frame["instance"].astype(np.uint8)}, poses))
            bar.advance(task)
    folder = out / "train-pairs"
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 3])
    index, counts = [], []
    for p in range(pairs):
        i, j = rng.choice(len(frames), 2, replace=False)
        corr = object_correspondences(geometry[i], geometry[j], points, rng)
        name = f"{p:06d}.txt"
        np.savetxt(folder / name, corr, fmt="%.2f", header="x1 y1 x2 y2 (pixel centres): ground truth from the object poses")
        index.append(f"../train/{frames[i].name} ../train/{frames[j].name} {name}")
        counts.append(len(corr))
    (folder / "pairs.txt").write_text("\n".join(index) + "\n")
    summary = {"pairs": pairs, "points": points, "seed": seed, "index": str(folder / "pairs.txt"),
               "mean_correspondences": float(np.mean(counts)), "min_correspondences": int(np.min(counts))}
    (folder / "pairs.json").write_text(json.dumps(summary, indent=1))
    return summary
