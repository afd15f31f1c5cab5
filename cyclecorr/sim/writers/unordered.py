"""The unordered RGB output: one fixed camera (optionally jittered), objects re-arranged every
frame; a CCL training set (``cyclecorr sim unordered``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cyclecorr.data import sim_layout
from cyclecorr.sim.assets import ObjectAsset
from cyclecorr.sim.render import Camera, look_at
from cyclecorr.sim.scene import TabletopSim
from cyclecorr.sim.writers.output import contact_sheet, object_assets, progress_bar, save_png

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
    with progress_bar(progress) as bar:
        task = bar.add_task("sim unordered" + (" (top-down)" if top_down else ""), total=num)
        for i, _, frame, _ in unordered_frames(num, seed, object_assets(assets), conf, jitter, top_down, top_down_height):
            save_png(out / sim_layout.unordered_frame_name(i), frame["rgb"])
            fg = frame["instance"] > 0
            fg_fraction.append(float(fg.mean()))
            if masks_dir is not None:
                save_png(masks_dir / sim_layout.unordered_frame_name(i), (fg * 255).astype(np.uint8))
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
