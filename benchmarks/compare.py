"""The paper's comparison on our data: train each method, evaluate all on the same test set, one table.

Sub-commands (each writes ``benchmarks/results/<name>/`` and its section of ``benchmarks/README.md``
between ``<!-- compare:begin -->`` and ``<!-- compare:end -->``):

``sim``            train on the simulator's unordered RGB set, test on cross-scene keypoints of its
                   benchmark: ImageNet, identical view (IV), CCL (from IV, weights only, fresh optimizer),
                   CCL + IV, GT-supervised (distributional loss on reprojected sim RGB-D correspondences),
                   collage-supervised (``cyclecorr.data.collage`` crops of the same RGB-D scenes).
``static``         static background: fixed top-down camera, static table, 1-3 small objects; ImageNet, IV, CCL,
                   CCL + IV without and with the remedies (foreground masks computed from the set itself
                   by ``cyclecorr.foreground``, foreground-fraction sampling, background randomisation);
                   test on object keypoints across re-arrangements of the same static scene.
``ablation``       CCL from the ``sim`` IV model with quantile q in {0.1, 0.35, 0.7, 1.0}, with and
                   without variance scaling, on the ``sim`` test set.
``sevenscenes``    train on unordered 7-Scenes frames (a frame range), test on reprojected pairs of other
                   frames (small gaps).
``generalisation`` HPatches / Oxford graf with the models trained by ``sim`` and ``sevenscenes``.
``smoke``          the smallest end-to-end configuration (seconds; used by the test).

Everything is sized by flags (``--steps``, ``--size``, ``--train-frames``, ``--test-scenes``,
``--max-pairs``, ...): the defaults are short CPU runs, scale them up with more compute.

    python benchmarks/compare.py static --steps 150
    python benchmarks/compare.py sim --steps 150
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import re
import shutil
import sys
import warnings
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
if str(ROOT / "benchmarks") not in sys.path:
    sys.path.insert(0, str(ROOT / "benchmarks"))

from common import (  # noqa: E402  (benchmarks/common.py)
    DATA,
    README,
    RESULTS,
    Clock,
    cross_scene_test,
    replace_between,
    train_keyed,
)
from reuse import config_key, keyed_conf, with_loss_semantics  # noqa: E402  (benchmarks/reuse.py)

BEGIN, END = "<!-- compare:begin -->", "<!-- compare:end -->"
SPEED_BEGIN, SPEED_END = "<!-- speed:begin -->", "<!-- speed:end -->"
IMAGENET = "imagenet-efficientnet_lite0"

log = logging.getLogger("compare")


# -- data ---------------------------------------------------------------------------------------
def sim_scene_conf(size: tuple[int, int]) -> dict[str, int]:
    return {"height": int(size[0]), "width": int(size[1])}


def once(path: Path, make: Callable[[], Any]) -> Any:
    """Run ``make`` unless ``path`` (a JSON record of an earlier run) exists; returns the record."""
    if path.exists():
        return json.loads(path.read_text())
    record = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2, default=str))
    return record


def data_dir(out: Path, a: argparse.Namespace) -> Path:
    """Generated data live in a folder named by the settings that shape them (reused when equal)."""
    jitter = f"-j{a.jitter:g}" if getattr(a, "jitter", 0.0) else ""
    scenes = f"-sc{a.train_scenes}" if getattr(a, "train_scenes", 1) > 1 else ""
    return out / "data" / f"{a.size[0]}x{a.size[1]}-f{a.train_frames}-t{a.test_scenes}-s{a.seed}{jitter}{scenes}"


def test_scenes(a: argparse.Namespace) -> int:
    return a.bench_scenes or a.test_scenes


def bench_dir(data: Path, a: argparse.Namespace) -> Path:
    """``--bench-scenes`` gives the test set its own folder, so a larger test set reuses the training runs."""
    return data / f"bench-t{a.bench_scenes}" if a.bench_scenes else data


def make_sim_sets(data: Path, a: argparse.Namespace) -> dict[str, Any]:
    """Unordered training frames, cross-scene benchmark, multi-view RGB-D scenes (same seed, size)."""
    from cyclecorr.sim import writers

    conf = sim_scene_conf(a.size)
    train = once(data / "train.json", lambda: unordered_scenes(data / "train", a, conf))
    # Test scenes use another seed than the training frames: new tables, lights and placements.
    bd = bench_dir(data, a)
    bench = once(bd / "bench.json", lambda: writers.generate_benchmark(
        bd / "bench", test_scenes(a), views=2, seed=a.seed + 1000, scene_conf=conf, progress=False))
    rgbd = None
    if a.rgbd_views > 0:
        rgbd = once(data / "rgbd.json", lambda: writers.generate_multiview(
            data / "rgbd", a.rgbd_views, scenes=a.rgbd_scenes, seed=a.seed + 2000, scene_conf=conf, progress=False))
    return {"train": train, "bench": bench, "rgbd": rgbd}


def unordered_scenes(out: Path, a: argparse.Namespace, conf: dict[str, int]) -> dict[str, Any]:
    """The unordered training set: one scene (fixed camera, objects re-arranged), or with
    ``--train-scenes K`` the frames split over K scenes (own table, light and camera each),
    merged into one folder, so B is often another scene than A."""
    from cyclecorr.sim import writers

    k = max(1, getattr(a, "train_scenes", 1))
    if k == 1:
        return writers.generate_unordered(out, a.train_frames, seed=a.seed, scene_conf=conf, jitter=a.jitter,
                                          progress=False)
    out.mkdir(parents=True, exist_ok=True)
    parts = []
    for i in range(k):
        part = out.parent / f"{out.name}-scene{i}"
        n = a.train_frames // k + (1 if i < a.train_frames % k else 0)
        parts.append(writers.generate_unordered(part, n, seed=a.seed + 100 * i, scene_conf=conf, jitter=a.jitter,
                                                progress=False))
        for frame in sorted(part.glob("frame-*.png")):
            shutil.copy2(frame, out / f"scene{i}-{frame.name}")
    return {"out": str(out), "scenes": k, "parts": parts}


def make_static_sets(data: Path, a: argparse.Namespace) -> dict[str, Any]:
    """The static-background regime: training frames (sim ``--top-down --small-objects``) and a test set of
    object keypoints in *the same static scene* with the objects re-arranged (frames never used for
    training), as COCO keypoints with one "scene" per arrangement."""
    from cyclecorr.sim import writers

    conf = sim_scene_conf(a.size)
    train = once(data / "train.json", lambda: writers.generate_unordered(
        data / "train", a.train_frames, seed=a.seed, scene_conf=conf, top_down=True, small_objects=True,
        progress=False))
    bd = bench_dir(data, a)
    bench = once(bd / "bench.json", lambda: static_benchmark(bd / "bench", test_scenes(a), a.seed, conf))
    return {"train": train, "bench": bench}


def static_benchmark(out: Path, num: int, seed: int, size_conf: dict) -> dict[str, Any]:
    """Top-down static-scene keypoint test set. The scene is built exactly as
    ``generate_unordered(top_down=True, small_objects=True, seed=seed)`` builds it (same table, light
    and objects); arrangement ``j`` draws from ``default_rng([seed, 2, j])``, which the training frames
    (``[seed, 1, i]``) never use."""
    from PIL import Image

    from cyclecorr.data import sim_layout
    from cyclecorr.sim import builtin_assets, writers
    from cyclecorr.sim.render import Camera, look_at
    from cyclecorr.sim.scene import TabletopSim

    out.mkdir(parents=True, exist_ok=True)
    (out / sim_layout.IMAGES).mkdir(exist_ok=True)
    conf = {**writers.UNORDERED_CONF, **writers.TOP_DOWN_CONF, **writers.SMALL_OBJECTS_CONF, **size_conf}
    assets = builtin_assets()
    if not assets:
        raise SystemExit("no object assets: install pybullet (pybullet_data)")
    images, annotations, fg = [], [], []
    with TabletopSim(assets, conf) as sim:
        sim.new_scene(np.random.default_rng([seed, 0]))
        camera = sim.camera(look_at(np.array([0.0, 0.0, writers.TOP_DOWN_HEIGHT]), np.zeros(3), up=np.array([0.0, 1.0, 0.0])))
        bank = writers.KeypointBank(10, sim.conf["object_scale"])
        index = {asset.name: k + 1 for k, asset in enumerate(assets)}
        for j in range(num):
            sim.rearrange(np.random.default_rng([seed, 2, j]))
            frame = sim.render(Camera(camera.K, camera.T_wc, camera.width, camera.height))
            name = sim_layout.benchmark_image_name(j, 0)
            Image.fromarray(frame["rgb"]).save(out / sim_layout.IMAGES / name)
            fg.append(float((frame["instance"] > 0).mean()))
            images.append({"id": j + 1, "file_name": f"{sim_layout.IMAGES}/{name}", "width": camera.width,
                           "height": camera.height, "scene_id": j, "view_id": 0})
            for ann in writers.annotate_view(sim, camera, frame, bank):
                kps = ann["keypoints"]
                annotations.append({
                    "id": len(annotations) + 1, "image_id": j + 1, "category_id": index[ann["asset"].name],
                    "keypoints": [round(float(x), 3) for x in kps.reshape(-1)],
                    "num_keypoints": int((kps[:, 2] > 0).sum()), "bbox": ann["bbox"], "area": ann["area"],
                    "iscrowd": 0,
                })
    categories = [{"id": k + 1, "name": asset.name, "keypoints": [f"kp{i}" for i in range(10)], "skeleton": []}
                  for k, asset in enumerate(assets)]
    coco = {"info": {"pixel_origin": "center", "description": "static top-down test set (compare.py)"},
            "images": images, "annotations": annotations, "categories": categories}
    (out / sim_layout.ANNOTATIONS).write_text(json.dumps(coco))
    return {"images": num, "annotations": len(annotations), "mean_foreground_fraction": float(np.mean(fg)),
            "annotations_file": str(out / sim_layout.ANNOTATIONS)}


def unchanged_fraction(train_dir: Path, pairs: int = 200, tolerance: int = 8, seed: int = 0) -> float:
    """Mean fraction of pixels that are the same (every channel within ``tolerance`` of 255) in two
    random frames of a training set: how much of B is a copy of A's background (the overlap that
    lets a cycle A -> B -> A^ be closed through the static scene)."""
    from cyclecorr.data.images import load_image

    files = sorted(train_dir.glob("*.png"))
    if len(files) < 2:
        return float("nan")
    rng = np.random.default_rng(seed)
    cache: dict[int, np.ndarray] = {}

    def image(i: int) -> np.ndarray:
        if i not in cache:
            cache[i] = load_image(files[i]).astype(np.int16)
        return cache[i]

    same = []
    for _ in range(pairs):
        i, j = rng.choice(len(files), 2, replace=False)
        same.append(float((np.abs(image(i) - image(j)).max(-1) <= tolerance).mean()))
    return float(np.mean(same))


def masks_from_set(train_dir: Path, mask_dir: Path, true_dir: Path | None) -> dict[str, Any]:
    """Foreground masks from the training set itself (median background), and their IoU with the
    simulator's true masks (which are used for nothing else)."""
    from cyclecorr.foreground import compute_masks, read_mask

    def make() -> dict[str, Any]:
        summary = compute_masks(train_dir, mask_dir)
        ious = []
        if true_dir is not None and true_dir.is_dir():
            for p in sorted(train_dir.glob("*.png")):
                est, true = read_mask(mask_dir / p.name), read_mask(true_dir / p.name)
                union = (est | true).sum()
                ious.append(float((est & true).sum() / union) if union else 1.0)
        keep = {k: summary[k] for k in ("fixed_camera", "stability", "shift", "mean_foreground_fraction") if k in summary}
        if ious:
            keep.update(iou_mean=float(np.mean(ious)), iou_median=float(np.median(ious)), iou_min=float(np.min(ious)))
        return keep

    return once(mask_dir.parent / "masks_summary.json", make)


