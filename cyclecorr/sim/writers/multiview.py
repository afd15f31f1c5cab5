"""The multi-view RGB-D output: static scenes seen from many cameras, in the 7-Scenes layout
(``cyclecorr sim multiview``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cyclecorr.data import sim_layout
from cyclecorr.sim.assets import ObjectAsset
from cyclecorr.sim.render import Camera, look_at
from cyclecorr.sim.scene import TabletopSim
from cyclecorr.sim.writers.output import contact_sheet, object_assets, progress_bar, save_mask

MULTIVIEW_CONF: dict = {}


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
    with TabletopSim(object_assets(assets), conf) as sim, progress_bar(progress) as bar:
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
                save_mask(folder / sim_layout.mask_name(i), frame["instance"])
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
