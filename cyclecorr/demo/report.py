"""The demo's report: query points and heatmaps, statistics, plain sentences, ``report.md`` and the files beside it.

Everything here reads what the pipeline (:mod:`cyclecorr.demo.pipeline`) produced; nothing trains
or evaluates.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

if TYPE_CHECKING:
    from cyclecorr.demo.pipeline import Timer
    from cyclecorr.eval.datasets import EvalDataset
    from cyclecorr.eval.matching import EvalResult


# -- heatmaps -----------------------------------------------------------------------------------
def pick_queries(dataset: EvalDataset, coco: dict[str, Any], count: int, seed: int) -> list[dict[str, Any]]:
    """Query points for the uncertainty figure: a keypoint of an evaluated pair's source image, the
    pair's target (the object is there) and an image of a scene without that object."""
    images = {str(im["id"]): im for im in coco["images"]}
    names = {str(c["id"]): c["name"] for c in coco["categories"]}
    in_scene: dict[int, set[str]] = defaultdict(set)
    for ann in coco["annotations"]:
        in_scene[images[str(ann["image_id"])]["scene_id"]].add(str(ann["category_id"]))
    rng = np.random.default_rng(seed)
    picked, objects = [], set()
    for index in rng.permutation(len(dataset.pairs)):
        pair = dataset.pairs[index]
        obj = str(pair.object_id)
        if obj in objects:
            continue
        scenes = sorted(s for s, present in in_scene.items() if obj not in present)
        if not scenes:
            continue
        absent_scene = scenes[int(rng.integers(len(scenes)))]
        absent = next(i for i, im in images.items() if im["scene_id"] == absent_scene)
        k = int(rng.integers(len(pair)))
        picked.append({
            "object": names.get(obj, obj), "source": pair.source, "target": pair.target, "absent": absent,
            "point": pair.points_source[k].tolist(), "truth": pair.points_target[k].tolist(),
            "files": {key: images[pair_id]["file_name"] for key, pair_id in
                      (("source", pair.source), ("target", pair.target), ("absent", absent))},
        })
        objects.add(obj)
        if len(picked) == count:
            break
    return picked


def _resized(path: Path, long_side: int) -> tuple[np.ndarray, float]:
    from cyclecorr.data.images import load_image, resize_long_side

    image = load_image(path)
    return resize_long_side(image, long_side), long_side / max(image.shape[:2])


def heatmap_figures(conf: dict[str, Any], bench: Path, queries: list[dict[str, Any]], models: dict[str, Path],
                    out: Path) -> list[dict[str, Any]]:
    """One figure per (model, query); returns per figure the variances (original pixels^2) of the
    matching distribution in the target with the object and in the one without, and the error of
    the distribution's expectation in the target with the object."""
    from cyclecorr.api import DescriptorModel
    from cyclecorr.viz.heatmap import matching_heatmaps, plot_matching_heatmaps

    long_side = conf["eval"]["resize"] or max(conf["train"]["size"])
    rows = []
    for label, path in models.items():
        model = DescriptorModel.load(path)
        slug = label.split(" ")[0].lower().replace("-", "")
        for k, q in enumerate(queries, start=1):
            src, s = _resized(bench / q["files"]["source"], long_side)
            tgt, _ = _resized(bench / q["files"]["target"], long_side)
            absent, _ = _resized(bench / q["files"]["absent"], long_side)
            point = [[(q["point"][0] + 0.5) * s - 0.5, (q["point"][1] + 0.5) * s - 0.5]]
            figure = plot_matching_heatmaps(model, src, point, [tgt, absent], out / f"heatmap-{slug}-{k}.png")
            maps = matching_heatmaps(model, src, point, [tgt, absent])
            mean = (maps[0]["mean"][0].numpy() + 0.5) / s - 0.5
            rows.append({
                "model": label, "query": k, "object": q["object"], "figure": figure.name,
                "variance_present": float(maps[0]["variance"][0]) / s**2,
                "variance_absent": float(maps[1]["variance"][0]) / s**2,
                "error_present": float(np.hypot(*(mean - np.asarray(q["truth"])))),
            })
    return rows


