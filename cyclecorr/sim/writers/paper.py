"""The paper's data regime (``cyclecorr sim paper``): an unordered top-down training set, keypoint
test and validation scenes, and ground-truth correspondences between the training frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cyclecorr.data import sim_layout
from cyclecorr.data.images import load_image, read_image_size
from cyclecorr.sim.assets import ObjectAsset
from cyclecorr.sim.keypoints import VISIBLE, visibility
from cyclecorr.sim.render import Camera, backproject, project
from cyclecorr.sim.writers.benchmark import generate_benchmark
from cyclecorr.sim.writers.output import object_assets, progress_bar
from cyclecorr.sim.writers.unordered import TOP_DOWN_CONF, generate_unordered, unordered_frames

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



def paper_assets(assets: list[ObjectAsset] | None = None, num: int = PAPER_NUM_OBJECTS) -> list[ObjectAsset]:
    """The first ``num`` objects of ``assets`` (default: the built-in ones), the flat tray last."""
    assets = object_assets(assets)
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
    with progress_bar(progress) as bar:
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