# -- training -----------------------------------------------------------------------------------
# A training is configured by a list of override mappings over the ``cpu`` preset, later ones
# winning: ``build_config`` merges each in turn and rejects unknown keys and bad values.
Overrides = list[dict[str, Any]]


def base_overrides(a: argparse.Namespace, steps: int) -> Overrides:
    """The settings every training of the invocation shares, then its ``--set`` options."""
    base = {
        "data": {"size": list(a.size), "num_workers": 0},
        "sampling": {"num_points": a.points},
        "optim": {"lr": a.lr},
        "trainer": {"batch_size": a.batch, "batches_per_epoch": steps, "epochs": 1, "max_steps": steps,
                    "checkpoint_every": max(steps, 1), "log_every": 1, "progress_bar": False, "seed": a.seed},
    }
    return [base, *global_sets(a)]


def global_sets(a: argparse.Namespace) -> Overrides:
    """``--set key.sub=value`` options (the syntax of ``cyclecorr train --set``): every training."""
    from cyclecorr.conf import parse_override

    return [parse_override(item) for item in a.set]


def unordered(train_dir: Path, loss: str, init: str | None = None) -> dict[str, Any]:
    """The data and loss of an unordered-RGB training (``init``: start from these weights)."""
    return {"data": {"root": str(train_dir), "kind": "unordered"}, "loss": {"name": loss}, "init": init}


