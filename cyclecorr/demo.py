"""The main job on an embedded default: simulate, train identical-view then CCL, evaluate, report.

``run_demo(conf)`` runs five stages and returns the path of ``report.md``:

1. **Data.** The tabletop simulator (``cyclecorr.sim``) renders an unordered-RGB training set
   (one camera, objects re-arranged every frame) and a keypoint benchmark (many scenes, COCO
   keypoints). Both are cached under ``cache`` in folders named by their settings and a hash of
   them, so a changed setting regenerates and a second run reuses them. A folder counts as
   complete only with its ``complete.json`` marker (written last, after an atomic rename from a
   ``.partial`` folder); one without it is removed and rendered again.
2. **Identical-view training** (``cyclecorr.train``, ``cpu`` preset, fewer steps, smaller images).
3. **CCL training** from the identical-view weights (weights only, fresh optimizer) with the paper's
   loss settings (q = 0.35, variance scaling 1/(1+X), tau = 0.03).
4. **Evaluation** (``cyclecorr.eval``) of the untrained ImageNet features, the identical-view model
   and the CCL model on cross-scene pairs of the benchmark (object-pose and background changes).
5. **Report**: ``report.md`` (table, plot, heatmaps, statement of what the numbers show, timings),
   ``pck.png``, ``heatmap-*.png``, ``configs/*.yaml``, ``eval/results.*``, ``demo.json``.

Output folder layout (``conf["out"]``)::

    report.md  pck.png  heatmap-<model>-<k>.png  demo.json
    configs/demo.yaml  configs/identical.yaml  configs/ccl.yaml
    eval/results.{json,csv,md} eval/pck.png
    models/identical/  models/ccl/          training runs (model.safetensors, logs, checkpoints)
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
import warnings
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cyclecorr.utils import check_output_dir, merge_conf

CACHE_VERSION = 1  # bump when the simulator's output for the same settings changes
MARKER = "complete.json"  # written last into a finished cache folder
OUT_MARKER = ".cyclecorr-demo"  # identifies a demo report folder (safe to overwrite)

# The paper's CCL settings; the demo checks that the resolved configuration keeps them.
PAPER_CCL = {"temperature": 0.03, "quantile": 0.35, "quantile_drop": True, "variance_scaling": True}

default_conf: dict[str, Any] = {
    "out": "cyclecorr-demo",
    "cache": None,  # None: $XDG_CACHE_HOME/cyclecorr/demo or ~/.cache/cyclecorr/demo
    "seed": 0,
    "sim": {
        "train_frames": 200,  # unordered-RGB training frames
        "train_size": [240, 320],  # rendered size (H, W); the loader scales to train.size
        "jitter": 0.02,  # per-frame camera jitter (m): breaks the static-background shortcut (docs/method.md, Pitfalls)
        "bench_scenes": 20,
        "bench_views": 3,
        "bench_size": [240, 320],
        "keypoints": 10,  # per object
    },
    "train": {
        "preset": "cpu",
        "size": [120, 160],  # training resolution (H, W); the evaluation runs at its long side
        "steps_identical": 80,
        "steps_cycle": 80,
        "batch_size": 4,
        "num_points": 500,
        "num_workers": 1,
        # The start that measured best without labels (benchmarks/README.md): the ImageNet features
        # reduced to 64-D by PCA, their BatchNorm statistics kept. Validation keeps the best model of
        # each run, the start included, so a run that makes matching worse hands on its start.
        "head_init": "pca",
        "freeze_batchnorm": True,
        "validations": 4,  # validations per run after the start (at evenly spaced steps)
        "overrides": [],  # extra "key.sub=value" strings for both runs (cyclecorr train --set)
    },
    "eval": {
        "baseline": "imagenet-efficientnet_lite0",
        "max_pairs": 60,  # seeded sample of the cross-scene pairs
        "resize": None,  # long side of the methods' input; None: max(train.size)
        "cross_scene": True,  # only pairs of images from different scenes
    },
    "heatmaps": {"queries": 2},  # query points shown (each: target with the object, target without)
    "progress": True,
}

# Tiny: the whole pipeline in well under a minute of CPU (tests, a quick smoke run).
TINY: dict[str, Any] = {
    "sim": {"train_frames": 10, "train_size": [96, 128], "bench_scenes": 4, "bench_views": 1, "bench_size": [96, 128]},
    "train": {"size": [64, 96], "steps_identical": 2, "steps_cycle": 2, "batch_size": 2, "num_points": 64,
              "num_workers": 0},
    "eval": {"max_pairs": 4},
    "heatmaps": {"queries": 1},
}


class DemoError(ValueError):
    """A demo that cannot run as asked (unwritable folder, missing simulator); the message says why."""


def tiny_conf(conf: dict[str, Any] | None = None) -> dict[str, Any]:
    """``default_conf`` with the ``TINY`` preset, then ``conf``."""
    return merge_conf(merge_conf(default_conf, TINY), conf)


def build_conf(overrides: list[dict[str, Any]] | None = None, tiny: bool = False) -> dict[str, Any]:
    """``default_conf`` (with ``TINY`` when ``tiny``), then each override mapping in order (later wins).

    Every value is checked against the type of its default (``merge_conf(check_types=True)``):
    unknown keys are a ``KeyError``, wrongly typed values a ``ValueError``, both naming the key.
    ``cyclecorr demo`` passes its flags and each ``--set key.sub=value`` through here.
    """
    conf = tiny_conf() if tiny else merge_conf(default_conf, None)
    for override in overrides or []:
        conf = merge_conf(conf, override, check_types=True)
    return conf


def default_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "cyclecorr" / "demo"


# -- timing -------------------------------------------------------------------------------------
def _cpu_seconds() -> float:
    """CPU time (user + sys) of this process and its finished children (e.g. data-loader workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class Timer:
    """Wall and CPU seconds per named stage."""

    def __init__(self) -> None:
        self.stages: dict[str, dict[str, float]] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        wall, cpu = time.perf_counter(), _cpu_seconds()
        try:
            yield
        finally:
            self.stages[name] = {"wall_s": time.perf_counter() - wall, "cpu_s": _cpu_seconds() - cpu}

    def total(self) -> dict[str, float]:
        return {k: sum(s[k] for s in self.stages.values()) for k in ("wall_s", "cpu_s")}


# -- folders ------------------------------------------------------------------------------------
def _writable(folder: Path, what: str) -> None:
    try:
        check_output_dir(folder, what)
    except ValueError as err:
        raise DemoError(str(err)) from None


def prepare_out(out: Path) -> None:
    """Make ``out`` a writable demo folder; refuse a non-empty folder that is not an earlier demo."""
    if out.exists() and not out.is_dir():
        raise DemoError(f"the report folder {out} is a file, not a folder: choose another --out")
    if out.is_dir() and any(out.iterdir()) and not (out / OUT_MARKER).exists():
        raise DemoError(
            f"the report folder {out} is not empty and holds no earlier demo report ({OUT_MARKER} missing): "
            "choose another --out or empty it"
        )
    _writable(out, "report folder")
    (out / OUT_MARKER).write_text("cyclecorr demo report folder: `cyclecorr demo` may overwrite it\n")


def cache_key(kind: str, settings: dict[str, Any]) -> str:
    """Folder name for ``settings``: readable parts and a hash of everything."""
    blob = json.dumps({"kind": kind, "version": CACHE_VERSION, **settings}, sort_keys=True, default=str)
    digest = hashlib.sha1(blob.encode()).hexdigest()[:10]
    h, w = settings["size"]
    count = settings.get("frames", settings.get("scenes"))
    return f"{kind}-{count}-{h}x{w}-seed{settings['seed']}-{digest}"


def cached(cache: Path, kind: str, settings: dict[str, Any], build, console) -> tuple[Path, bool]:
    """The complete cache folder for ``settings``, built with ``build(folder)`` when needed.

    Returns ``(folder, reused)``. ``build`` writes into a ``.partial`` folder that is renamed only
    after it returns, and the marker (the settings) is written last, so a killed run never leaves a
    folder that passes for complete. A folder without its marker, or whose marker disagrees with
    the settings, is removed and rebuilt (and the reason printed).
    """
    folder = cache / cache_key(kind, settings)
    marker = folder / MARKER
    if folder.exists():
        try:
            recorded = json.loads(marker.read_text())
            if recorded.get("settings") == json.loads(json.dumps(settings, default=str)):
                console.print(f"  reusing cached {kind} data: {folder}")
                return folder, True
            reason = "its marker records other settings"
        except FileNotFoundError:
            reason = f"no {MARKER}: an interrupted or corrupt earlier run"
        except (OSError, ValueError) as err:
            reason = f"unreadable {MARKER} ({err})"
        console.print(f"  [yellow]cache folder {folder} is incomplete ({reason}): rendering it again[/yellow]")
        shutil.rmtree(folder)
    partial = folder.with_name(folder.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    summary = build(partial)
    (partial / MARKER).write_text(json.dumps({"settings": settings, "summary": summary}, indent=2, default=str))
    os.replace(partial, folder)
    return folder, False


# -- stages -------------------------------------------------------------------------------------
def _require_simulator():
    try:
        import pybullet  # noqa: F401
    except ImportError:
        raise DemoError(
            "the demo renders its data with the simulator, which needs pybullet: pip install pybullet "
            "(or pip install 'cyclecorr[sim]')"
        ) from None
    from cyclecorr.sim import builtin_assets

    assets = builtin_assets()
    if not assets:
        raise DemoError("the simulator found no object meshes (pybullet_data missing?)")
    return assets


def simulate(conf: dict[str, Any], console) -> dict[str, Any]:
    """Render (or reuse) the training frames and the benchmark; returns their folders and summaries."""
    from cyclecorr.sim import generate_benchmark, generate_unordered

    assets = _require_simulator()
    s, seed = conf["sim"], conf["seed"]
    cache = Path(conf["cache"]) if conf["cache"] else default_cache()
    _writable(cache, "cache folder")
    names = [a.name for a in assets]
    train_settings = {"frames": s["train_frames"], "size": list(s["train_size"]), "jitter": s["jitter"], "seed": seed,
                      "objects": names}
    bench_settings = {"scenes": s["bench_scenes"], "views": s["bench_views"], "size": list(s["bench_size"]),
                      "keypoints": s["keypoints"], "seed": seed + 1000, "objects": names}

    def build_train(folder: Path) -> dict:
        h, w = s["train_size"]
        return generate_unordered(folder / "frames", s["train_frames"], seed=seed, assets=assets,
                                  scene_conf={"height": h, "width": w}, jitter=s["jitter"], progress=conf["progress"])

    def build_bench(folder: Path) -> dict:
        h, w = s["bench_size"]
        return generate_benchmark(folder, s["bench_scenes"], views=s["bench_views"], seed=seed + 1000, assets=assets,
                                  scene_conf={"height": h, "width": w}, num_keypoints=s["keypoints"], write_masks=False,
                                  progress=conf["progress"])

    train_dir, train_reused = cached(cache, "train", train_settings, build_train, console)
    bench_dir, bench_reused = cached(cache, "bench", bench_settings, build_bench, console)
    frames = train_dir / "frames"
    num = len(list(frames.glob("*.png")))
    if num != s["train_frames"]:  # a marker with missing files: do not train on a damaged set silently
        raise DemoError(f"{frames}: {num} frames but {s['train_frames']} expected; delete {train_dir} to render it again")
    return {"train": frames, "train_reused": train_reused, "bench": bench_dir, "bench_reused": bench_reused,
            "objects": names}


def training_conf(conf: dict[str, Any], loss: str, frames: Path, out: Path, init: Path | None) -> dict[str, Any]:
    """The ``cyclecorr.train`` configuration of one demo run."""
    from cyclecorr.train.config import build_config, nested, parse_override

    t = conf["train"]
    steps = t["steps_identical"] if loss == "identical" else t["steps_cycle"]
    if steps < 1:
        raise DemoError(f"train.steps_{'identical' if loss == 'identical' else 'cycle'} must be at least 1, got {steps}")
    values = {
        "data.root": str(frames), "data.size": list(t["size"]), "data.num_workers": t["num_workers"],
        "loss.name": loss, "sampling.num_points": t["num_points"],
        "trainer.batch_size": t["batch_size"], "trainer.max_steps": steps, "trainer.batches_per_epoch": steps,
        "trainer.epochs": 1, "trainer.checkpoint_every": max(1, steps // max(1, t["validations"])),
        "trainer.log_every": max(1, min(5, steps)), "trainer.progress_bar": False, "trainer.seed": conf["seed"],
        "out": str(out), "init": str(init) if init else None,
        "model.head_init": t["head_init"], "model.freeze_batchnorm": t["freeze_batchnorm"],
        "validation.save_models": True,  # the report evaluates the start and the last model too
    }
    overrides = [nested(k, v) for k, v in values.items()] + [parse_override(o) for o in t["overrides"]]
    resolved = build_config(t["preset"], overrides)
    if loss == "cycle":
        changed = {k: resolved["loss"][k] for k, v in PAPER_CCL.items() if resolved["loss"][k] != v}
        if changed:
            logging.getLogger("cyclecorr.demo").warning("CCL runs with non-paper loss settings: %s", changed)
    return resolved


def _rich_steps(progress, description: str, total: int):
    """A Lightning callback: a rich progress bar over the training steps with the latest loss."""
    import lightning.pytorch as pl

    class RichSteps(pl.Callback):
        def on_train_start(self, trainer, module) -> None:
            self.task = progress.add_task(description, total=total)

        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
            loss = trainer.callback_metrics.get("train/loss")
            text = description if loss is None else f"{description} (loss {float(loss):.2f} px)"
            progress.update(self.task, completed=trainer.global_step, description=text)

    return RichSteps()


@contextmanager
def _quiet_lightning() -> Iterator[None]:
    """Lightning's banner lines and hints would drown the demo's own output."""
    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "lightning")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    with warnings.catch_warnings():
        for text in (".*does not have many workers.*", ".*weights_only.*", ".*TensorBoard.*", ".*LeafSpec.*",
                     ".*is smaller than the logging interval.*", ".*Checkpoint directory.*"):
            warnings.filterwarnings("ignore", message=text)
        try:
            yield
        finally:
            for lg, level in zip(loggers, levels):
                lg.setLevel(level)


def train_model(conf: dict[str, Any], train_conf: dict[str, Any], description: str, console) -> Path:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from cyclecorr.train.run import train

    out = Path(train_conf["out"])
    if out.exists():  # inside our own report folder: an earlier demo's run, never resumed
        shutil.rmtree(out)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TimeRemainingColumn())
    with Progress(*columns, console=console, disable=not conf["progress"]) as progress, _quiet_lightning():
        steps = train_conf["trainer"]["max_steps"]
        return train(train_conf, resume=None, extra_callbacks=[_rich_steps(progress, description, steps)])


def load_benchmark(conf: dict[str, Any], bench: Path):
    """The benchmark's COCO pairs (cross-scene only by default), capped at ``eval.max_pairs``."""
    from cyclecorr.eval.datasets import load_dataset

    # the loader names each pair without a common visible keypoint; in a sim benchmark that is normal
    eval_log = logging.getLogger("cyclecorr.eval")
    level = eval_log.level
    eval_log.setLevel(logging.ERROR)
    try:
        dataset = load_dataset("coco", bench / "annotations.json")
    finally:
        eval_log.setLevel(level)
    if conf["eval"]["cross_scene"]:
        dataset.cross_scene()  # the file gives each image's scene_id
    # one direction per image pair (A -> B, not also B -> A): the two are nearly the same test, and
    # with sources before targets no descriptor image has to wait in the evaluation's cache
    dataset.one_direction()
    dataset.limit_pairs(conf["eval"]["max_pairs"], conf["seed"])
    if not dataset.pairs:
        raise DemoError(f"{bench}: the benchmark has no usable cross-scene pair; render more scenes (sim.bench_scenes)")
    return dataset


def run_record(run: Path, steps: int) -> dict[str, Any]:
    """What a demo training run's validation says (``summary.json``) and its start model."""
    summary = json.loads((run / "summary.json").read_text())
    start = run / "validation" / "step=0.safetensors"
    return {"summary": summary, "steps": steps, "start_model": start if start.is_file() else None}


def evaluate_methods(conf: dict[str, Any], dataset, models: dict[str, Path], console, baseline: bool = True) -> list:
    from cyclecorr.eval import run_benchmark

    methods = [(conf["eval"]["baseline"], conf["eval"]["baseline"])] if baseline else []
    methods += [(label, str(path)) for label, path in models.items()]

    def done(result) -> None:
        console.print(f"  {result.method}: {result.metrics['num_pairs']} pairs, "
                      f"{result.metrics['num_keypoints']} keypoints, {result.timing['total']:.1f} s")

    resize = conf["eval"]["resize"] or max(conf["train"]["size"])
    return run_benchmark([name for _, name in methods], dataset, {"resize": resize}, names=[label for label, _ in methods],
                         progress=conf["progress"], strict=True, on_result=done).results


# -- heatmaps -----------------------------------------------------------------------------------
def pick_queries(dataset, coco: dict, count: int, seed: int) -> list[dict[str, Any]]:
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


def heatmap_figures(conf: dict[str, Any], bench: Path, queries: list[dict], models: dict[str, Path],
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
def _paired_auc_difference(a, b) -> tuple[float, float] | None:
    """Mean and 95% half-width of the per-keypoint AUC score difference ``a - b`` (same keypoints)."""
    from cyclecorr.eval.metrics import keypoint_auc

    if [len(e) for e in a.errors] != [len(e) for e in b.errors] or [p["name"] for p in a.pairs] != [p["name"] for p in b.pairs]:
        return None
    diff = keypoint_auc(np.concatenate(a.errors)) - keypoint_auc(np.concatenate(b.errors))
    if len(diff) < 2:
        return None
    return float(diff.mean()), float(1.96 * diff.std(ddof=1) / np.sqrt(len(diff)))


def findings(results: list, heat: list[dict], conf: dict[str, Any]) -> list[str]:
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


def validation_lines(runs: dict[str, dict[str, Any]], results: list, others: list) -> list[str]:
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


def write_report(conf: dict[str, Any], out: Path, data: dict, dataset, results: list, heat: list[dict],
                 timer: Timer, configs: dict[str, Path], validation: list[str] | None = None) -> Path:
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


# -- the whole job ------------------------------------------------------------------------------
def run_demo(conf: dict[str, Any] | None = None, console=None) -> Path:
    """Run the demo as configured (``default_conf`` merged with ``conf``); returns ``report.md``'s path."""
    from rich.console import Console

    conf = merge_conf(default_conf, conf)
    if console is None:
        console = Console()
        if not console.is_terminal:  # pipes and logs: do not squeeze the table to 80 columns
            console = Console(width=160)
    out = Path(conf["out"])
    prepare_out(out)
    timer = Timer()
    t = conf["train"]

    console.rule("[bold]1/5 data: simulator")
    with timer.stage("data (simulator)"):
        data = simulate(conf, console)

    console.rule(f"[bold]2/5 identical-view training ({t['steps_identical']} steps)")
    iv_conf = training_conf(conf, "identical", data["train"], out / "models" / "identical", None)
    with timer.stage("identical-view training"):
        iv = train_model(conf, iv_conf, "identical view", console)

    console.rule(f"[bold]3/5 CCL training from it ({t['steps_cycle']} steps)")
    ccl_conf = training_conf(conf, "cycle", data["train"], out / "models" / "ccl", iv)
    with timer.stage("CCL training"):
        ccl = train_model(conf, ccl_conf, "CCL", console)

    console.rule("[bold]4/5 evaluation: cross-scene keypoint matching")
    runs = {"identical view": run_record(iv.parent, t["steps_identical"]), "CCL": run_record(ccl.parent, t["steps_cycle"])}
    models = {f"identical-view (kept of {t['steps_identical']} steps)": iv,
              f"CCL (kept of +{t['steps_cycle']} steps)": ccl}
    # the rows of the validation table: the start (PCA head), and each run's last model
    extra = {"start (untrained, PCA head)": runs["identical view"]["start_model"],
             "identical-view, last step": iv.parent / "last.safetensors",
             "CCL, last step": ccl.parent / "last.safetensors"}
    with timer.stage("evaluation"):
        dataset = load_benchmark(conf, data["bench"])
        console.print(f"  {dataset!r}")
        results = evaluate_methods(conf, dataset, models, console)
        others = evaluate_methods(conf, dataset, {k: v for k, v in extra.items() if v is not None}, console,
                                  baseline=False)

    console.rule("[bold]5/5 report")
    with timer.stage("report (heatmaps, files)"):
        from cyclecorr.eval.report import rich_table
        from cyclecorr.eval.report import write_report as write_eval_report

        title = "cross-scene keypoints (simulated benchmark)"
        paths = write_eval_report(results, out / "eval", title=title, extra={"demo": conf})
        shutil.copyfile(paths["plot"], out / "pck.png")
        coco = json.loads((data["bench"] / "annotations.json").read_text())  # objects per scene, names
        queries = pick_queries(dataset, coco, conf["heatmaps"]["queries"], conf["seed"])
        heat = heatmap_figures(conf, data["bench"], queries, models, out)
        config_dir = out / "configs"
        config_dir.mkdir(exist_ok=True)
        configs = {"demo": config_dir / "demo.yaml", "identical-view training": config_dir / "identical.yaml",
                   "CCL training": config_dir / "ccl.yaml"}
        for p, c in zip(configs.values(), (conf, iv_conf, ccl_conf)):
            p.write_text(yaml.safe_dump(json.loads(json.dumps(c, default=str)), sort_keys=False))
    report = write_report(conf, out, data, dataset, results, heat, timer, configs, validation_lines(runs, results, others))
    summary = {
        "report": str(report), "conf": conf, "timings": timer.stages, "total": timer.total(),
        "data": {k: str(v) if isinstance(v, Path) else v for k, v in data.items()},
        "metrics": {r.method: r.metrics["keypoints"] for r in results + others}, "heatmaps": heat,
        "validation": {name: r["summary"] for name, r in runs.items()},
    }
    (out / "demo.json").write_text(json.dumps(summary, indent=2, default=str))
    console.print(rich_table(results, title))
    total = timer.total()
    console.print(f"demo finished in {total['wall_s']:.0f} s ({total['cpu_s']:.0f} s CPU); report: {report}")
    return report
