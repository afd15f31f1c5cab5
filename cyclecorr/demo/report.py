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

LABELLED = ("pck@10", "auc")  # validation scores computed on labelled keypoints (--val-keypoints)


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
START = "start (untrained, PCA head)"


def ccl_name(loss: str) -> str:
    """The report's name of the second run: ``CCL + IV`` for a loss that adds the identical-view
    term (``CombinedLoss``), else ``CCL``."""
    from cyclecorr.losses import LOSSES, CombinedLoss

    return "CCL + IV" if issubclass(LOSSES.get(loss), CombinedLoss) else "CCL"


def _written_text(summary: dict[str, Any], steps: int, plus: bool) -> str:
    written = summary.get("written", "start")
    if written == "start":
        return "its start"
    return f"{written} of {'+' if plus else ''}{steps}"


def model_rows(runs: dict[str, dict[str, Any]]) -> dict[str, tuple[str, Path]]:
    """The evaluated models, in the table's order: ``{label: (role, path)}``. Roles: ``start`` (the
    untrained network every run begins from: the PCA head on the ImageNet features, what
    ``--steps 0`` writes), and for each run ``<run> written`` (``model.safetensors``, the model its
    validation kept) and ``<run> last`` (``last.safetensors``, the network after its last step)."""
    rows: dict[str, tuple[str, Path]] = {}
    first = next(iter(runs.values()))
    if first["start_model"] is not None:
        rows[START] = ("start", Path(first["start_model"]))
    for k, (name, run) in enumerate(runs.items()):
        plus = k > 0
        steps = f"{'+' if plus else ''}{run['steps']}"
        rows[f"{name} written ({_written_text(run['summary'], run['steps'], plus)})"] = (f"{name} written", run["written"])
        rows[f"{name} last (step {steps})"] = (f"{name} last", run["last"])
    return rows


def same_weights(runs: dict[str, dict[str, Any]], rows: dict[str, tuple[str, Path]]) -> dict[str, str]:
    """``{label: label of the row with the same weights}`` for each written model that is its run's
    start (summary.json ``written: start``: IV's start is the untrained start, a later run's start
    the model its ``start_from`` run wrote) or its last step (``written: last``: no validation)."""
    label = {role: lab for lab, (role, _) in rows.items()}
    same: dict[str, str] = {}
    for name, run in runs.items():
        mine, origin = f"{name} written", start_role(runs, name)
        if run["summary"].get("written") == "start" and origin in label and mine in label:
            twin = label[origin]
            same[label[mine]] = same.get(twin, twin)
        elif run["summary"].get("written") == "last" and mine in label and f"{name} last" in label:
            same[label[mine]] = label[f"{name} last"]  # a run without validation writes its last step
    return same


def start_role(runs: dict[str, dict[str, Any]], name: str) -> str:
    """The role of the model run ``name`` started from: ``start`` for the first run, else the
    written model of its ``start_from`` run (by default the run before it)."""
    names = list(runs)
    k = names.index(name)
    origin = runs[name].get("start_from") or (names[k - 1] if k > 0 else None)
    return f"{origin} written" if k > 0 and origin else "start"


def compare(a: EvalResult, b: EvalResult, confidence: float = 0.95) -> tuple[float, float, float] | None:
    """``(mean, low, high)`` of the per-keypoint AUC score difference ``a - b`` over the same
    keypoints, with its ``confidence`` interval, cluster-robust over the pairs
    (:func:`cyclecorr.eval.metrics.paired_difference`); None when the two saw different keypoints."""
    from cyclecorr.eval.metrics import keypoint_auc, paired_difference

    if [len(e) for e in a.errors] != [len(e) for e in b.errors] or [p["name"] for p in a.pairs] != [p["name"] for p in b.pairs]:
        return None
    clusters = np.concatenate([np.full(len(e), i) for i, e in enumerate(a.errors)]) if a.errors else np.zeros(0)
    if len(clusters) < 2:
        return None
    return paired_difference(keypoint_auc(np.concatenate(a.errors)), keypoint_auc(np.concatenate(b.errors)),
                             clusters, confidence)


def verdict(d: tuple[float, float, float]) -> str:
    """``better than`` / ``worse than`` (the interval excludes 0) or ``not distinguishable from``."""
    mean, low, high = d
    return "better than" if low > 0 else "worse than" if high < 0 else "not distinguishable from"