PCA_LABEL = "ImageNet features, PCA head to 64-D (untrained)"


def untrained_rows(runs: Path, train_dir: Path, a: argparse.Namespace) -> dict[str, str]:
    """The untrained baselines of a table: ImageNet features, and with ``head_init=pca`` the PCA start."""
    start = pca_start(runs / "pca_start", train_dir, a)
    return {"ImageNet features (untrained)": IMAGENET, **({PCA_LABEL: start["model"]} if start else {})}


def pca_start(run_dir: Path, train_dir: Path, a: argparse.Namespace) -> dict[str, Any] | None:
    """With ``--set model.head_init=pca``: the network as the identical-view run starts it (ImageNet
    backbone, head = PCA of its features on the first training batches), written by the same
    training with 0 steps: the row that tells "64 dimensions" apart from "training"."""
    from cyclecorr.train.config import build_config

    overrides = [*base_overrides(a, a.steps), unordered(train_dir, "identical"), {"trainer": {"max_steps": 0}}]
    if build_config("cpu", overrides)["model"]["head_init"] != "pca":
        return None
    return train_or_reuse(run_dir, overrides)


def run_key(conf: dict[str, Any], section: Path) -> str:
    """What decides a training's result: its configuration without the output folder, with paths
    inside the results section written relative to it (a section's data are generated from its
    settings, so a copied run folder is reused in another section with equal settings), and the
    initial weights named by the key of the run that made them (and, for a loss whose meaning
    changed in the code, ``reuse.LOSS_SEMANTICS``)."""
    settings = keyed_conf({k: v for k, v in conf.items() if k != "out"})
    init = settings.get("init")
    if init and (Path(init).parent / "done.json").exists():
        settings["init"] = "run:" + json.loads((Path(init).parent / "done.json").read_text())["key"]
    # a loss whose meaning changed in the code
    settings = with_loss_semantics(settings, (settings.get("loss") or {}).get("name"))
    text = json.dumps(settings, sort_keys=True, default=str).replace(str(section), "<section>")
    return config_key(json.loads(text))


def train_or_reuse(run_dir: Path, overrides: Overrides, dataset: torch.utils.data.Dataset | None = None,
                   keep_checkpoints: bool = False) -> dict[str, Any]:
    """Train once (a finished run with the same configuration is reused); returns a record with the
    model path, time and a summary of the logged diagnostics.

    ``dataset``: a training set the config cannot describe (7-Scenes frame ranges, several sim
    RGB-D scenes), handed to ``train()``. ``keep_checkpoints``: keep the training checkpoints (by
    default only the exported model is kept; weights + AdamW states are large)."""
    from cyclecorr.train.config import build_config

    conf = build_config("cpu", [*overrides, {"out": str(run_dir)}])
    key = run_key(conf, run_dir.parent.parent)

    def describe(run: Path) -> dict[str, Any]:
        return {"loss": conf["loss"]["name"], "init": conf["init"], "diagnostics": diagnostics(run)}

    return train_keyed(conf, key, dataset=dataset, keep_checkpoints=keep_checkpoints, describe=describe)


