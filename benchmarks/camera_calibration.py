"""Calibration of the fixed-camera test (``cyclecorr.foreground.camera_report``).

Runs ``camera_report`` on fixed-camera and moving-camera sets (synthetic sequences from
``cyclecorr.foreground.synthetic``, simulator sets rendered on the fly, and 7-Scenes when
``../shared/data/sevenscenes`` exists) and prints one markdown table: stability, shift and the
verdict with the current thresholds, and whether the verdict is the truth. This is the table in
``docs/foreground.md``.

    python benchmarks/camera_calibration.py            # ~1-2 min on 2 CPU cores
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

from cyclecorr.foreground.background import camera_report  # noqa: E402
from cyclecorr.foreground.synthetic import moving_camera_sequence, pasted_object_sequence  # noqa: E402

SEVENSCENES = ROOT.parent / "shared" / "data" / "sevenscenes"


def photo(name: str, size: tuple[int, int]) -> np.ndarray:
    import skimage.data as skdata

    return cv2.resize(getattr(skdata, name)(), size, interpolation=cv2.INTER_AREA)


def synthetic_sets():
    coffee = photo("coffee", (320, 240))
    import skimage.data as skdata

    cat = skdata.chelsea()[40:260, 90:360]
    for side in (28, 64, 100, 140, 200):  # one object, 1% to ~30% of the image
        crop = cv2.resize(cat, (side, int(side * 0.8)))
        frames, masks, _ = pasted_object_sequence(coffee, [crop], num_frames=20, seed=3)
        yield f"fixed, coffee + 1 object covering {masks.mean():.1%}", list(frames), True
    astronaut = photo("astronaut", (400, 400))
    for label, kwargs in (
        ("shift <= 10%, rotation <= 10 deg, zoom 0.9-1.15", {}),
        ("shift <= 2%, rotation <= 2 deg, zoom 0.98-1.02", {"max_shift": 0.02, "max_angle": 2.0, "zoom_range": (0.98, 1.02)}),
        ("shift <= 1%, no rotation or zoom", {"max_shift": 0.01, "max_angle": 0.0, "zoom_range": (1.0, 1.0)}),
        ("shift <= 0.25% (under 1 pixel), no rotation or zoom", {"max_shift": 0.0025, "max_angle": 0.0, "zoom_range": (1.0, 1.0)}),
    ):
        frames, _ = moving_camera_sequence(astronaut, num_frames=20, seed=2, **kwargs)
        yield f"moving, astronaut: {label}", list(frames), False


def sim_sets(work: Path):
    from cyclecorr.sim import writers

    conf = {"height": 96, "width": 128}
    for label, kwargs, fixed in (
        ("sim `unordered` (fixed camera; objects change 21% of the pixels), 96x128", {}, True),
        ("sim `unordered --top-down --small-objects` (fixed), 96x128", {"top_down": True, "small_objects": True}, True),
        ("sim `unordered --jitter 0.05` (camera moved ~5 cm per frame), 96x128", {"jitter": 0.05}, False),
    ):
        out = work / label.split("`")[1].replace(" ", "_").replace("-", "")
        writers.generate_unordered(out, 40, seed=0, scene_conf=conf, progress=False, **kwargs)
        yield label + ", 40 frames", sorted(out.glob("*.png")), fixed


def sevenscenes_sets():
    paths = sorted(SEVENSCENES.glob("frame-*.color.jpg"))
    if not paths:
        return
    yield f"7-Scenes kitchen (`../shared/data/sevenscenes`), {len(paths)} frames", paths, False
    yield "7-Scenes, frames 0-19 (0.7 s of slow hand-held motion)", paths[:20], False
    yield "7-Scenes, frames 500-519", paths[500:520], False


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--no-sim", action="store_true", help="skip the simulator sets (no pybullet)")
    a = p.parse_args(argv)
    rows = ["| set | stability | shift | verdict | correct |", "|---|---|---|---|---|"]
    wrong = 0
    with tempfile.TemporaryDirectory() as tmp:
        groups = [synthetic_sets(), sevenscenes_sets()] + ([] if a.no_sim else [sim_sets(Path(tmp))])
        for group in groups:
            for label, images, fixed in group:
                r = camera_report(images)
                ok = r["fixed_camera"] == fixed
                wrong += not ok
                verdict = "fixed" if r["fixed_camera"] else "moving"
                rows.append(f"| {label} | {r['stability']:.3f} | {r['shift']:.5f} | {verdict} | {'yes' if ok else '**no**'} |")
                print(rows[-1], flush=True)
    print()
    print(f"thresholds: stability >= {r['threshold']}, shift <= {r['max_shift']}; {wrong} wrong verdict(s)")
    print("\n".join(rows))
    return 1 if wrong else 0


if __name__ == "__main__":
    raise SystemExit(main())