def _difference_text(d: tuple[float, float, float]) -> str:
    mean, low, high = d
    return f"AUC difference {mean:+.3f} [{low:+.3f}, {high:+.3f}]"


def comparisons(roles: dict[str, str]) -> list[tuple[str, str]]:
    """The paired comparisons the report states, as role pairs ``(a, b)`` (``a - b``)."""
    runs = [r[: -len(" written")] for r in roles if r.endswith(" written")]
    pairs = []
    for run in runs:
        pairs += [(f"{run} written", "start"), (f"{run} written", f"{run} last"), (f"{run} last", "start")]
    pairs += [(f"{run} written", f"{runs[0]} written") for run in runs[1:]]
    pairs += [("start", "baseline"), (f"{runs[-1]} written", "baseline")] if runs else []
    return [(a, b) for a, b in pairs if a in roles and b in roles]


SAME = "the same model as"


def _same_errors(a: EvalResult, b: EvalResult) -> bool:
    return len(a.errors) == len(b.errors) and all(np.array_equal(x, y) for x, y in zip(a.errors, b.errors))


def findings(results: list[EvalResult], heat: list[dict[str, Any]], conf: dict[str, Any],
             roles: dict[str, str], runs: dict[str, dict[str, Any]] | None = None) -> list[str]:
    """Plain sentences on what the numbers show (written from the numbers, not fixed).

    ``roles``: ``baseline``, ``start``, ``<run> written``, ``<run> last`` -> the method's label;
    ``runs``: each run's record (``summary``: its summary.json), for what its validation saw.
    """
    from cyclecorr.eval.report import format_number as f

    by = {r.method: r for r in results}
    key = {r.method: r.metrics["keypoints"] for r in results}
    first = results[0]
    lines = []
    best = max(results, key=lambda r: r.metrics["keypoints"]["auc"]["mean"])
    lines.append(
        f"On {first.metrics['num_pairs']} cross-scene pairs of the test set ({first.metrics['num_keypoints']} "
        f"keypoints), the best AUC@[1..50] is {f(best.metrics['keypoints']['auc']['mean'])} ({best.method}); AUC: "
        + ", ".join(f"{r.method} {f(key[r.method]['auc']['mean'])}" for r in results) + "."
    )
    gains = {}
    for a, b in comparisons(roles):
        if roles[a] not in by or roles[b] not in by:
            continue
        if b != "baseline" and a.endswith(" written") and _same_errors(by[roles[a]], by[roles[b]]):
            gains[(a, b)] = (0.0, 0.0, 0.0)
            kept = "the run wrote its last step" if b.endswith(" last") else "validation kept its start"
            lines.append(f"{roles[a]} is {SAME} {roles[b]} ({kept}).")
            continue
        d = compare(by[roles[a]], by[roles[b]])
        if d is None:
            continue
        gains[(a, b)] = d
        lines.append(f"{roles[a]} is {verdict(d)} {roles[b]}: {_difference_text(d)} "
                     "(paired over the same keypoints, 95% interval, clustered by pair).")
    written = [a for (a, b), d in gains.items() if b == "start" and a.endswith(" written")]
    won = [roles[a] for a in written if gains[(a, "start")][1] > 0]
    trained = [a for (a, b), d in gains.items() if b == "start" and a.endswith(" last") and d[1] > 0]
    if won:
        lines.append(f"So training gave a measured gain over the untrained start, and the run wrote it: "
                     f"{', '.join(won)}.")
    elif written:
        lines.append("So no written model is measurably above the untrained start in this run.")
    for a in trained:
        run = a[: -len(" last")]
        if roles.get(f"{run} written") in won:
            continue
        summary = (runs or {}).get(run, {}).get("summary", {})
        seen = ""
        if summary.get("score") and summary.get("start") is not None and summary.get("last"):
            kind = "" if summary["score"] in LABELLED else "label-free "
            seen = (f": its {kind}{summary['score']} score went from {f(summary['start'])} at the start to "
                    f"{f(summary['last']['value'])} at step {summary['last']['step']}, while the test AUC went from "
                    f"{f(key[roles['start']]['auc']['mean'])} (untrained start) to {f(key[roles[a]]['auc']['mean'])}")
        lines.append(f"Training did give a measured gain, {roles[a]} over the untrained start, but {run}'s validation "
                     f"did not select it{seen}; the written model is {summary.get('written', 'n/a')}.")
    train_conf = conf["train"]
    lines.append(
        f"These are short CPU runs ({train_conf['steps_identical']} identical-view and {train_conf['steps_cycle']} "
        f"{ccl_name(train_conf['ccl_loss'])} steps"
        + (f", {train_conf['steps_collage']} collage steps" if runs and "collage" in runs else "")
        + f" of batch {train_conf['batch_size']} at {train_conf['size'][0]}x{train_conf['size'][1]}, against the "
        "paper's 10 epochs of 2000 steps at 480x640 on a GPU), on simulated scenes, with one seed and one "
        "test set: an interval here covers the test keypoints, not the seeds. benchmarks/README.md (paper "
        "regime) repeats the comparison over three seeds at 300 steps."
    )
    for label in dict.fromkeys(r["model"] for r in heat):
        mine = [r for r in heat if r["model"] == label]
        wider = sum(r["variance_absent"] > r["variance_present"] for r in mine)
        lines.append(
            f"Heatmaps, {label}: the matching distribution is wider in the scene without the object than in the "
            f"scene with it for {wider} of {len(mine)} query point(s) (variances in the table below)."
        )
    return lines


