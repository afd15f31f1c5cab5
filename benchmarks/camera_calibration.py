"""Labelled benchmark of the fixed-camera test (``cyclecorr.foreground.camera_report``).

Runs ``camera_report`` on sequences whose truth is known by construction and prints one markdown
table (the one in benchmarks/README.md): stability, shift in descriptor cells, the verdict, each
margin to its limit and whether the verdict is right. A sequence is "fixed" when its frames lie
within the motion limit (``DEFAULT_MAX_SHIFT_CELLS`` cells at a training long side of
``--long-side`` px) of the central view; the moving ones are built well above it, the fixed ones
well below, so that no verdict should need to be closer than the stated margin.

Sequences: synthetic ones from real photos (``cyclecorr.foreground.synthetic``: pasted objects
covering 1% to about 60% of the frame, an arm-like occluder entering in most frames, lighting
changes, crops of another size mixed in, ring jitter of known amplitude in cells, moving cameras),
simulator sets rendered on the fly (``unordered`` fixed and jittered, ``paper`` mode at three
seeds) and 7-Scenes when ``../shared/data/sevenscenes`` exists.

    python benchmarks/camera_calibration.py            # ~3 min on 2 CPU cores
    python benchmarks/camera_calibration.py --no-sim   # without pybullet
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cyclecorr.foreground.background import (  # noqa: E402
    DEFAULT_MAX_SHIFT_CELLS,
    MARGIN_CELLS,
    MARGIN_STABILITY,
    STRIDE,
    camera_report,
)
from cyclecorr.foreground.synthetic import moving_camera_sequence, pasted_object_sequence  # noqa: E402

SEVENSCENES = ROOT.parent / "shared" / "data" / "sevenscenes"


def photo(name: str, size: tuple[int, int]) -> np.ndarray:
    import skimage.data as skdata

    return cv2.resize(getattr(skdata, name)(), size, interpolation=cv2.INTER_AREA)


def true_cells_from_maps(maps: np.ndarray, central: np.ndarray, size: tuple[int, int], long_side: int) -> float:
    """Median over frames of the median pixel's distance between each frame and the central view
    (``maps``: photo -> frame, ``central`` the map of the view with no motion), in cells."""
    h, w = size
    ys, xs = np.mgrid[0:h:4, 0:w:4]
    pts = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    per_frame = []
    for m in maps:
        back = central @ np.linalg.inv(m) @ pts
        per_frame.append(np.median(np.hypot(*(back[:2] / back[2] - pts[:2]))))
    return float(np.median(per_frame)) * long_side / max(h, w) / STRIDE


def true_cells_7scenes(paths: list[Path], long_side: int) -> float:
    """The same from 7-Scenes' poses and depth: the middle frame's pixels (with depth) projected into
    every frame of the window."""
    k = np.loadtxt(SEVENSCENES / "camera-intrinsics.txt")
    mid = paths[len(paths) // 2]
    stem = lambda p: str(p).replace(".color.jpg", "")  # noqa: E731
    depth = cv2.imread(stem(mid) + ".depth.png", cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
    ys, xs = np.mgrid[0:depth.shape[0]:8, 0:depth.shape[1]:8]
    z = depth[ys, xs].ravel()
    ok = (z > 0) & (z < 10)
    pix = np.stack([xs.ravel()[ok], ys.ravel()[ok], np.ones(ok.sum())])
    cam = np.linalg.inv(k) @ pix * z[ok]
    world = np.loadtxt(stem(mid) + ".pose.txt") @ np.vstack([cam, np.ones(cam.shape[1])])
    per_frame = []
    for p in paths:
        local = np.linalg.inv(np.loadtxt(stem(p) + ".pose.txt")) @ world
        proj = k @ local[:3]
        per_frame.append(np.median(np.hypot(*(proj[:2] / proj[2] - pix[:2]))))
    return float(np.median(per_frame)) * long_side / max(depth.shape) / STRIDE


def ring_jitter(frames, cells: float, long_side: int, seed: int = 0) -> list[np.ndarray]:
    """Each frame translated by exactly ``cells`` cells (at ``long_side``) in its own random direction."""
    out = []
    for i, f in enumerate(frames):
        px = cells * STRIDE * max(f.shape[:2]) / long_side
        a = np.random.default_rng([seed, 7, i]).uniform(0, 2 * np.pi)
        m = np.float32([[1, 0, px * np.cos(a)], [0, 1, px * np.sin(a)]])
        out.append(cv2.warpAffine(f, m, (f.shape[1], f.shape[0]), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REFLECT101))
    return out


def arm_sequence(background: np.ndarray, objects, num_frames: int = 20, seed: int = 4) -> tuple[list, float]:
    """Pasted objects plus a dark arm-like bar entering from the right edge in 80% of the frames."""
    frames, masks, _ = pasted_object_sequence(background, objects, num_frames=num_frames, seed=seed)
    rng = np.random.default_rng(seed)
    h, w = background.shape[:2]
    cover = []
    for f, m in zip(frames, masks):
        if rng.uniform() < 0.8:
            y, reach, thick = rng.uniform(0.2, 0.8) * h, rng.uniform(0.3, 0.7) * w, int(rng.uniform(0.12, 0.2) * h)
            end = (int(w - reach), int(y + rng.uniform(-0.2, 0.2) * h))
            arm = np.zeros((h, w), np.uint8)
            cv2.line(arm, (w + thick, int(y)), end, 1, thick)
            cv2.circle(arm, end, int(thick * 0.8), 1, -1)
            f[arm > 0] = (np.array([70, 60, 55]) + rng.integers(0, 20, 3)).astype(np.uint8)
            m |= arm > 0
        cover.append(m.mean())
    return list(frames), float(np.mean(cover))


def synthetic_sets(long_side: int):
    import skimage.data as skdata

    coffee = photo("coffee", (320, 240))
    cat = skdata.chelsea()[40:260, 90:360]
    for side in (28, 64, 100, 140, 200):  # one object, 1% to ~34% of the image
        crop = cv2.resize(cat, (side, int(side * 0.8)))
        frames, masks, _ = pasted_object_sequence(coffee, [crop], num_frames=20, seed=3)
        yield f"fixed, coffee + 1 object covering {masks.mean():.0%}", list(frames), 0.0
    for count, side in ((3, 160), (5, 170)):  # several large objects
        crops = [cv2.resize(cat, (side, int(side * 0.8)))] * count
        frames, masks, _ = pasted_object_sequence(coffee, crops, num_frames=20, seed=5)
        yield f"fixed, coffee + {count} objects covering {masks.mean():.0%}", list(frames), 0.0
    small = [cv2.resize(cat, (50, 40))]
    frames, cover = arm_sequence(coffee, small)
    yield f"fixed, coffee + an arm in 80% of the frames (foreground {cover:.0%})", frames, 0.0
    frames, masks, _ = pasted_object_sequence(coffee, [cv2.resize(cat, (64, 51))], num_frames=20, seed=6)
    rng = np.random.default_rng(6)
    lit = [np.clip(f.astype(np.float32) * rng.uniform(0.6, 1.4) + rng.uniform(-20, 20), 0, 255).astype(np.uint8)
           for f in frames]
    yield "fixed, coffee + 1 object, exposure x0.6-1.4 and offset +-20 per frame", lit, 0.0
    crops = [f[20:220, 30:290] for f in frames[:6]]
    yield "fixed, 20 full frames + 6 crops 260x200 of the same view", list(frames) + crops, 0.0
    for cells in (0.25, 0.5, 2.0, 4.0):
        yield f"coffee + 1 object, every frame {cells:g} cells from the central view", \
            ring_jitter(frames, cells, long_side), cells
    astronaut = photo("astronaut", (400, 400))
    for label, kwargs in (
        ("shift <= 10%, rotation <= 10 deg, zoom 0.9-1.15", {}),
        ("rotation <= 20 deg only", {"max_shift": 0.0, "max_angle": 20.0, "zoom_range": (1.0, 1.0)}),
        ("zoom 0.75-1.33 only", {"max_shift": 0.0, "max_angle": 0.0, "zoom_range": (0.75, 1.33)}),
        ("rotation <= 2 deg only", {"max_shift": 0.0, "max_angle": 2.0, "zoom_range": (1.0, 1.0)}),
    ):
        frames, maps = moving_camera_sequence(astronaut, num_frames=20, seed=2, **kwargs)
        still, central = moving_camera_sequence(astronaut, num_frames=1, seed=2, max_shift=0.0, max_angle=0.0,
                                                zoom_range=(1.0, 1.0))
        cells = true_cells_from_maps(maps, central[0], frames.shape[1:3], long_side)
        yield f"camera, astronaut: {label}", list(frames), cells
    for cells in (3.0, 6.0):
        yield f"camera, astronaut: every frame {cells:g} cells from the central view", \
            ring_jitter(still.repeat(20, axis=0), cells, long_side, seed=3), cells


def sim_sets(work: Path):
    from cyclecorr.sim import writers

    conf = {"height": 96, "width": 128}
    for label, kwargs, fixed in (
        ("sim `unordered` (fixed camera; objects change 21% of the pixels), 96x128", {}, 0.0),
        ("sim `unordered --top-down --small-objects` (fixed), 96x128", {"top_down": True, "small_objects": True}, 0.0),
        ("sim `unordered --jitter 0.05` (camera moved ~5 cm per frame), 96x128", {"jitter": 0.05}, None),
    ):
        out = work / label.split("`")[1].replace(" ", "_").replace("-", "")
        writers.generate_unordered(out, 40, seed=0, scene_conf=conf, progress=False, **kwargs)
        yield label + ", 40 frames", sorted(out.glob("*.png")), fixed
    for seed in range(3):
        out = work / f"paper{seed}"
        writers.generate_paper(out, 40, test=2, seed=seed, scene_conf={"height": 120, "width": 160}, progress=False)
        yield f"sim `paper` seed {seed} (fixed top-down camera, 12 objects shuffled), 120x160, 40 frames", \
            sorted((out / "train").glob("*.png")), 0.0


def sevenscenes_sets(long_side: int):
    paths = sorted(SEVENSCENES.glob("frame-*.color.jpg"))
    if not paths:
        return
    for label, window in ((f"all {len(paths)} frames", paths), ("frames 0-19 (0.7 s hand-held)", paths[:20]),
                          ("frames 500-519", paths[500:520]), ("frames 200-299", paths[200:300])):
        yield f"7-Scenes kitchen, {label}", window, true_cells_7scenes(window, long_side)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--no-sim", action="store_true", help="skip the simulator sets (no pybullet)")
    p.add_argument("--long-side", type=int, default=320, help="training long side the cells refer to")
    a = p.parse_args(argv)
    rows = ["| set | true motion, cells | stability (margin) | shift, cells (margin) | verdict | truth | correct |",
            "|---|---|---|---|---|---|---|"]
    wrong = close = 0
    with tempfile.TemporaryDirectory() as tmp:
        groups = [synthetic_sets(a.long_side), sevenscenes_sets(a.long_side)] + ([] if a.no_sim else [sim_sets(Path(tmp))])
        for group in groups:
            for label, images, cells in group:
                # truth: within the motion limit of the central view; None: a moving camera by construction
                fixed = cells is not None and cells <= DEFAULT_MAX_SHIFT_CELLS
                r = camera_report(images, long_side=a.long_side)
                ok = r["fixed_camera"] == fixed
                wrong += not ok
                close += r["close_to_limit"]
                verdict = "fixed" if r["fixed_camera"] else "moving"
                true = "large" if cells is None else f"{cells:.2f}"
                rows.append(f"| {label} | {true} | {r['stability']:.3f} ({r['stability_margin']:+.3f}) | "
                            f"{r['shift_cells']:.3f} ({r['shift_margin_cells']:+.3f}) | {verdict}"
                            f"{' (close)' if r['close_to_limit'] else ''} | {'fixed' if fixed else 'moving'} | "
                            f"{'yes' if ok else '**no**'} |")
                print(rows[-1], flush=True)
    n = len(rows) - 2
    print()
    print(f"limits: stability >= {r['threshold']}, shift <= {DEFAULT_MAX_SHIFT_CELLS:g} cells of {STRIDE} px at "
          f"a training long side of {a.long_side} px; margins stated: {MARGIN_STABILITY} stability, "
          f"{MARGIN_CELLS} cells; {n} sequences, {wrong} wrong verdict(s), {close} within a margin")
    print("\n".join(rows))
    return 1 if wrong else 0


if __name__ == "__main__":
    raise SystemExit(main())
