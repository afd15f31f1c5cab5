"""The demo's pipeline: simulate (cached), train identical view, then CCL and collage from it, evaluate.

The data are cached under ``cache`` in folders named by their settings and a hash of them
(:func:`cache_key`), so a changed setting regenerates and a second run reuses them. A folder
counts as complete only with its ``complete.json`` marker (written last, after an atomic rename
from a ``.partial`` folder); one without it is removed and rendered again (:func:`cached`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cyclecorr.checks import check_output_dir
from cyclecorr.demo.conf import DemoError
from cyclecorr.losses import needs_correspondences, uses_image_b
from cyclecorr.ops.correspondence import DEFAULT_TEMPERATURE

if TYPE_CHECKING:
    import lightning.pytorch as pl
    from rich.console import Console
    from rich.progress import Progress

    from cyclecorr.eval.datasets import EvalDataset
    from cyclecorr.eval.matching import EvalResult
    from cyclecorr.sim import ObjectAsset
    from cyclecorr.train.recipe import Recipe

CACHE_VERSION = 1  # bump when the simulator's output for the same settings changes
MARKER = "complete.json"  # written last into a finished cache folder
OUT_MARKER = ".cyclecorr-demo"  # identifies a demo report folder (safe to overwrite)

# The paper's CCL settings; the demo checks that the resolved configuration keeps them.
PAPER_CCL = {"temperature": DEFAULT_TEMPERATURE, "quantile": 0.35, "quantile_drop": True, "variance_scaling": True}


def default_cache() -> Path:
    """``$XDG_CACHE_HOME/cyclecorr/demo``, else ``~/.cache/cyclecorr/demo``."""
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


def cached(cache: Path, kind: str, settings: dict[str, Any], build: Callable[[Path], dict[str, Any]],
           console: Console) -> tuple[Path, bool]:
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
def _require_simulator() -> list[ObjectAsset]:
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


def simulate(conf: dict[str, Any], console: Console) -> dict[str, Any]:
    """Render (or reuse) the simulator's paper-mode set (:func:`cyclecorr.sim.generate_paper`).

    Returns ``root`` (the cache folder), ``train`` (the training frames), ``true_masks`` (their true
    foreground masks: for tests, never for training), ``bench`` (the test set: other scenes, one
    image each, COCO keypoints), ``reused`` and the object names.
    """
    from cyclecorr.data import sim_layout
    from cyclecorr.sim import generate_paper
    from cyclecorr.sim.writers.paper import PAPER_VAL, paper_assets

    s, seed = conf["sim"], conf["seed"]
    cache = Path(conf["cache"]) if conf["cache"] else default_cache()
    _writable(cache, "cache folder")
    try:
        assets = paper_assets(_require_simulator())
    except ValueError as err:  # fewer than the paper mode's 12 objects: the message says what to install
        raise DemoError(str(err)) from None
    names = [a.name for a in assets]
    val_scenes = int(s["val_scenes"])
    if val_scenes == 1 or val_scenes < 0:
        raise DemoError(f"sim.val_scenes must be 0 (label-free validation) or at least 2 (labelled pairs), got {val_scenes}")
    settings = {"frames": s["train_frames"], "test": s["bench_scenes"], "size": list(s["size"]),
                "keypoints": s["keypoints"], "seed": seed, "objects": names, "val": val_scenes}

    def build(folder: Path) -> dict:
        h, w = s["size"]
        # val/: the labelled validation scenes, drawn like the test scenes but never one of them
        return generate_paper(folder, num=s["train_frames"], test=s["bench_scenes"], seed=seed, assets=assets,
                              scene_conf={"height": h, "width": w}, num_keypoints=s["keypoints"],
                              progress=conf["progress"], val=val_scenes)

    root, reused = cached(cache, "paper", settings, build, console)
    frames = root / "train"
    num = len(list(frames.glob("*.png")))
    if num != s["train_frames"]:  # a marker with missing files: do not train on a damaged set silently
        raise DemoError(f"{frames}: {num} frames but {s['train_frames']} expected; delete {root} to render it again")
    val = root / PAPER_VAL / sim_layout.ANNOTATIONS if val_scenes else None
    if val is not None and not val.is_file():
        raise DemoError(f"{val}: the labelled validation scenes are missing; delete {root} to render it again")
    return {"root": root, "train": frames, "true_masks": root / "train-masks", "bench": root / "test",
            "val": val, "reused": reused, "objects": names}


def choose_recipe(conf: dict[str, Any], data: dict[str, Any], console: Console) -> Recipe | None:
    """The recipe for the training frames, chosen as ``cyclecorr train --recipe auto`` chooses it
    (:func:`cyclecorr.train.recipe.detect_recipe`), its message printed; None: the frames ask for
    nothing (a moving camera) or ``train.recipe`` is off.

    Masks it computes go into the data's cache folder (``masks/``, reused with the data), not
    into a run folder: each demo removes its earlier runs, and both runs train on the same frames.
    """
    from cyclecorr.train.recipe import detect_recipe

    if not conf["train"]["recipe"]:
        console.print("  recipe: off (train.recipe=false): training with the configured settings only")
        return None
    recipe_log = logging.getLogger("cyclecorr.train")
    level = recipe_log.level
    recipe_log.setLevel(logging.WARNING)  # the demo prints the recipe's own line below
    try:
        recipe = detect_recipe(data["train"], data["root"], None, long_side=max(conf["train"]["size"]))
    finally:
        recipe_log.setLevel(level)
    if recipe is None:
        console.print("  recipe: the camera test found a moving camera: training with the configured settings")
    elif recipe.message:
        console.print(f"  recipe: {recipe.message}")
    return recipe


def run_presets(conf: dict[str, Any], recipe: Recipe | None) -> list[str]:
    """The presets of both runs: the demo's (``train.preset``), then the recipe's, as ``cyclecorr train`` layers them."""
    presets = [conf["train"]["preset"]]
    return presets + [p for p in (recipe.presets if recipe else []) if p not in presets]


def recipe_record(conf: dict[str, Any], recipe: Recipe | None) -> dict[str, Any]:
    """What the report and ``demo.json`` say about the recipe: presets, masks (and whether they
    were computed: ``masks.json`` there), the recipe's message."""
    masks = recipe.masks if recipe else None
    return {"presets": run_presets(conf, recipe), "masks": masks, "message": recipe.message if recipe else "",
            "masks_computed": bool(masks) and (Path(masks) / "masks.json").is_file()}