def decision_text(summary: dict[str, Any]) -> str:
    """Each validation's decision in words: step, score, and whether it replaced the kept model."""
    score = summary.get("score")
    parts = []
    kept = None
    for h in summary.get("history", []):
        d = h.get("decision") or {}
        value = h.get(score)
        shown = f"{value:.3f}" if isinstance(value, (int, float)) and np.isfinite(value) else "n/a"
        if d.get("replace"):
            kept = h["step"]
            what = "kept" if d.get("reason") == "first model" else "replaced the kept model"
        else:
            what = f"kept step {kept}" if kept is not None else "not kept"
        parts.append(f"step {h['step']} {shown}: {what} ({d.get('reason', 'no decision recorded')})")
    return "; ".join(parts)


def selection_lines(runs: dict[str, dict[str, Any]]) -> list[str]:
    """What each run selected and why: summary.json's sentence, its written model and the decisions."""
    lines = []
    for name, run in runs.items():
        summary = run["summary"]
        over = "labelled validation keypoints" if summary.get("score") in LABELLED else "held-out points"
        how = (f" by {summary['score']} (95% paired interval over the {over})" if summary.get("confidence")
               else f" by {summary.get('score')}")
        lines.append(f"- **{name}** wrote {summary.get('written', 'start')}{how}: {summary['sentence']}.")
        if summary.get("history"):
            lines.append(f"  Decisions: {decision_text(summary)}.")
    return lines


def validation_lines(runs: dict[str, dict[str, Any]], results: list[EvalResult], roles: dict[str, str],
                     labelled_scenes: int = 0) -> list[str]:
    """The report's validation section: each run's validation scores (start, best, last) beside the
    true test-set AUC of its start, the model it wrote and its last step, then what each run
    selected and why. ``labelled_scenes``: how many labelled validation scenes the runs had (0:
    label-free validation)."""
    from cyclecorr.eval.report import format_number as f

    auc = {r.method: r.metrics["keypoints"]["auc"]["mean"] for r in results}

    def true(role: str) -> str:
        label = roles.get(role)
        return f(auc[label]) if label in auc else "n/a"

    if labelled_scenes:
        how = (f"Each training run scored the network at the start and during training on {labelled_scenes} labelled "
               "validation scenes, rendered like the test set but none of them in it: the simulator's stand-in for "
               "the few frames a user labels with `cyclecorr annotate` and passes as `--val-keypoints` "
               "(docs/validation.md). The score is the AUC (over PCK@1..50) of their cross-scene keypoint pairs; a later model "
               "replaces the kept one only when its paired gain clears a 95% interval over those keypoints. The "
               "label-free scores of held-out frames are logged beside it (summary.json).")
    else:
        how = ("Each training run held out a share of its frames and scored the network without labels at the start "
               "and during training (docs/validation.md). With the recipe's foreground masks the score is cycle_fg "
               "(the share of foreground points whose cycle A -> B -> A^ closes within the validation radius); a later "
               "model replaces the kept one only when its paired gain clears a 95% interval.")
    lines = ["## Validation: what each run kept", "",
             how + " The run writes the kept model (model.safetensors), the start included, and its last step "
             "(last.safetensors). The test set's true AUC, which the runs never saw, shows whether the choice was "
             "right. The start of the second run is the model the first run wrote.", "",
             f"| run | {'validation' if labelled_scenes else 'label-free'} score | start | best (step) | last (step) | "
             "model written | test AUC: start | written | last |", "|---|---|---|---|---|---|---|---|---|"]
    for name, run in runs.items():
        summary = run["summary"]
        origin = start_role(runs, name)
        if not summary.get("score") or summary["score"] == "start":
            lines.append(f"| {name} | (none: {summary['sentence']}) | | | | {summary['written']} | {true(origin)} | "
                         f"{true(f'{name} written')} | {true(f'{name} last')} |")
            continue
        cells = [f(v) if v is not None else "n/a" for v in (summary["start"], summary["best"]["value"], summary["last"]["value"])]
        lines.append(
            f"| {name} | {summary['score']} | {cells[0]} | {cells[1]} ({summary['best']['step']}) | {cells[2]} ({summary['last']['step']}) "
            f"| {summary['written']} | {true(origin)} | {true(f'{name} written')} | {true(f'{name} last')} |")
    lines += ["", "What each run selected and why:", ""] + selection_lines(runs) + [""]
    return lines


