"""Grasp-axis prediction measured on simulator scenes against the known axes.

For every object of a `cyclecorr sim benchmark` set, two axes are defined from its mesh keypoints
(the paper's two definitions: one through points inside the object, `interior_0`-`interior_1`, one
near its edges, `boundary_0`-`boundary_1`). The reference is the first image in which both points
are visible; the targets are the images of *other* scenes where both are visible. Each model
predicts the axis in every target (`cyclecorr.grasp.predict_grasps`) and is scored against the
projected ground truth: angle error (degrees, axes are symmetric), centre error in pixels, and in
centimetres in the image plane at the object's depth (`px * z / fx`, z = true keypoint depth), and
the fraction within 15 degrees and 1 cm (what a parallel gripper tolerates).

    cyclecorr sim benchmark --out bench --num 30 --seed 1000
    python benchmarks/grasp.py --data bench/annotations.json --model runs/ccl/model.safetensors \
        --model runs/iv/model.safetensors [--max-targets 20] [--out grasp.json]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from cyclecorr.api import DescriptorModel
from cyclecorr.data.images import load_image
from cyclecorr.grasp import evaluate_grasps, predict_grasps

AXES = {"interior": ("interior_0", "interior_1"), "boundary": ("boundary_0", "boundary_1")}


def grasp_cases(coco: dict, max_targets: int):
    """(axis name, category, reference image, reference points, [(target image, truth points, cm per px)])."""
    images = {im["id"]: im for im in coco["images"]}
    by_category = defaultdict(list)
    for ann in coco["annotations"]:
        by_category[ann["category_id"]].append(ann)
    for cat in coco["categories"]:
        names = cat["keypoints"]
        anns = sorted(by_category[cat["id"]], key=lambda a: a["image_id"])
        for axis, (k1, k2) in AXES.items():
            i1, i2 = names.index(k1), names.index(k2)

            def visible(ann, i1=i1, i2=i2):
                kp = np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
                return kp[i1, 2] == 2 and kp[i2, 2] == 2, kp[[i1, i2], :2]

            usable = [(a, pts) for a in anns for ok, pts in [visible(a)] if ok]
            if len(usable) < 2:
                continue
            ref_ann, ref_pts = usable[0]
            ref_scene = images[ref_ann["image_id"]].get("scene_id")
            targets = []
            for ann, pts in usable[1:]:
                im = images[ann["image_id"]]
                if im.get("scene_id") == ref_scene:
                    continue
                z = float(np.mean([ann["keypoints_depth"][i1], ann["keypoints_depth"][i2]]))
                fx = float(np.asarray(im["K"])[0][0])
                targets.append((im, pts, 100.0 * z / fx))
                if len(targets) >= max_targets:
                    break
            if targets:
                yield axis, cat["name"], images[ref_ann["image_id"]], ref_pts, targets


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="annotations.json of a `cyclecorr sim benchmark` folder")
    p.add_argument("--model", action="append", required=True, help="cyclecorr checkpoint (repeatable)")
    p.add_argument("--max-targets", type=int, default=20, help="targets per object and axis")
    p.add_argument("--angle-tolerance", type=float, default=15.0)
    p.add_argument("--center-tolerance-cm", type=float, default=1.0)
    p.add_argument("--out", help="write all numbers as JSON")
    args = p.parse_args()
    path = Path(args.data)
    coco = json.loads(path.read_text())
    cases = list(grasp_cases(coco, args.max_targets))
    print(f"{path}: {len(cases)} object axes, {sum(len(c[4]) for c in cases)} target images")
    results = {}
    for model_path in args.model:
        model = DescriptorModel.load(model_path)
        rows = defaultdict(lambda: {"angle": [], "center_px": [], "center_cm": []})
        cache = {}
        for axis, name, ref_im, ref_pts, targets in cases:
            ref = cache.setdefault(ref_im["file_name"], load_image(path.parent / ref_im["file_name"]))
            for im, truth, cm_per_px in targets:
                img = cache.setdefault(im["file_name"], load_image(path.parent / im["file_name"]))
                (g,) = predict_grasps(model, ref, [{"name": name, "points": ref_pts.tolist()}], img)
                report = evaluate_grasps([g], [truth], angle_tolerance=180.0, center_tolerance_px=1e9)
                for key in ("all", axis):
                    rows[key]["angle"].append(report["angle_error_deg"]["median"])
                    rows[key]["center_px"].append(report["center_error_px"]["median"])
                    rows[key]["center_cm"].append(report["center_error_px"]["median"] * cm_per_px)
        summary = {}
        for key, r in rows.items():
            angle, cpx, ccm = (np.asarray(r[k]) for k in ("angle", "center_px", "center_cm"))
            ok = (angle <= args.angle_tolerance) & (ccm <= args.center_tolerance_cm)
            summary[key] = {
                "count": int(len(angle)),
                "angle_deg": {"median": float(np.median(angle)), "p90": float(np.percentile(angle, 90))},
                "center_px": {"median": float(np.median(cpx)), "p90": float(np.percentile(cpx, 90))},
                "center_cm": {"median": float(np.median(ccm)), "p90": float(np.percentile(ccm, 90))},
                "success_rate": float(ok.mean()),
            }
        results[model_path] = summary
    tol = f"{args.angle_tolerance:g} deg and {args.center_tolerance_cm:g} cm"
    print(f"| model | axes | n | angle err median / p90 (deg) | centre err median / p90 (px) | centre err median (cm) | within {tol} |")
    print("|---|---|---|---|---|---|---|")
    for model_path, summary in results.items():
        for key in ("all", "interior", "boundary"):
            if key in summary:
                s = summary[key]
                print(f"| {Path(model_path).parent.name or model_path} | {key} | {s['count']} | {s['angle_deg']['median']:.1f} / {s['angle_deg']['p90']:.1f} "
                      f"| {s['center_px']['median']:.1f} / {s['center_px']['p90']:.1f} | {s['center_cm']['median']:.2f} | {s['success_rate']:.3f} |")
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