def is_cycle_loss(loss: str) -> bool:
    """Whether the loss registered as ``loss`` is a cycle loss, as it declares itself: it reads B's
    descriptors (``desc_b`` in its ``required_data_keys``) and trains on augmented views of
    unordered images, not on given correspondences (``points_b``). The paper's CCL settings
    (``PAPER_CCL``) are checked for those."""
    return uses_image_b(loss) and not needs_correspondences(loss)


def training_conf(conf: dict[str, Any], loss: str, frames: Path, out: Path, init: Path | None,
                  recipe: Recipe | None = None, keypoints: Path | None = None, kind: str = "unordered") -> dict[str, Any]:
    """The ``cyclecorr.train`` configuration of one demo run.

    As ``cyclecorr train`` layers them: the demo's preset, then the recipe's presets (e.g.
    ``fixed-camera``), then the demo's own settings and ``train.overrides``; the recipe sets
    ``data.root`` and ``data.masks``. ``keypoints``: a COCO file of labelled validation scenes
    (``validation.keypoints``, as ``cyclecorr train --val-keypoints``): the run keeps its best model
    by their AUC. ``kind="collage"``: collage-supervised training (``loss`` ``distributional``) on
    crops of ``frames`` cut out by the recipe's masks (``train.steps_collage`` steps).
    """
    from cyclecorr.conf import nested, parse_override
    from cyclecorr.train.config import build_config, check_value

    demo_train = conf["train"]
    check_value("loss.name", loss)  # a registered loss (the configuration's own check and message)
    if kind == "collage":
        steps_key = "steps_collage"
    else:  # the identical-view run is the one whose loss never looks at B
        steps_key = "steps_cycle" if uses_image_b(loss) else "steps_identical"
    steps = demo_train[steps_key]
    if steps < 1:
        raise DemoError(f"train.{steps_key} must be at least 1, got {steps}")
    if kind == "collage" and (recipe is None or not recipe.masks):
        raise DemoError("collage training needs the recipe's foreground masks (a fixed camera, train.recipe on)")
    every = max(1, steps // max(1, demo_train["validations"]))
    values = {
        "data.root": str(frames), "data.size": list(demo_train["size"]), "data.num_workers": demo_train["num_workers"],
        "loss.name": loss, "sampling.num_points": demo_train["num_points"],
        "trainer.batch_size": demo_train["batch_size"], "trainer.max_steps": steps, "trainer.batches_per_epoch": steps,
        "trainer.epochs": 1, "trainer.checkpoint_every": steps,
        "trainer.log_every": max(1, min(5, steps)), "trainer.progress_bar": False, "trainer.seed": conf["seed"],
        "out": str(out), "init": str(init) if init else None,
        "model.head_init": demo_train["head_init"], "model.freeze_batchnorm": demo_train["freeze_batchnorm"],
        "validation.every": every,
        "validation.save_models": True,  # the report evaluates the start too (validation/step=0.safetensors)
        "validation.keypoints": str(keypoints) if keypoints else None,
    }
    presets = run_presets(conf, recipe)
    if kind == "collage":  # the crops: the frames cut out by the recipe's masks
        values.update({"data.kind": "collage", "data.root": str(frames),
                       "data.collage.conf.mask_dir": str(recipe.masks)})
    elif recipe is not None:
        values.update({"data.root": recipe.root, "data.masks": recipe.masks})
    overrides = [nested(k, v) for k, v in values.items()] + [parse_override(o) for o in demo_train["overrides"]]
    resolved = build_config(presets, overrides)
    if is_cycle_loss(loss):
        changed = {k: resolved["loss"][k] for k, v in PAPER_CCL.items() if resolved["loss"][k] != v}
        if changed:
            logging.getLogger("cyclecorr.demo").warning("CCL runs with non-paper loss settings: %s", changed)
    return resolved


def _rich_steps(progress: Progress, description: str, total: int) -> pl.Callback:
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
    """Lightning's banner lines and hints and the evaluation's per-pair skips would drown the demo's own output."""
    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "lightning", "cyclecorr.eval")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    # the validation scenes' "no common visible keypoint" skips: normal in a sim benchmark (load_benchmark)
    loggers[-1].setLevel(logging.ERROR)
    with warnings.catch_warnings():
        for text in (".*does not have many workers.*", ".*weights_only.*", ".*TensorBoard.*", ".*LeafSpec.*",
                     ".*is smaller than the logging interval.*", ".*Checkpoint directory.*",
                     ".*collage: skipped.*"):  # small mask components; counted in the dataset
            warnings.filterwarnings("ignore", message=text)
        try:
            yield
        finally:
            for lg, level in zip(loggers, levels):
                lg.setLevel(level)