def write_report(conf: dict[str, Any], out: Path, data: dict[str, Any], dataset: EvalDataset, results: list[EvalResult],
                 heat: list[dict[str, Any]], timer: Timer, configs: dict[str, Path],
                 validation: list[str] | None = None, roles: dict[str, str] | None = None,
                 recipe: dict[str, Any] | None = None, runs: dict[str, dict[str, Any]] | None = None) -> Path:
    """``report.md``: the table, the plot, what the numbers show, validation, heatmaps, data, configs, timings."""
    from cyclecorr.eval.report import markdown_table

    train_conf, sim_conf = conf["train"], conf["sim"]
    ccl = ccl_name(train_conf["ccl_loss"])
    lines = ["# cyclecorr demo report", ""]
    lines += [
        "The simulator's paper mode (one fixed top-down camera, the 12 objects shuffled every frame), the "
        f"recipe chosen from the frames, identical-view (IV) training, {ccl} training from the model IV wrote, "
        + ("collage-supervised training from it on crops of the frames cut out by the recipe's masks (no labels), "
           if runs and "collage" in runs else "")
        + "and keypoint matching on the cross-scene pairs of the paper mode's test set (other scenes). Errors are "
        f"in test-image pixels ({sim_conf['size'][0]}x{sim_conf['size'][1]}); the methods ran on images with long side "
        f"{conf['eval']['resize'] or max(train_conf['size'])}. Rows: the untrained ImageNet features, the untrained start "
        "every run begins from (PCA head), and for each run the model it wrote (chosen by its validation) and its "
        "last step.", "",
        "## Keypoint matching (mean ± std over keypoints)", "", markdown_table(results),
        "![PCK](pck.png)", "",
        "## What the numbers show", "",
    ]
    lines += [f"- {x}" for x in findings(results, heat, conf, roles or {}, runs)] + [""]
    lines += validation or []
    lines += ["## Uncertainty heatmaps", "",
              "Each figure: the query point in its source image, then the matching distribution (softmax of cosine "
              "similarities, tau 0.03) in a scene that contains the object (target 1) and in a scene that does not "
              "(target 2). The cross is the expectation, the dashed circle one standard deviation. The figure titles "
              "give variances in the pixels of the images the model saw; the table below converts them to test-image "
              "pixels. A point without a correspondence should give a spread distribution (a large variance).", "",
              "| model | query | object | variance, object present [px²] | variance, object absent [px²] | "
              "error of the expectation, present [px] | figure |", "|---|---|---|---|---|---|---|"]
    for r in heat:
        lines.append(f"| {r['model']} | {r['query']} | {r['object']} | {r['variance_present']:.0f} | "
                     f"{r['variance_absent']:.0f} | {r['error_present']:.1f} | ![]({r['figure']}) |")
    lines += ["", "## Data and recipe", ""]
    reused = "reused from the cache" if data["reused"] else "rendered now"
    lines += [
        f"- training: {sim_conf['train_frames']} unordered RGB frames ({sim_conf['size'][0]}x{sim_conf['size'][1]}, one fixed top-down "
        f"camera, the 12 objects shuffled every frame; trained at {train_conf['size'][0]}x{train_conf['size'][1]}), {reused}: "
        f"`{data['train']}` (the true masks beside it, `train-masks/`, are not used for training)",
        f"- test: {sim_conf['bench_scenes']} other scenes, one image each, {reused}: `{data['bench']}`; evaluated "
        f"{len(dataset.pairs)} cross-scene pairs, {dataset.num_points} keypoints ({len(dataset.images)} images)",
        f"- objects: {', '.join(data['objects'])}",
    ]
    if data.get("val"):
        lines.append(f"- validation: {sim_conf['val_scenes']} labelled scenes drawn like the test set, none of them in it, "
                     f"{reused}: `{data['val']}` (the runs select by their AUC; the test set stays unseen)")
    if recipe is not None:
        lines.append(f"- recipe: {recipe['message'] or 'none'}; presets {' + '.join(recipe['presets'])} (under the "
                     f"demo's own settings); masks: `{recipe['masks']}`")
    lines += ["", "## Configurations", ""]
    lines += [f"- {name}: [configs/{p.name}](configs/{p.name})" for name, p in configs.items()]
    lines += ["", "## Timings", "", "| stage | wall [s] | CPU [s] |", "|---|---|---|"]
    for name, st in timer.stages.items():
        lines.append(f"| {name} | {st['wall_s']:.1f} | {st['cpu_s']:.1f} |")
    total = timer.total()
    lines.append(f"| total | {total['wall_s']:.1f} | {total['cpu_s']:.1f} |")
    lines += ["", "CPU is user + system time of the demo process and its finished children, on "
              f"{os.cpu_count()} logical CPUs; wall time grows when other programs share them.", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


# -- the files beside the report ----------------------------------------------------------------
TITLE = "cross-scene keypoints (paper-mode test set)"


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


def write_configs(out: Path, conf: dict[str, Any], runs: dict[str, tuple[str, dict[str, Any]]]) -> dict[str, Path]:
    """``configs/demo.yaml`` and ``configs/<file>.yaml`` for each ``{label: (file, training conf)}`` of
    ``runs`` (``identical``, ``ccl``, ``collage``); returns ``{label in the report: path}``."""
    config_dir = out / "configs"
    config_dir.mkdir(exist_ok=True)
    configs = {"demo": config_dir / "demo.yaml", **{label: config_dir / f"{file}.yaml" for label, (file, _) in runs.items()}}
    for p, c in zip(configs.values(), (conf, *(c for _, c in runs.values()))):
        p.write_text(yaml.safe_dump(json.loads(json.dumps(c, default=str)), sort_keys=False))
    return configs


def write_summary(out: Path, report: Path, conf: dict[str, Any], timer: Timer, data: dict[str, Any],
                  results: list[EvalResult], heat: list[dict[str, Any]], runs: dict[str, dict[str, Any]],
                  recipe: dict[str, Any] | None = None, roles: dict[str, str] | None = None) -> Path:
    """``demo.json``: configuration, timings, every evaluated model's metrics, heatmap numbers,
    validation, the recipe, the rows' roles and the paired comparisons."""
    by = {r.method: r for r in results}
    compared = []
    for a, b in comparisons(roles or {}):
        d = compare(by[roles[a]], by[roles[b]]) if roles[a] in by and roles[b] in by else None
        if d is not None:
            same = b != "baseline" and a.endswith(" written") and _same_errors(by[roles[a]], by[roles[b]])
            compared.append({"a": roles[a], "b": roles[b], "auc_difference": d[0], "interval": [d[1], d[2]],
                             "verdict": SAME if same else verdict(d)})
    summary = {
        "report": str(report), "conf": conf, "timings": timer.stages, "total": timer.total(),
        "data": {k: str(v) if isinstance(v, Path) else v for k, v in data.items()},
        "recipe": recipe, "roles": roles or {},
        "metrics": {r.method: r.metrics["keypoints"] for r in results}, "comparisons": compared, "heatmaps": heat,
        "validation": {name: r["summary"] for name, r in runs.items()},
    }
    path = out / "demo.json"
    path.write_text(json.dumps(summary, indent=2, default=str))
    return path
