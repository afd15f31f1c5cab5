"""How much work the proposals of ``cyclecorr annotate`` save: a scripted user on simulator scenes.

Data: ``cyclecorr sim benchmark`` scenes, each seen from ``--frames`` views (a recording: one
scene, the camera moving), with mesh keypoints and their true visibility. Per scene the user
labels ``--points`` keypoints that are visible in the first view (spread out: farthest-point
order in the image), through the library the command serves (``AnnotationSession``; a point's
query the mean of its labelled descriptors, as the command does, or its first one only):

* frame 1: one click on the true place of each point;
* every further frame, **with proposals**: a point whose proposal lies within 3 px of the truth is
  accepted (one key press per frame accepts them all), a point proposed farther away is dragged
  to the truth (one drag), a point not visible there is marked so (one key press);
* **without proposals**: every visible point is clicked, every invisible one marked, one key
  press opens the next frame.

Time model (assumed, not measured on people): a click on a point 2.0 s (find it, aim), a drag
3.0 s, a key press 0.5 s, and, with proposals only, 0.7 s to check each proposal shown.

    python benchmarks/annotate_effort.py                           # the untrained start model
    python benchmarks/annotate_effort.py --model runs/ccl          # also a trained model

The start model is the one ``cyclecorr train --steps 0 --set model.head_init=pca`` writes:
ImageNet EfficientNet-Lite0 features reduced to 64-D by PCA, here fitted on the scenes' images.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

SECONDS = {"click": 2.0, "drag": 3.0, "key": 0.5, "check": 0.7}
TOLERANCE = 3.0


def truth_by_image(annotations: Path) -> dict[str, dict[tuple[int, int], tuple[float, float, int]]]:
    """file name -> {(category, keypoint): (x, y, v)} in pixel centres."""
    data = json.loads(annotations.read_text())
    names = {e["id"]: e["file_name"] for e in data["images"]}
    out: dict[str, dict] = defaultdict(dict)
    for ann in data["annotations"]:
        kps = np.asarray(ann["keypoints"], dtype=float).reshape(-1, 3)
        for k, (x, y, v) in enumerate(kps):
            out[Path(names[ann["image_id"]]).name][(ann["category_id"], k)] = (x - 0.5, y - 0.5, int(v))
    return out


def spread(points: list[tuple[tuple[int, int], tuple[float, float]]], count: int) -> list[tuple[int, int]]:
    """``count`` keys of ``points`` in farthest-point order (pixel distance), from the first."""
    keys, xy = [p[0] for p in points], np.asarray([p[1] for p in points])
    chosen = [0]
    dist = np.linalg.norm(xy - xy[0], axis=1)
    while len(chosen) < min(count, len(keys)):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(xy - xy[i], axis=1))
    return [keys[i] for i in chosen]


def play(model, frames: list[Path], truth: dict, points: int, out: Path, reference: str = "first") -> dict:
    """One scripted session; counts of actions, with and without proposals, and proposal errors."""
    from cyclecorr.viz.annotate import AnnotationSession

    first = truth[frames[0].name]
    visible = [(key, (x, y)) for key, (x, y, v) in first.items() if v == 2]
    keys = spread(visible, points)
    session = AnnotationSession(model, frames, out, names=[f"{c}/{k}" for c, k in keys], reference=reference)
    with_p = {"click": 0, "drag": 0, "key": 0, "check": 0}
    without = {"click": 0, "drag": 0, "key": 0, "check": 0}
    errors = []
    for j, key in enumerate(keys):
        x, y, _ = first[key]
        session.act({"op": "place", "frame": 0, "point": j, "x": x, "y": y})
    with_p["click"] += len(keys)
    without["click"] += len(keys)
    for f in range(1, len(frames)):
        session.act({"op": "goto", "frame": f})
        proposed = session.proposals(f)
        with_p["check"] += len(proposed)
        for j, key in enumerate(keys):
            x, y, v = truth[frames[f].name].get(key, (0.0, 0.0, 0))
            if v != 2:  # not visible here (occluded, turned away, outside)
                session.act({"op": "hide", "frame": f, "point": j})
                with_p["key"] += 1
                without["key"] += 1
                continue
            without["click"] += 1
            p = proposed.get(j)
            err = float(np.hypot(p["x"] - x, p["y"] - y)) if p else np.inf
            errors.append(err)
            if err > TOLERANCE:
                session.act({"op": "place", "frame": f, "point": j, "x": x, "y": y})
                with_p["drag" if p else "click"] += 1
        session.act({"op": "accept", "frame": f})
        with_p["key"] += 1
        without["key"] += 1
    return {"with": with_p, "without": without, "errors": errors, "points": len(keys)}


def seconds(counts: dict) -> float:
    return sum(SECONDS[k] * n for k, n in counts.items())


def start_model(images: list[Path]):
    """ImageNet EfficientNet-Lite0 with its 64-D head set by PCA of the images' features."""
    import torch

    from cyclecorr.api import DescriptorModel, as_image_tensor
    from cyclecorr.data.images import load_image
    from cyclecorr.models import create_model
    from cyclecorr.models.head_init import pca_init_head

    torch.manual_seed(0)
    net = create_model("efficientnet_lite0", dim=64, pretrained=True)
    pca_init_head(net, (as_image_tensor(load_image(p)) for p in images))
    return DescriptorModel(net)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--points", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", action="append", default=[], help="a trained model to measure as well")
    parser.add_argument("--out", default="runs/annotate_effort")
    parser.add_argument("--reference", nargs="+", default=["mean", "first"], choices=["first", "mean"],
                        help="a point's query: the mean of its labelled descriptors (the command's), or the first")
    args = parser.parse_args()

    import torch

    from cyclecorr.api import DescriptorModel
    from cyclecorr.sim.writers.benchmark import generate_benchmark

    torch.set_num_threads(1)
    out = Path(args.out)
    sim = out / "sim"
    start = time.perf_counter()
    if not (sim / "annotations.json").is_file():
        generate_benchmark(sim, args.scenes, views=args.frames, seed=args.seed, progress=False)
    truth = truth_by_image(sim / "annotations.json")
    images = sorted((sim / "images").glob("*.png"))
    scenes: dict[str, list[Path]] = defaultdict(list)
    for p in images:
        scenes[p.name.split("-view-")[0]].append(p)
    models = [("untrained start (PCA)", start_model(images))]
    models += [(m, DescriptorModel.load(m)) for m in args.model]
    rows = []
    for (label, model), reference in [(m, r) for m in models for r in args.reference]:
        results = [play(model, frames, truth, args.points, out / f"labels-{len(rows)}-{scene}.json", reference)
                   for scene, frames in sorted(scenes.items())]
        label = f"{label}, query: {reference}"
        errors = np.concatenate([r["errors"] for r in results])
        per = len(results)
        w = {k: sum(r["with"][k] for r in results) / per for k in SECONDS}
        wo = {k: sum(r["without"][k] for r in results) / per for k in SECONDS}
        rows.append((label, float(np.mean(errors <= TOLERANCE)), float(np.mean(errors <= 10)), len(errors), w, wo))
    elapsed = time.perf_counter() - start
    print(f"{len(scenes)} scenes x {args.frames} frames x {args.points} points ({args.frames - 1} proposal frames "
          f"per scene), sim benchmark seed {args.seed}, {images[0].name}: "
          f"{'x'.join(map(str, reversed(__import__('PIL.Image').Image.open(images[0]).size)))}; {elapsed:.0f} s")
    print(f"time model (assumed): click {SECONDS['click']} s, drag {SECONDS['drag']} s, key {SECONDS['key']} s, "
          f"check a proposal {SECONDS['check']} s\n")
    print("| model | proposals within 3 px | within 10 px | visible points proposed | per session, with proposals: "
          "clicks + drags + keys | seconds | without proposals: clicks + keys | seconds |")
    print("|---|---|---|---|---|---|---|---|")
    for label, p3, p10, n, w, wo in rows:
        print(f"| {label} | {p3:.2f} | {p10:.2f} | {n} | {w['click']:.1f} + {w['drag']:.1f} + {w['key']:.1f} | "
              f"{seconds(w):.0f} | {wo['click']:.1f} + {wo['key']:.1f} | {seconds(wo):.0f} |")


if __name__ == "__main__":
    main()