# -- report -------------------------------------------------------------------------------------
def _paired_auc_difference(a: EvalResult, b: EvalResult) -> tuple[float, float] | None:
    """Mean and 95% half-width of the per-keypoint AUC score difference ``a - b`` (same keypoints)."""
    from cyclecorr.eval.metrics import keypoint_auc

    if [len(e) for e in a.errors] != [len(e) for e in b.errors] or [p["name"] for p in a.pairs] != [p["name"] for p in b.pairs]:
        return None
    diff = keypoint_auc(np.concatenate(a.errors)) - keypoint_auc(np.concatenate(b.errors))
    if len(diff) < 2:
        return None
    return float(diff.mean()), float(1.96 * diff.std(ddof=1) / np.sqrt(len(diff)))


def findings(results: list[EvalResult], heat: list[dict[str, Any]], conf: dict[str, Any]) -> list[str]:
    """Plain sentences on what the numbers show (written from the numbers, not fixed)."""
    from cyclecorr.eval.report import format_number as f

    base, iv, ccl = results
    key = {r.method: r.metrics["keypoints"] for r in results}
    lines = []
    best = max(results, key=lambda r: r.metrics["keypoints"]["auc"]["mean"])
    n = base.metrics["num_keypoints"]
    lines.append(
        f"On {base.metrics['num_pairs']} cross-scene pairs ({n} keypoints), the best AUC@[1..50] is "
        f"{f(best.metrics['keypoints']['auc']['mean'])} ({best.method}); PCK@10: "
        + ", ".join(f"{r.method} {f(key[r.method]['pck@10']['mean'])}" for r in results) + "."
    )
    for a, b in ((ccl, iv), (ccl, base), (iv, base)):
        d = _paired_auc_difference(a, b)
        if d is None:
            continue
        mean, half = d
        verdict = ("better than" if mean > 0 else "worse than") if abs(mean) > half else "not distinguishable from"
        lines.append(f"{a.method} is {verdict} {b.method}: AUC difference {mean:+.3f} ± {half:.3f} "
                     f"(95% interval over keypoints, paired).")
    steps = conf["train"]["steps_identical"], conf["train"]["steps_cycle"]
    lines.append(
        f"These are short CPU runs ({steps[0]} identical-view and {steps[1]} CCL steps of batch "
        f"{conf['train']['batch_size']} at {conf['train']['size'][0]}x{conf['train']['size'][1]}, against the paper's "
        "10 epochs of 2000 steps at 480x640 on a GPU), on simulated scenes, with one seed: they show that the "
        "pipeline runs end to end, not how the methods compare after full training. A trained model that does "
        "not beat the untrained ImageNet features here is an expected outcome of so little training."
    )
    for label in dict.fromkeys(r["model"] for r in heat):
        mine = [r for r in heat if r["model"] == label]
        wider = sum(r["variance_absent"] > r["variance_present"] for r in mine)
        lines.append(
            f"Heatmaps, {label}: the matching distribution is wider in the scene without the object than in the "
            f"scene with it for {wider} of {len(mine)} query point(s) (variances in the table above)."
        )
    return lines