def diagnostics(run_dir: Path) -> dict[str, dict[str, float]]:
    """Means of the logged training scalars over the first and the last fifth of the steps."""
    import csv

    files = sorted((run_dir / "csv").glob("version_*/metrics.csv"))
    if not files:
        return {}
    with open(files[-1]) as f:
        rows = list(csv.DictReader(f))
    out: dict[str, dict[str, float]] = {}
    for col in rows[0].keys() if rows else []:
        if not col.startswith("train/"):
            continue
        vals = np.array([float(r[col]) for r in rows if r.get(col) not in (None, "")])
        if len(vals) == 0:
            continue
        k = max(1, len(vals) // 5)
        out[col[len("train/"):]] = {"first": float(vals[:k].mean()), "last": float(vals[-k:].mean())}
    return out


def remedy_overrides(mask_dir: Path, a: argparse.Namespace) -> dict[str, Any]:
    """The static-background remedies: computed masks, foreground sampling, background randomisation."""
    return {"data": {"masks": str(mask_dir)}, "sampling": {"foreground_fraction": a.fg_fraction},
            "background": {"randomize": a.bg_randomize, "replacement": "textures", "foreground_cycle": a.fg_cycle}}


def unordered_suite(runs: Path, train_dir: Path, a: argparse.Namespace, extra: dict[str, Any] | None = None,
                    suffix: str = "", label: str = "") -> dict[str, dict[str, Any]]:
    """IV, then CCL and CCL + IV started from the IV weights (fresh optimizer); ``extra`` on top of each."""
    def conf(loss: str, steps: int, init: str | None = None) -> Overrides:
        return [*base_overrides(a, steps), unordered(train_dir, loss, init), *([extra] if extra else [])]

    keep = a.keep_checkpoints
    iv = train_or_reuse(runs / f"iv{suffix}", conf("identical", a.steps), keep_checkpoints=keep)
    out = {f"identical view{label}": iv, f"CCL{label}": train_or_reuse(runs / f"ccl{suffix}", conf("cycle", a.ccl_steps, iv["model"]), keep_checkpoints=keep)}
    if getattr(a, "combined", True):
        out[f"CCL + identical view{label}"] = train_or_reuse(runs / f"ccl_iv{suffix}", conf("cycle+identical", a.ccl_steps, iv["model"]),
                                                                keep_checkpoints=keep)
    return out


def rgbd_dataset(roots: list[Path], a: argparse.Namespace, frames: range | None = None) -> torch.utils.data.Dataset:
    """GT-supervised training pairs of several RGB-D folders (a frame range), by depth reprojection."""
    import torch

    from cyclecorr.data.rgbd import RGBDCorrespondenceDataset

    length = a.steps * a.batch
    parts = [RGBDCorrespondenceDataset(str(r), {"size": tuple(a.size), "num_points": a.points,
                                                "gap_range": tuple(a.gt_gaps), "frames": frames,
                                                "length": max(1, length // len(roots)), "seed": a.seed})
             for r in roots]
    return parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)


def supervised(run_dir: Path, a: argparse.Namespace, data: dict[str, Any],
               dataset: torch.utils.data.Dataset | None = None) -> dict[str, Any]:
    """Distributional-loss training on ``data`` (a ``data`` section), or on ``dataset`` when given."""
    overrides = [*base_overrides(a, a.steps), {"data": data, "loss": {"name": "distributional"}}]
    return train_or_reuse(run_dir, overrides, dataset, keep_checkpoints=a.keep_checkpoints)


# -- evaluation and report ----------------------------------------------------------------------
def evaluate_all(methods: dict[str, str], dataset, resize: int | None = None) -> list:
    from cyclecorr.eval import run_benchmark

    def done(r) -> None:
        m = r.metrics["keypoints"]
        log.info("%s: PCK@10 %.3f AUC %.3f (%.0f s)", r.method, m["pck@10"]["mean"], m["auc"]["mean"], r.timing["total"])

    return run_benchmark(list(methods.values()), dataset, {"resize": resize}, names=list(methods), progress=False,
                         strict=True, on_result=done).results


def write_outputs(out: Path, name: str, results: list, extra: dict[str, Any]) -> str:
    from cyclecorr.eval.report import markdown_table, write_report

    write_report(results, out / "eval", title=name)
    table = markdown_table(results)
    summary = {"name": name, **extra,
               "methods": {r.method: {k: r.metrics["keypoints"][k] for k in r.metrics["keypoints"]
                                      if isinstance(r.metrics["keypoints"][k], dict)} for r in results},
               "dataset": results[0].dataset if results else None}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    (out / "table.md").write_text(table)
    return table


def update_readme(readme: Path, section: str, body: str) -> None:
    """Replace (or append) ``section`` inside the compare markers; nothing outside them changes."""
    readme.parent.mkdir(parents=True, exist_ok=True)
    if not readme.exists():
        readme.write_text(f"# Benchmarks\n\n## Speed and memory\n\n{SPEED_BEGIN}\n{SPEED_END}\n\n"
                          f"## The paper's comparison on our data\n\n{BEGIN}\n{END}\n")
    text = readme.read_text()  # re-read right before the edit: another script writes the speed part
    if BEGIN not in text or END not in text:
        text = text.rstrip("\n") + f"\n\n## The paper's comparison on our data\n\n{BEGIN}\n{END}\n"
    block = text.split(BEGIN, 1)[1].split(END, 1)[0]
    start, stop = f"<!-- compare:section {section} -->", f"<!-- compare:section-end {section} -->"
    block = replace_between(block, start, stop, body)
    readme.write_text(replace_between(text, BEGIN, END, block))


def diag_table(records: dict[str, dict[str, Any]]) -> str:
    """Logged training diagnostics (first fifth -> last fifth of the steps)."""
    cols = ["error", "error_all", "kept_fraction", "variance", "weight", "fg/sampled_fraction", "fg/kept_fraction",
            "fg/variance_fg", "fg/variance_bg", "restricted_fraction"]

    def get(d: dict, c: str):  # the combined loss logs its cycle term as cycle/<name>
        return d.get(c) or d.get(f"cycle/{c}")

    present = [c for c in cols if any(get(r.get("diagnostics", {}), c) for r in records.values())]
    lines = ["| run | steps | wall / CPU s | " + " | ".join(present) + " |", "|---" * (len(present) + 3) + "|"]
    for label, r in records.items():
        d = r.get("diagnostics", {})
        cells = [f"{get(d, c)['first']:.3g} → {get(d, c)['last']:.3g}" if get(d, c) else "" for c in present]
        lines.append(f"| {label} | {r['steps']} | {r['wall_s']:.0f} / {r['cpu_s']:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


_ARGV: list[str] = []  # the arguments of this run, for the README


def command_line() -> str:
    import shlex

    return "python benchmarks/compare.py " + " ".join(shlex.quote(x) for x in _ARGV)


def section_text(title: str, a: argparse.Namespace, clock: dict[str, float], table: str, notes: str,
                 records: dict[str, dict[str, Any]] | None = None) -> str:
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    if a.name != a.experiment:
        title += f" (`{a.name}`)"
    parts = [f"### {title}", "", "```", command_line(), "```", "",
             f"{date}; this invocation: wall {clock['wall_s']:.0f} s, CPU {clock['cpu_s']:.0f} s (2 shared cores)"
             + (f"; training of all rows (reused runs included): wall {sum(r['wall_s'] for r in records.values()):.0f} s, "
                f"CPU {sum(r['cpu_s'] for r in records.values()):.0f} s" if records else "") + "; "
             f"outputs in `{display_path(a.results / a.name)}/`. {settings_line(a)}", "", table.strip(), ""]
    if records:
        parts += ["Training diagnostics (mean over the first fifth → last fifth of the steps; error in "
                  "input pixels, variance in stride-8 cells²):", "", diag_table(records).strip(), ""]
    if notes:
        parts += [notes.strip(), ""]
    return "\n".join(parts)


def display_path(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def settings_line(a: argparse.Namespace) -> str:
    sets = a.set
    return (f"EfficientNet-Lite0 (ImageNet init), {a.size[0]}x{a.size[1]}, batch {a.batch}, N={a.points}, "
            f"AdamW lr {a.lr:g}, IV/supervised {a.steps} steps, CCL phases {a.ccl_steps} steps, seed {a.seed}"
            + (", every training with " + ", ".join(f"`{x}`" for x in sets) if sets else "") + ". "
            "**Very short CPU runs**: read the numbers as a smoke-level comparison, not as the paper's result.")


# -- experiments --------------------------------------------------------------------------------
def run_sim(a: argparse.Namespace) -> str:
    out = a.results / a.name
    clock = Clock()
    dd = data_dir(out, a)
    sets = make_sim_sets(dd, a)
    runs = out / "runs"
    records = unordered_suite(runs, dd / "train", a)
    notes = []
    if sets["rgbd"] is not None:
        scenes = sorted((dd / "rgbd").glob("scene-*"))
        records["GT-supervised (sim RGB-D reprojection)"] = supervised(
            runs / "gt", a, {"root": "(dataset given by compare.py)", "kind": "rgbd"}, rgbd_dataset(scenes, a))
        if a.collage:
            try:
                records["collage-supervised"] = supervised(
                    runs / "collage", a, {"root": str(dd / "rgbd"), "kind": "collage", "collage": {"num_points": a.points}})
            except Exception as exc:  # the baseline is optional: report why it is missing
                notes.append(f"collage-supervised not run: {type(exc).__name__}: {exc}")
    test = cross_scene_test(Path(sets["bench"]["annotations_file"]), a.max_pairs, a.seed)
    results = evaluate_all({**untrained_rows(runs, dd / "train", a), **{k: r["model"] for k, r in records.items()}}, test)
    same = unchanged_fraction(dd / "train")
    c = clock()
    table = write_outputs(out, a.name, results, {"clock": c, "runs": records, "sets": sets, "args": vars_of(a),
                                                 "unchanged_pixel_fraction": same})
    notes.insert(0, f"Test: {len(test.pairs)} cross-scene pairs, {test.num_points} keypoints of the sim benchmark "
                 f"({test_scenes(a)} scenes x 2 views, seed {a.seed + 1000}); training: {a.train_frames} unordered "
                 f"frames (seed {a.seed}"
                 + (f", split over {a.train_scenes} scenes with their own table, light and camera" if a.train_scenes > 1 else "")
                 + "), camera "
                 + (f"jittered by about {a.jitter:g} m per frame" if a.jitter else "fixed (the simulator's default)")
                 + f", {same:.0%} of the pixels unchanged between two random training frames"
                 + (f"; GT-supervised: {a.rgbd_scenes} multi-view scenes x {a.rgbd_views} views, gaps "
                    f"{a.gt_gaps[0]}-{a.gt_gaps[1]}" if a.rgbd_views else "; no supervised baselines (--rgbd-views 0)")
                 + (". Collage-supervised: crops of the same RGB-D scenes on random textures "
                    "(`data.kind = collage`, `cyclecorr.data.collage.CollageDataset`)." if a.rgbd_views and a.collage
                    else "."))
    text = section_text("Simulator: unordered RGB training, cross-scene keypoints", a, c, table, "\n\n".join(notes), records)
    print(table)
    return text


def failure_modes(results: list, dataset, annotations_file: Path, tolerance: float = 10.0) -> str:
    """Where the wrong matches of object keypoints land (the static-background failure): a markdown table.

    Per keypoint whose prediction is more than ``tolerance`` px off: *old position* when the
    prediction is within ``tolerance`` of the keypoint's location in the *source* image while the
    object moved further than that (the static-scene shortcut: the background where the object
    was); else *same object* / *other object* when it lies in the target's annotated box of the
    same / of another object (1 px margin); else *background*. Fractions of all evaluated keypoints."""
    coco = json.loads(Path(annotations_file).read_text())
    boxes: dict[str, list] = defaultdict(list)
    for ann in coco["annotations"]:
        boxes[str(ann["image_id"])].append((str(ann["category_id"]), ann["bbox"]))
    rows = ["| Method | correct (≤ 10 px) | wrong: old position | wrong: same object | wrong: other object | "
            "wrong: background |", "|---|---|---|---|---|---|"]
    for r in results:
        counts = np.zeros(5)
        for row, predicted, err in zip(r.pairs, r.predictions, r.errors):
            pair = dataset.pairs[row["pair_index"]]
            moved = np.linalg.norm(pair.points_target - pair.points_source, axis=1) > tolerance
            at_old = np.linalg.norm(predicted - pair.points_source, axis=1) <= tolerance
            same, other = np.zeros(len(predicted), bool), np.zeros(len(predicted), bool)
            for category, (x, y, w, h) in boxes[str(pair.target)]:
                inside = ((predicted[:, 0] >= x - 1) & (predicted[:, 0] <= x + w + 1)
                          & (predicted[:, 1] >= y - 1) & (predicted[:, 1] <= y + h + 1))
                if category == str(pair.object_id).partition("/")[0]:
                    same |= inside
                else:
                    other |= inside
            wrong = err > tolerance
            old = wrong & moved & at_old
            same &= wrong & ~old
            other &= wrong & ~old & ~same
            counts += [(~wrong).sum(), old.sum(), same.sum(), other.sum(), (wrong & ~old & ~same & ~other).sum()]
        f = counts / max(counts.sum(), 1)
        rows.append(f"| {r.method} | " + " | ".join(f"{v:.3f}" for v in f) + " |")
    return "\n".join(rows)


def run_static(a: argparse.Namespace) -> str:
    out = a.results / a.name
    clock = Clock()
    dd = data_dir(out, a)
    sets = make_static_sets(dd, a)
    train_dir = dd / "train"
    masks = masks_from_set(train_dir, dd / "masks_est", dd / "train-masks")
    runs = out / "runs"
    plain = unordered_suite(runs, train_dir, a)
    remedied = unordered_suite(runs, train_dir, a, remedy_overrides(dd / "masks_est", a), "_fg", " + remedies")
    records = {**plain, **remedied}
    test = cross_scene_test(Path(sets["bench"]["annotations_file"]), a.max_pairs, a.seed)
    methods = untrained_rows(runs, train_dir, a)
    for k in ("identical view", "CCL", "CCL + identical view"):
        methods[k] = plain[k]["model"]
        methods[k + " + remedies"] = remedied[k + " + remedies"]["model"]
    results = evaluate_all(methods, test)
    same = unchanged_fraction(train_dir)
    failures = failure_modes(results, test, Path(sets["bench"]["annotations_file"]))
    c = clock()
    table = write_outputs(out, a.name, results, {"clock": c, "runs": records, "sets": sets, "masks": masks,
                                                 "args": vars_of(a), "unchanged_pixel_fraction": same,
                                                 "failure_modes": failures})
    notes = (f"Regime: `cyclecorr sim unordered --top-down --small-objects` ({a.train_frames} frames, mean true "
             f"foreground {sets['train']['mean_foreground_fraction']:.1%} of the image, {same:.0%} of the pixels unchanged "
             f"between two random frames). Test: {len(test.pairs)} pairs "
             f"({test.num_points} object keypoints) between {test_scenes(a)} further arrangements of the same static "
             f"scene (frames never trained on). Remedies: masks from `cyclecorr.foreground.compute_masks` on the "
             f"training set itself (fixed camera detected: {masks.get('fixed_camera')}, stability "
             f"{masks.get('stability', float('nan')):.3f}, mean foreground {masks.get('mean_foreground_fraction', float('nan')):.1%}, "
             f"IoU with the simulator's true masks mean {masks.get('iou_mean', float('nan')):.2f} / min "
             f"{masks.get('iou_min', float('nan')):.2f}; the true masks are used only for this IoU), "
             f"`sampling.foreground_fraction={a.fg_fraction}`, `background.randomize={a.bg_randomize}` (textures)"
             + (", `background.foreground_cycle=true`. " if a.fg_cycle else ". ")
             + "With remedies every phase uses them (IV + remedies is the init of CCL + remedies).\n\n"
             "Where the wrong matches land (fractions of all object keypoints; *old position*: within 10 px of "
             "the keypoint's place in the source image although the object moved, i.e. the static-scene "
             "shortcut; *same* / *other object*: inside the target's annotated box of that object / of another one):\n\n" + failures)
    text = section_text("Static background: fixed top-down camera, small objects", a, c, table, notes, records)
    print(table)
    return text


def run_ablation(a: argparse.Namespace) -> str:
    """CCL from the sim IV model; q and variance scaling varied; sim test set."""
    sim_out = a.results / a.sim_name
    iv_done = sim_out / "runs" / "iv" / "done.json"
    if not iv_done.exists():
        raise SystemExit(f"run `compare.py sim` first (needs {iv_done})")
    iv = json.loads(iv_done.read_text())
    train_dir = Path(json.loads((sim_out / "summary.json").read_text())["sets"]["train"]["out"])
    out = a.results / a.name
    clock = Clock()
    records: dict[str, dict[str, Any]] = {}
    for q in a.quantiles:
        for scaling in (True, False):
            overrides = [*base_overrides(a, a.ccl_steps), unordered(train_dir, "cycle", iv["model"]),
                         {"loss": {"quantile": q, "variance_scaling": scaling}}]
            label = f"CCL q={q:g}, " + ("1/(1+X) scaling" if scaling else "no scaling")
            records[label] = train_or_reuse(out / "runs" / f"q{q:g}_{'s' if scaling else 'n'}", overrides,
                                            keep_checkpoints=a.keep_checkpoints)
    test = cross_scene_test(Path(json.loads((sim_out / "summary.json").read_text())["sets"]["bench"]["annotations_file"]), a.max_pairs, a.seed)
    results = evaluate_all({"identical view (init)": iv["model"], **{k: r["model"] for k, r in records.items()}}, test)
    c = clock()
    table = write_outputs(out, a.name, results, {"clock": c, "runs": records, "args": vars_of(a)})
    notes = (f"Same data and test pairs as `{a.sim_name}` ({len(test.pairs)} cross-scene pairs). Every row starts "
             "from that run's IV model (weights only, fresh optimizer); variance unit: stride-8 cells² (default).")
    text = section_text("Ablation: quantile q and variance scaling (simulator)", a, c, table, notes, records)
    print(table)
    return text


def parse_variant(text: str) -> tuple[str, int | None, Overrides]:
    """``LABEL:key.sub=value,...`` (``steps=N`` sets the training length) -> (label, steps, overrides);
    each item is read as ``cyclecorr train --set`` reads it."""
    from cyclecorr.conf import nested, parse_key_value

    label, _, items = text.partition(":")
    steps, over = None, []
    for item in filter(None, items.split(",")):
        key, value = parse_key_value(item, "--variant")
        if key == "steps":
            steps = int(value)
        else:
            over.append(nested(key, value))
    return label, steps, over


def run_variants(a: argparse.Namespace) -> str:
    """Why CCL does (not) beat IV: CCL from the sim IV model with one setting changed per row."""
    sim_out = a.results / a.sim_name
    summary = json.loads((sim_out / "summary.json").read_text())
    iv = summary["runs"]["identical view"]
    out = a.results / a.name
    clock = Clock()
    records: dict[str, dict[str, Any]] = {}
    for text in a.variant:
        label, steps, over = parse_variant(text)
        train_dir = summary["sets"]["train"]["out"]
        overrides = [*base_overrides(a, steps or a.ccl_steps), unordered(train_dir, "cycle", iv["model"]), *over]
        records[label] = train_or_reuse(out / "runs" / re.sub(r"[^A-Za-z0-9_.=-]+", "_", label), overrides,
                                        keep_checkpoints=a.keep_checkpoints)
    test = cross_scene_test(Path(summary["sets"]["bench"]["annotations_file"]), a.max_pairs, a.seed)
    results = evaluate_all({"identical view (init)": iv["model"], **{k: r["model"] for k, r in records.items()}}, test)
    c = clock()
    table = write_outputs(out, a.name, results, {"clock": c, "runs": records, "args": vars_of(a)})
    notes = (f"Same data and {len(test.pairs)} test pairs as `{a.sim_name}`. Each row continues from that run's IV "
             "model (weights only, fresh optimizer) with one change: " + "; ".join(f"`{v}`" for v in a.variant) + ".")
    text = section_text("Investigation: CCL variants from the same IV model (simulator)", a, c, table, notes, records)
    print(table)
    return text


def run_sevenscenes(a: argparse.Namespace) -> str:
    from cyclecorr.eval.datasets import load_dataset

    root = DATA / "sevenscenes"
    if not root.is_dir():
        raise SystemExit(f"no 7-Scenes data at {root}")
    out = a.results / a.name
    clock = Clock()
    lo, hi = a.train_range
    listing = out / "data" / "train_frames.txt"
    listing.parent.mkdir(parents=True, exist_ok=True)
    frames = sorted(p for p in root.glob("frame-*.color.*") if lo <= int(p.name[6:12]) < hi)
    listing.write_text("\n".join(str(p) for p in frames) + "\n")
    runs = out / "runs"
    records = unordered_suite(runs, listing, a)
    records["GT-supervised (7-Scenes reprojection)"] = supervised(
        runs / "gt", a, {"root": "(dataset given by compare.py)", "kind": "rgbd"}, rgbd_dataset([root], a, range(lo, hi)))
    tlo, thi = a.test_range
    test = load_dataset("rgbd", root, gaps=tuple(a.test_gaps), max_pairs=a.max_pairs, frames=range(tlo, thi),
                        seed=a.seed)
    results = evaluate_all({**untrained_rows(runs, listing, a), **{k: r["model"] for k, r in records.items()}},
                           test, resize=max(a.size))
    c = clock()
    table = write_outputs(out, a.name, results, {"clock": c, "runs": records, "args": vars_of(a)})
    notes = (f"Training: {len(frames)} unordered frames {lo}-{hi - 1} of `../shared/data/sevenscenes` (kitchen); "
             f"GT-supervised on the same frames (gaps {a.gt_gaps[0]}-{a.gt_gaps[1]}). Test: {len(test.pairs)} pairs of "
             f"frames {tlo}-{thi - 1} (never trained on), gaps {list(a.test_gaps)}, {test.num_points} reprojected "
             f"points; methods run at long side {max(a.size)}, errors in original 640x480 pixels. The ground truth "
             "itself is off by a few pixels at these gaps (docs/rgbd.md), so PCK@3 is bounded.")
    text = section_text("7-Scenes: unordered frames, reprojected test pairs", a, c, table, notes, records)
    print(table)
    return text


def run_generalisation(a: argparse.Namespace) -> str:
    from cyclecorr.eval.datasets import load_dataset
    from cyclecorr.eval.report import markdown_table

    out = a.results / a.name
    clock = Clock()
    methods = {"ImageNet features (untrained)": IMAGENET}
    for src in a.models_from:
        summary = a.results / src / "summary.json"
        if not summary.exists():
            log.warning("no %s: run `compare.py %s` first; skipped", summary, src)
            continue
        start = a.results / src / "runs" / "pca_start" / "model.safetensors"
        if start.exists():
            methods[f"{PCA_LABEL} [{src}]"] = str(start)
        for label, r in json.loads(summary.read_text())["runs"].items():
            methods[f"{label} [{src}]"] = r["model"]
    tables, all_results = [], []
    for fmt, folder in (("hpatches", "hpatches"), ("oxford", "oxford_graf")):
        if not (DATA / folder).is_dir():
            tables.append(f"{fmt}: no data at {DATA / folder}")
            continue
        ds = load_dataset(fmt, DATA / folder, grid_step=a.grid_step)
        results = evaluate_all(methods, ds, resize=a.resize)
        all_results += results
        tables.append(f"**{fmt}** ({len(ds.pairs)} pairs, {ds.num_points} grid points every {a.grid_step} px, methods "
                      f"at long side {a.resize}, errors in original pixels):\n\n" + markdown_table(results))
    c = clock()
    write_outputs(out, a.name, all_results, {"clock": c, "args": vars_of(a)})
    (out / "table.md").write_text("\n\n".join(tables))
    text = section_text("Generalisation: HPatches and Oxford graf", a, c, "\n\n".join(tables),
                        f"Models from {', '.join(a.models_from)} (trained at {a.size[0]}x{a.size[1]}).")
    print("\n\n".join(tables))
    return text


def vars_of(a: argparse.Namespace) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(a).items() if k != "func"}


# -- command line -------------------------------------------------------------------------------
def size_arg(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)x(\d+)", text)
    if not m:
        raise argparse.ArgumentTypeError(f"size must look like HxW (e.g. 120x160), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def range_arg(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+):(\d+)", text)
    if not m or int(m.group(1)) >= int(m.group(2)):
        raise argparse.ArgumentTypeError(f"frame range must look like START:STOP, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="experiment", required=True)

    def common(s: argparse.ArgumentParser, steps: int, ccl_steps: int) -> None:
        s.add_argument("--name", default=None, help="results folder benchmarks/results/NAME (default: the sub-command)")
        s.add_argument("--size", type=size_arg, default=(96, 128), help="training / rendering size HxW (96x128)")
        s.add_argument("--steps", type=int, default=steps, help="IV and supervised training steps")
        s.add_argument("--ccl-steps", type=int, default=ccl_steps, help="steps of each phase started from IV")
        s.add_argument("--batch", type=int, default=4)
        s.add_argument("--points", type=int, default=200, help="sampled points per image N")
        s.add_argument("--lr", type=float, default=3e-4, help="AdamW lr (cpu preset; the paper's 3e-5 is for long runs)")
        s.add_argument("--max-pairs", type=int, default=400, help="test pairs (seeded sample; evaluation is cheap)")
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--threads", type=int, default=1, help="torch threads (1: on a shared CPU more threads ran slower)")
        s.add_argument("--results", type=Path, default=RESULTS, help="parent of the results folders")
        s.add_argument("--readme", type=Path, default=README, help="README whose compare section is updated")
        s.add_argument("--no-readme", action="store_true")
        s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="training config override for every run, e.g. model.head_init=pca (repeatable)")
        s.add_argument("--keep-checkpoints", action="store_true",
                       help="keep the training checkpoints (.ckpt) of every run (default: only model.safetensors)")

    for name, func, steps, ccl in (("sim", run_sim, 60, 40), ("smoke", run_sim, 2, 2)):
        s = sub.add_parser(name, help="simulator comparison" if name == "sim" else "smallest end-to-end run")
        common(s, steps, ccl)
        s.add_argument("--train-frames", type=int, default=100)
        s.add_argument("--test-scenes", type=int, default=10)
        s.add_argument("--bench-scenes", type=int, default=None,
                       help="test scenes in a separate folder (a larger test set for the same training runs)")
        s.add_argument("--rgbd-scenes", type=int, default=2)
        s.add_argument("--rgbd-views", type=int, default=30, help="0: no GT-supervised baseline")
        s.add_argument("--gt-gaps", type=int, nargs=2, default=(1, 5))
        s.add_argument("--no-collage", dest="collage", action="store_false")
        s.add_argument("--train-scenes", type=int, default=1,
                       help="split the unordered training frames over this many scenes (1: one fixed-camera scene)")
        s.add_argument("--jitter", type=float, default=0.0,
                       help="move the unordered camera by about this many metres per frame (0: one fixed camera)")
        s.set_defaults(func=func)
    s = sub.add_parser("static", help="static-background regime, without and with remedies")
    common(s, 60, 40)
    s.add_argument("--train-frames", type=int, default=100)
    s.add_argument("--test-scenes", type=int, default=12, help="test arrangements of the static scene")
    s.add_argument("--bench-scenes", type=int, default=None,
                   help="test arrangements in a separate folder (a larger test set for the same training runs)")
    s.add_argument("--fg-fraction", type=float, default=0.8, help="sampling.foreground_fraction with remedies")
    s.add_argument("--bg-randomize", type=float, default=0.5, help="background.randomize with remedies")
    s.add_argument("--fg-cycle", action=argparse.BooleanOptionalAction, default=False,
                   help="background.foreground_cycle with remedies (CCL: foreground points match B's foreground)")
    s.set_defaults(func=run_static)
    s = sub.add_parser("ablation", help="quantile q and variance scaling (needs `sim` first)")
    common(s, 60, 30)
    s.add_argument("--sim-name", default="sim", help="results of the sim run to start from")
    s.add_argument("--quantiles", type=float, nargs="+", default=(0.1, 0.35, 0.7, 1.0))
    s.set_defaults(func=run_ablation)
    s = sub.add_parser("variants", help="CCL from the sim IV model with one setting changed per row")
    common(s, 60, 40)
    s.add_argument("--sim-name", default="sim")
    s.add_argument("--variant", action="append", required=True,
                   help="LABEL:key.sub=value,... (steps=N for the length), e.g. 'tau 0.1:loss.temperature=0.1'")
    s.set_defaults(func=run_variants)
    s = sub.add_parser("sevenscenes", help="7-Scenes: unordered training frames, reprojected test pairs")
    common(s, 60, 40)
    s.add_argument("--train-range", type=range_arg, default=(0, 400), help="training frames START:STOP (0:400)")
    s.add_argument("--test-range", type=range_arg, default=(450, 600), help="test frames START:STOP (450:600)")
    s.add_argument("--test-gaps", type=int, nargs="+", default=(5, 10))
    s.add_argument("--gt-gaps", type=int, nargs=2, default=(1, 10))
    s.set_defaults(func=run_sevenscenes)
    s = sub.add_parser("generalisation", help="HPatches / Oxford with the trained models")
    common(s, 0, 0)
    s.add_argument("--models-from", nargs="+", default=("sim", "sevenscenes"))
    s.add_argument("--resize", type=int, default=320, help="long side the methods run at")
    s.add_argument("--grid-step", type=int, default=48, help="query grid step (original pixels)")
    s.set_defaults(func=run_generalisation)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    a = parser().parse_args(argv)
    _ARGV[:] = argv
    a.name = a.name or a.experiment
    if a.experiment == "smoke":  # tiny everything: ImageNet, IV and CCL only
        a.combined, a.collage = False, False
        a.train_frames, a.test_scenes, a.rgbd_views, a.rgbd_scenes = min(a.train_frames, 6), min(a.test_scenes, 2), 0, 1
        a.max_pairs = min(a.max_pairs, 4)
        a.points, a.batch = min(a.points, 64), min(a.batch, 2)
        a.size = (min(a.size[0], 64), min(a.size[1], 80))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    for noisy in ("lightning", "lightning.pytorch", "lightning.fabric"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    warnings.filterwarnings("ignore", ".*LeafSpec.*")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(a.threads)
    try:
        text = a.func(a)
    finally:
        torch.set_num_threads(threads)  # when called as a function (tests), leave torch as it was
    if not a.no_readme:
        update_readme(a.readme, a.name, text)
        log.info("updated %s (section %s)", a.readme, a.name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