def train_with_progress(conf: dict[str, Any], train_conf: dict[str, Any], description: str, console: Console) -> Path:
    """One fresh training run with a rich progress bar; returns the written model's path. An earlier
    demo's run in the same folder is removed first (never resumed or reused)."""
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


def load_benchmark(conf: dict[str, Any], bench: Path) -> EvalDataset:
    """The benchmark's COCO pairs (cross-scene only by default), capped at ``eval.max_pairs``."""
    from cyclecorr.data import sim_layout
    from cyclecorr.eval.datasets import load_dataset

    # the loader names each pair without a common visible keypoint; in a sim benchmark that is normal
    eval_log = logging.getLogger("cyclecorr.eval")
    level = eval_log.level
    eval_log.setLevel(logging.ERROR)
    try:
        dataset = load_dataset("coco", bench / sim_layout.ANNOTATIONS)
    finally:
        eval_log.setLevel(level)
    dataset.cross_scene()  # one image per test scene: every pair is cross-scene already
    # one direction per image pair (A -> B, not also B -> A): the two are nearly the same test, and
    # with sources before targets no descriptor image has to wait in the evaluation's cache
    dataset.one_direction()
    dataset.limit_pairs(conf["eval"]["max_pairs"], conf["seed"])
    if not dataset.pairs:
        raise DemoError(f"{bench}: the benchmark has no usable cross-scene pair; render more scenes (sim.bench_scenes)")
    return dataset


def run_record(run: Path, steps: int, start_from: str | None = None) -> dict[str, Any]:
    """What a demo training run's validation says (``summary.json``) and its models: ``written``
    (``model.safetensors``, the kept one), ``last`` (``last.safetensors``), ``start_model`` (the
    network at step 0, ``validation/step=0.safetensors``; None when missing) and ``start_from``:
    the run whose written model it started from (None: the untrained start)."""
    summary = json.loads((run / "summary.json").read_text())
    start = run / "validation" / "step=0.safetensors"
    return {"summary": summary, "steps": steps, "written": run / "model.safetensors", "last": run / "last.safetensors",
            "start_model": start if start.is_file() else None, "start_from": start_from}


def evaluate_methods(conf: dict[str, Any], dataset: EvalDataset, models: dict[str, Path], console: Console,
                     baseline: bool = True) -> list[EvalResult]:
    """The baseline (unless ``baseline=False``) and each model on ``dataset``, at the demo's resolution."""
    from cyclecorr.eval import run_benchmark

    methods = [(conf["eval"]["baseline"], conf["eval"]["baseline"])] if baseline else []
    methods += [(label, str(path)) for label, path in models.items()]

    def done(result: EvalResult) -> None:
        console.print(f"  {result.method}: {result.metrics['num_pairs']} pairs, "
                      f"{result.metrics['num_keypoints']} keypoints, {result.timing['total']:.1f} s")

    resize = conf["eval"]["resize"] or max(conf["train"]["size"])
    return run_benchmark([name for _, name in methods], dataset, {"resize": resize}, names=[label for label, _ in methods],
                         progress=conf["progress"], strict=True, on_result=done).results