def validation_lines(runs: dict[str, dict[str, Any]], results: list[EvalResult], others: list[EvalResult]) -> list[str]:
    """The report's validation section: each run's label-free scores (start, best, last) beside the
    true benchmark numbers of the start, the model the run wrote, and its last step."""
    from cyclecorr.eval.report import format_number as f

    pck = {r.method: r.metrics["keypoints"]["pck@10"]["mean"] for r in results + others}
    auc = {r.method: r.metrics["keypoints"]["auc"]["mean"] for r in results + others}
    start_label = "start (untrained, PCA head)"
    written = {"identical view": results[1].method, "CCL": results[2].method}
    last = {"identical view": "identical-view, last step", "CCL": "CCL, last step"}
    lines = ["## Validation: what each run kept", "",
             "Each training run held out a share of its frames and scored the network without labels at the start "
             "and during training (docs/validation.md); it wrote the best-scoring model, the start included. The "
             "true numbers on the benchmark, which the runs never saw, show whether that choice was right.", "",
             "| run | label-free score | start | best (step) | last (step) | model written | true PCK@10 / AUC: "
             "start | written | last |", "|---|---|---|---|---|---|---|---|---|"]
    for name, run in runs.items():
        s = run["summary"]
        if not s.get("score"):
            lines.append(f"| {name} | (no validation: {s['sentence']}) | | | | {s['written']} | | | |")
            continue
        start_pck = f"{f(pck[start_label])} / {f(auc[start_label])}" if start_label in pck else "n/a"
        row_last = last[name]
        score, values = s["score"], [s["start"], s["best"]["value"], s["last"]["value"]]
        if score == "start":  # the rule keeps the start; show the cycle score for information
            by_step = {h["step"]: h for h in s["history"]}
            score = "none reliable: start kept (cycle shown)"
            values = [by_step[k].get("cycle") if k in by_step else None
                      for k in (0, s["best"]["step"], s["last"]["step"])]
        cells = [f(v) if v is not None else "n/a" for v in values]
        lines.append(
            f"| {name} | {score} | {cells[0]} | "
            f"{cells[1]} ({s['best']['step']}) | {cells[2]} ({s['last']['step']}) | "
            f"{s['written']} | {start_pck} | {f(pck[written[name]])} / {f(auc[written[name]])} | "
            f"{f(pck[row_last]) if row_last in pck else 'n/a'} / {f(auc[row_last]) if row_last in auc else 'n/a'} |")
    lines += [""] + [f"- {name}: {r['summary']['sentence']}." for name, r in runs.items()] + [""]
    return lines


