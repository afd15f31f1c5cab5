"""How much camera motion the static-background shortcut survives, in descriptor cells.

The fixed-camera recipe (foreground masks, foreground sampling, background randomisation) exists
because unordered training on a static background learns *where in the scene* a pixel is and then
matches object keypoints to the background where the object used to stand. The camera test of
``cyclecorr prepare`` / ``train`` decides whether the recipe runs; its motion limit should sit where
that shortcut stops appearing (or where the masks the recipe needs stop being right), measured in
the unit descriptors live on: stride-8 cells of the training resolution.

Per amplitude ``a`` (cells), every training frame of the simulator's static set (fixed top-down
camera, 1-3 small objects re-arranged per frame, rendered at the training size) is translated by
exactly ``a`` cells in a random direction (its own seeded draw; reflected borders; the true masks
moved with it), so each frame lies ``a`` cells from the set's median view, which is what the camera
test measures. Then, from the PCA start with frozen BatchNorm and full rotation:

* ``plain``: identical view (IV) for S steps, then CCL for S steps from its weights (no masks);
* ``recipe``: the same with masks estimated from the moved frames themselves and the
  ``fixed-camera`` settings (foreground sampling 0.8, background randomisation 0.5).

Both are evaluated on the unmoved static test set (object keypoints across 40 further arrangements);
the table gives PCK@10, AUC, the share of keypoints matched to their *old position* (the shortcut),
the estimated masks' IoU with the truth, and the camera test's numbers for the moved set.

    python benchmarks/camera_motion.py --amplitudes 0 0.25 0.5 1 2 --steps 150

Runs and data are reused (``compare.train_or_reuse`` keys runs by their configuration); results in
``benchmarks/results/camera_motion[-seedN]/``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

from common import cross_scene_test  # noqa: E402  (benchmarks/common.py)
from reuse import config_key, matching_record, set_aside  # noqa: E402  (benchmarks/reuse.py)

import compare  # noqa: E402  (the static set, its test set, training and the failure-mode table)

log = logging.getLogger("camera_motion")
STRIDE = 8
# The settings of the static study, and no held-out selection: the table is about the last weights.
START = ["model.head_init=pca", "model.freeze_batchnorm=true", "augment.affine.degrees=180", "validation.fraction=0"]


def moved_set(src: Path, src_masks: Path, out: Path, cells: float, seed: int) -> tuple[Path, Path]:
    """``src``'s frames (and true masks) each translated by ``cells`` stride-8 cells in a random
    direction (``default_rng([seed, 11, i])`` for frame ``i``); reused when complete and made from
    the same frames with the same settings (its ``done.json`` key)."""
    import cv2

    from cyclecorr.data.images import load_image, read_raw

    frames, masks = out / "train", out / "train-masks"
    files = sorted(src.glob("*.png"))
    key = config_key({"src": f"{src.parent.name}/{src.name}", "frames": [p.name for p in files], "cells": cells, "seed": seed})
    if matching_record(out / "done.json", key) is not None:
        return frames, masks
    set_aside(out, "moved with other settings")  # (or unfinished)
    frames.mkdir(parents=True, exist_ok=True)
    masks.mkdir(parents=True, exist_ok=True)
    offsets = []
    for i, path in enumerate(files):
        angle = np.random.default_rng([seed, 11, i]).uniform(0, 2 * np.pi)
        dx, dy = cells * STRIDE * np.cos(angle), cells * STRIDE * np.sin(angle)
        offsets.append([float(dx), float(dy)])
        m = np.float32([[1, 0, dx], [0, 1, dy]])
        image = load_image(path)
        h, w = image.shape[:2]
        moved = cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)
        cv2.imwrite(str(frames / path.name), cv2.cvtColor(moved, cv2.COLOR_RGB2BGR))
        true = read_raw(src_masks / path.name)
        moved_mask = cv2.warpAffine(true, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT101)
        cv2.imwrite(str(masks / path.name), moved_mask)
    (out / "done.json").write_text(json.dumps({"key": key, "cells": cells, "frames": len(files), "offsets_px": offsets}))
    return frames, masks


def row(a: argparse.Namespace, cells: float, data: Path, test, annotations: Path) -> dict[str, Any]:
    from cyclecorr.data.images import find_images
    from cyclecorr.foreground import camera_report

    sec = a.results / a.name
    folder = data / f"moved-{cells:g}"
    frames, true_masks = moved_set(data / "train", data / "train-masks", folder, cells, a.seed)
    masks = compare.masks_from_set(frames, folder / "masks_est", true_masks)
    runs = sec / "runs" / f"moved-{cells:g}"
    a.set = list(START)
    plain = compare.unordered_suite(runs, frames, a)
    recipe = compare.unordered_suite(runs, frames, a, compare.remedy_overrides(folder / "masks_est", a), "_fg",
                                     " + remedies")
    methods = {"plain IV": plain["identical view"]["model"], "plain CCL": plain["CCL"]["model"],
               "recipe IV": recipe["identical view + remedies"]["model"], "recipe CCL": recipe["CCL + remedies"]["model"]}
    camera = camera_report(find_images(frames))  # not cached: the test may change, the runs do not
    cache = folder / f"eval-{a.steps}-{a.ccl_steps}.json"
    if cache.is_file():
        return {**json.loads(cache.read_text()), "camera": camera}
    results = compare.evaluate_all(methods, test)
    shares = old_position_shares(results, test, annotations)
    record = {"cells": cells, "masks": masks,
              "methods": {r.method: {"pck@10": r.metrics["keypoints"]["pck@10"]["mean"],
                                     "auc": r.metrics["keypoints"]["auc"]["mean"],
                                     "old_position": shares[r.method]} for r in results}}
    cache.write_text(json.dumps(record, indent=1, default=str))
    return {**record, "camera": camera}


def old_position_shares(results: list, dataset, annotations: Path) -> dict[str, float]:
    """The *old position* column of ``compare.failure_modes`` per method."""
    table = compare.failure_modes(results, dataset, annotations)
    shares = {}
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        shares[cells[0]] = float(cells[2])
    return shares


def report(records: list[dict[str, Any]], start: dict[str, float], training_size: tuple[int, int]) -> str:
    lines = [
        f"Training size {training_size[0]}x{training_size[1]} (a cell is 8 pixels there). Untrained PCA start: "
        f"PCK@10 {start['pck@10']:.3f}, AUC {start['auc']:.3f}, old position {start['old_position']:.3f}.",
        "",
        "| motion (cells) | camera test: stability / shift (long side) | mask IoU mean / min | plain IV PCK@10 / old | "
        "plain CCL PCK@10 / old | recipe IV PCK@10 / old | recipe CCL PCK@10 / old |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in records:
        m, cam, mk = r["methods"], r["camera"], r["masks"]
        cols = [f"{m[k]['pck@10']:.3f} / {m[k]['old_position']:.3f}" for k in ("plain IV", "plain CCL", "recipe IV", "recipe CCL")]
        lines.append(f"| {r['cells']:g} | {cam['stability']:.3f} / {cam['shift']:.5f} | "
                     f"{mk.get('iou_mean', float('nan')):.2f} / {mk.get('iou_min', float('nan')):.2f} | " + " | ".join(cols) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--amplitudes", type=float, nargs="+", default=(0.0, 0.25, 0.5, 1.0, 2.0))
    p.add_argument("--steps", type=int, default=150, help="S: IV steps, and CCL steps from IV")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", default="144x192")
    p.add_argument("--threads", type=int, default=1)
    ours = p.parse_args(argv)
    import torch

    torch.set_num_threads(ours.threads)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    name = "camera_motion" + (f"-seed{ours.seed}" if ours.seed else "")
    a = compare.parser().parse_args(["static", "--name", name, "--size", ours.size, "--steps", str(ours.steps),
                                     "--ccl-steps", str(ours.steps), "--bench-scenes", "40", "--seed", str(ours.seed),
                                     "--no-readme"])
    a.combined = False
    sec = a.results / a.name
    data = compare.data_dir(sec, a)
    sets = compare.make_static_sets(data, a)
    annotations = Path(sets["bench"]["annotations_file"])
    test = cross_scene_test(annotations, a.max_pairs, a.seed)
    a.set = list(START)
    start_model = compare.pca_start(sec / "runs" / "pca_start", data / "train", a)["model"]
    start_res = compare.evaluate_all({"PCA start": start_model}, test)
    start = {"pck@10": start_res[0].metrics["keypoints"]["pck@10"]["mean"],
             "auc": start_res[0].metrics["keypoints"]["auc"]["mean"],
             "old_position": old_position_shares(start_res, test, annotations)["PCA start"]}
    records = []
    for cells in ours.amplitudes:
        records.append(row(a, cells, data, test, annotations))
        text = report(records, start, a.size)
        (sec / "table.md").write_text(text + "\n")
        print(text, flush=True)
    (sec / "summary.json").write_text(json.dumps({"start": start, "rows": records, "steps": ours.steps,
                                                  "seed": ours.seed, "size": list(a.size)}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