def write_report(conf: dict[str, Any], out: Path, data: dict[str, Any], dataset: EvalDataset, results: list[EvalResult],
                 heat: list[dict[str, Any]], timer: Timer, configs: dict[str, Path],
                 validation: list[str] | None = None) -> Path:
    """``report.md``: the table, the plot, what the numbers show, validation, heatmaps, data, configs, timings."""
    from cyclecorr.eval.report import markdown_table

    t = conf["train"]
    lines = ["# cyclecorr demo report", ""]
    lines += [
        "Simulated tabletop data, identical-view training, CCL training from it, and keypoint matching on "
        "cross-scene pairs of a simulated benchmark. Errors are in benchmark pixels "
        f"({conf['sim']['bench_size'][0]}x{conf['sim']['bench_size'][1]}); the methods ran on images with long "
        f"side {conf['eval']['resize'] or max(t['size'])}.", "",
        "## Keypoint matching (mean ± std over keypoints)", "", markdown_table(results),
        "![PCK](pck.png)", "",
        "## What the numbers show", "",
    ]
    lines += [f"- {s}" for s in findings(results, heat, conf)] + [""]
    lines += validation or []
    lines += ["## Uncertainty heatmaps", "",
              "Each figure: the query point in its source image, then the matching distribution (softmax of cosine "
              "similarities, tau 0.03) in a scene that contains the object (target 1) and in a scene that does not "
              "(target 2). The cross is the expectation, the dashed circle one standard deviation. The figure titles "
              "give variances in the pixels of the images the model saw; the table below converts them to benchmark "
              "pixels. A point without a correspondence should give a spread distribution (a large variance).", "",
              "| model | query | object | variance, object present [px²] | variance, object absent [px²] | "
              "error of the expectation, present [px] | figure |", "|---|---|---|---|---|---|---|"]
    for r in heat:
        lines.append(f"| {r['model']} | {r['query']} | {r['object']} | {r['variance_present']:.0f} | "
                     f"{r['variance_absent']:.0f} | {r['error_present']:.1f} | ![]({r['figure']}) |")
    lines += ["", "## Data", ""]
    reused = {True: "reused from the cache", False: "rendered now"}
    lines += [
        f"- training: {conf['sim']['train_frames']} unordered RGB frames ({conf['sim']['train_size'][0]}x"
        f"{conf['sim']['train_size'][1]}, one camera with {conf['sim']['jitter']} m jitter, objects re-arranged per "
        f"frame), {reused[data['train_reused']]}: `{data['train']}`",
        f"- benchmark: {conf['sim']['bench_scenes']} scenes x {conf['sim']['bench_views']} views, "
        f"{reused[data['bench_reused']]}: `{data['bench']}`; evaluated {len(dataset.pairs)} cross-scene pairs, "
        f"{dataset.num_points} keypoints ({len(dataset.images)} images)",
        f"- objects: {', '.join(data['objects'])}", "",
        "## Configurations", "",
    ]
    lines += [f"- {name}: [configs/{p.name}](configs/{p.name})" for name, p in configs.items()]
    lines += ["", "## Timings", "", "| stage | wall [s] | CPU [s] |", "|---|---|---|"]
    for name, s in timer.stages.items():
        lines.append(f"| {name} | {s['wall_s']:.1f} | {s['cpu_s']:.1f} |")
    total = timer.total()
    lines.append(f"| total | {total['wall_s']:.1f} | {total['cpu_s']:.1f} |")
    lines += ["", "CPU is user + system time of the demo process and its finished children, on "
              f"{os.cpu_count()} logical CPUs; wall time grows when other programs share them.", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


# -- the files beside the report ----------------------------------------------------------------
TITLE = "cross-scene keypoints (simulated benchmark)"


def write_evaluation(conf: dict[str, Any], out: Path, results: list[EvalResult]) -> None:
    """``eval/results.{json,csv,md}``, ``eval/pck.png`` and its copy ``pck.png`` (linked from the report)."""
    from cyclecorr.eval.report import write_report as write_eval_report

    paths = write_eval_report(results, out / "eval", title=TITLE, extra={"demo": conf})
    shutil.copyfile(paths["plot"], out / "pck.png")


def write_heatmaps(conf: dict[str, Any], out: Path, bench: Path, dataset: EvalDataset,
                   models: dict[str, Path]) -> list[dict[str, Any]]:
    """Pick the query points from the benchmark's annotations and draw the heatmaps of every model."""
    from cyclecorr.data import sim_layout

    coco = json.loads((bench / sim_layout.ANNOTATIONS).read_text())  # objects per scene, names
    queries = pick_queries(dataset, coco, conf["heatmaps"]["queries"], conf["seed"])
    return heatmap_figures(conf, bench, queries, models, out)


def write_configs(out: Path, conf: dict[str, Any], iv_conf: dict[str, Any], ccl_conf: dict[str, Any]) -> dict[str, Path]:
    """``configs/{demo,identical,ccl}.yaml``; returns ``{label in the report: path}``."""
    config_dir = out / "configs"
    config_dir.mkdir(exist_ok=True)
    configs = {"demo": config_dir / "demo.yaml", "identical-view training": config_dir / "identical.yaml",
               "CCL training": config_dir / "ccl.yaml"}
    for p, c in zip(configs.values(), (conf, iv_conf, ccl_conf)):
        p.write_text(yaml.safe_dump(json.loads(json.dumps(c, default=str)), sort_keys=False))
    return configs


def write_summary(out: Path, report: Path, conf: dict[str, Any], timer: Timer, data: dict[str, Any],
                  results: list[EvalResult], heat: list[dict[str, Any]], runs: dict[str, dict[str, Any]]) -> Path:
    """``demo.json``: configuration, timings, every evaluated model's metrics, heatmap numbers, validation."""
    summary = {
        "report": str(report), "conf": conf, "timings": timer.stages, "total": timer.total(),
        "data": {k: str(v) if isinstance(v, Path) else v for k, v in data.items()},
        "metrics": {r.method: r.metrics["keypoints"] for r in results}, "heatmaps": heat,
        "validation": {name: r["summary"] for name, r in runs.items()},
    }
    path = out / "demo.json"
    path.write_text(json.dumps(summary, indent=2, default=str))
    return path
