"""CCL against identical view (IV) in the paper's data regime, with the "IV continued" control.

Per seed (the seed fixes the data and the training): ``cyclecorr sim paper`` data (500 frames of a
fixed top-down camera over 12 objects that are all shuffled every frame; an 80-image test set of
other scenes), foreground masks estimated from the frames as ``cyclecorr prepare`` does, then the
runs below at the training size, all evaluated on the test set's cross-scene pairs:

* ``ImageNet`` (untrained features) and ``PCA start`` (the start every run begins from);
* ``IV (S)``: identical view for S steps from the PCA start;
* ``IV continued (S + S)``: S more IV steps from IV's last weights: the control, trained exactly as
  long as the CCL rows and started the same way (weights of ``IV (S)``, a fresh optimizer, as the
  paper starts CCL);
* ``CCL from IV (S + S)`` and ``CCL + IV (S + S)``: the paper's two CCL variants from the same weights;
* further rows from ``--extra`` (``label=loss:KEY=VALUE,...``, from IV's weights; ``...@FROM`` from
  run FROM's instead, e.g. ``@collage`` or an earlier extra's ``@x-...``: one recipe after another),
  e.g. the beyond-the-paper options;
* with ``--supervised`` (first seed): ``GT-supervised`` (the distributional loss on true
  correspondences between training frames, from the object poses: ``write_paper_pairs``) and
  ``Collage-supervised`` (the distributional loss on collages of the estimated-mask crops), both
  from IV's weights for S steps like the CCL rows: what labels would buy in this regime.

    python benchmarks/paper_regime.py --seeds 0 1 2 --steps 300          # the comparison
    python benchmarks/paper_regime.py --seeds 0 --steps 300 --plain      # + the plain cpu preset
    python benchmarks/paper_regime.py --seeds 0 --steps 300 --supervised # + GT and collage rows
    python benchmarks/paper_regime.py --report-only                      # tables from what is done

Test curves: ``--keep-steps 100 200 300`` writes each run's weights at those steps
(``runs/<name>/kept/step=N.safetensors``) and evaluates them: a table of AUC and PCK@5/10/50 against
steps (``curves`` in ``summary.json``). Checkpoints are kept: ``last.ckpt`` (and the newest
``step=*.ckpt``) stay, so a longer ``--steps`` continues a run exactly where it ended.

    python benchmarks/paper_regime.py --seeds 0 --steps 2000 --keep-steps 250 500 1000 2000
    python benchmarks/paper_regime.py --seeds 0 --steps 200 --continued-steps 2000 --set optim.lr=3e-5 \
        --keep-steps 200 500 1000 2000 --only iv iv2 cclv   # IV continued and CCL + IV long, from one IV

``--set KEY=VALUE`` changes a training setting of every run (and so every key); ``--compare X:Y``
adds the paired difference of runs X and Y to the report.
    python benchmarks/paper_regime.py --quick --name paper_quick --no-readme  # the logic, in about a minute

Everything resumes, but only with the same settings: each run's key (``benchmarks/reuse.py``: a hash
of its training configuration without its length, of its data set's settings and of the run it
starts from) is recorded in its folder (``key.json``), in ``done.json``, in its evaluations and in its
row of ``summary.json``. A row, a finished run or an evaluation is reused when its key is the one the
current settings give; a run folder made with other settings is set aside (``<name>.old-N``) and
trained again; a run with the same settings and fewer steps continues from its ``last.ckpt``
(``--steps`` made longer) and a killed one from its newest checkpoint, so the study can span
sittings (run the same command again). Rows written before the keys existed are trained again.
Results: ``benchmarks/results/<name>/``; the README section between ``<!-- paper:begin -->`` and
``<!-- paper:end -->``.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shutil
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import (  # noqa: E402  (benchmarks/common.py)
    RESULTS,
    cross_scene_test,
    paired,
    seed_interval,
    train_keyed,
    update_readme,
    verdict,
)
from reuse import config_key, keyed_conf, matching_record, with_loss_semantics  # noqa: E402

BEGIN, END = "<!-- paper:begin -->", "<!-- paper:end -->"
log = logging.getLogger("paper_regime")

# name -> (label, loss, init run, steps multiple of S, extra overrides); "start" is 0 steps.
RUNS: dict[str, tuple[str, str, str | None, int, list[str]]] = {
    "start": ("PCA start", "identical", None, 0, []),
    "iv": ("IV (S)", "identical", None, 1, []),
    "iv2": ("IV continued (S + S)", "identical", "iv", 1, []),
    "ccl": ("CCL from IV (S + S)", "cycle", "iv", 1, []),
    "cclv": ("CCL + IV (S + S)", "cycle+identical", "iv", 1, []),
}
# Rows with labels (--supervised, first seed): from IV's weights for S steps, like the CCL rows.
SUPERVISED: dict[str, tuple[str, str]] = {
    "gt": ("GT-supervised from IV (S + S)", "correspondences"),
    "collage": ("Collage-supervised from IV (S + S)", "collage"),
}
GT_PAIRS, GT_POINTS = 1500, 500  # training-frame pairs with true correspondences, points per pair
CONTROL = "iv2"
COMPARED = [("ccl", "iv2"), ("cclv", "iv2"), ("iv2", "iv"), ("iv", "start"), ("ccl", "start")]
COLUMNS = ["pck@3", "pck@5", "pck@10", "pck@25", "pck@50", "auc", "norm_error"]
CURVE_COLUMNS = ["auc", "pck@5", "pck@10", "pck@50"]
# --quick: tiny sizes and counts, to check the logic (tests/benchmarks/test_paper_regime.py).
QUICK = {"steps": 2, "size": (64, 80), "frames": 6, "test": 4, "max_pairs": 6, "every": 1, "epoch": 2,
         "workers": 0, "threads": 1, "keep_steps": [1, 2]}


def data_folder(out: Path, seed: int, a: argparse.Namespace) -> Path:
    """The data set of this seed and settings (every setting that changes it is in the name)."""
    h, w = a.size
    counts = "" if (a.frames, a.test) == (500, 80) else f"-{a.frames}f-{a.test}t"
    return out / "data" / f"seed{seed}-{h}x{w}{counts}"


def make_data(folder: Path, seed: int, a: argparse.Namespace, pairs: bool = False) -> dict[str, Any]:
    """The paper-mode set of this seed and its estimated masks (reused when present); with ``pairs``
    also its ground-truth training pairs."""
    from cyclecorr.foreground import compute_masks, read_mask
    from cyclecorr.sim import generate_paper, write_paper_pairs

    if not (folder / "paper.json").exists():
        if folder.exists():
            shutil.rmtree(folder)  # a half-written set from a killed run
        h, w = a.size
        generate_paper(folder, num=a.frames, test=a.test, seed=seed, scene_conf={"height": h, "width": w},
                       progress=False)
    masks = folder / "masks-estimated"
    info = folder / "masks.json"
    if not info.exists():
        summary = compute_masks(folder / "train", masks)
        ious = []
        for p in sorted((folder / "train").glob("*.png")):
            est, true = read_mask(masks / p.name), read_mask(folder / "train-masks" / p.name)
            ious.append(float((est & true).sum() / max((est | true).sum(), 1)))
        keep = {k: summary[k] for k in ("fixed_camera", "mean_foreground_fraction") if k in summary}
        info.write_text(json.dumps({**keep, "iou_mean": float(np.mean(ious)), "iou_min": float(np.min(ious))}, indent=1))
    index = folder / "train-pairs" / "pairs.txt"
    if pairs and not (folder / "train-pairs" / "pairs.json").exists():
        write_paper_pairs(folder, GT_PAIRS, GT_POINTS, seed=seed, progress=False)
    return {"train": folder / "train", "masks": masks, "test": folder / "test" / "annotations.json",
            "pairs": index,
            "masks_info": json.loads(info.read_text()), "paper": json.loads((folder / "paper.json").read_text())}


def run_specs(a: argparse.Namespace, seed: int) -> dict[str, tuple[str, str, str | None, int, list[str], list[str]]]:
    """name -> (label, loss, init, steps, overrides, presets) for this seed."""
    recipe = ["cpu", "fixed-camera"]
    more = continued_steps(a)

    def label_of(label: str) -> str:  # "(S + S)": a run of S steps from a run of S steps
        return label if more == a.steps else label.replace("(S + S)", f"(S + {more})")

    specs = {k: (label_of(lab), loss, init, more if init else mult * a.steps, list(sets), recipe)
             for k, (lab, loss, init, mult, sets) in RUNS.items()}
    if a.plain and seed == a.seeds[0]:
        plain = ["cpu"]
        pca = ["model.head_init=pca", "model.freeze_batchnorm=true"]
        specs["plain-iv"] = ("IV (S), plain cpu preset", "identical", None, a.steps, pca, plain)
        specs["plain-ccl"] = (label_of("CCL from IV (S + S), plain cpu preset"), "cycle", "plain-iv", more, pca, plain)
    if a.supervised and seed == a.seeds[0]:
        for key, (label, kind) in SUPERVISED.items():
            specs[key] = (label_of(label), "distributional", "iv", more, [f"data.kind={kind}"], recipe)
    for item in a.extra or []:
        label, loss, sets, init = parse_extra(item)
        if init not in specs:
            raise SystemExit(f"--extra {item!r}: no run {init!r} to start from (runs so far: {', '.join(specs)})")
        specs[extra_name(label)] = (label, loss, init, more, sets, recipe)
    return specs


def continued_steps(a: argparse.Namespace) -> int:
    """Steps of each run started from another (``--continued-steps``; S when not given)."""
    return getattr(a, "continued_steps", None) or a.steps


def extra_name(label: str) -> str:
    """The run name of an ``--extra`` row: ``x-`` and its label in lower case, runs of other
    characters as one ``-``."""
    return "x-" + re.sub(r"[^a-z0-9]+", "-", label.lower()).strip("-")


def parse_extra(item: str) -> tuple[str, str, list[str], str]:
    """``LABEL=LOSS[:KEY=VALUE,...][@FROM]`` -> (label, loss, overrides, run it starts from: FROM,
    a run name such as ``collage`` or another extra's ``x-...``; ``iv`` when not given)."""
    label, eq, rest = item.partition("=")
    if not eq or not label or not rest:
        raise SystemExit(f"--extra {item!r}: expected LABEL=LOSS[:KEY=VALUE,...][@FROM]")
    rest, at, init = rest.rpartition("@") if "@" in rest else ("", "", rest)
    if not at:
        rest, init = init, "iv"
    loss, _, sets = rest.partition(":")
    return label, loss, [s for s in sets.split(",") if s], init


def run_conf(run_dir: Path, spec, data: dict[str, Any], seed: int, a: argparse.Namespace) -> dict[str, Any]:
    """The training configuration of one run (nothing is trained)."""
    from cyclecorr.train.config import build_config, parse_override

    label, loss, init, steps, sets, presets = spec
    h, w = a.size
    overrides = [
        f"data.size=[{h}, {w}]", f"data.num_workers={a.workers}", f"loss.name={loss}",
        f"trainer.max_steps={steps}", f"trainer.batches_per_epoch={a.epoch}", "trainer.epochs=1",
        f"trainer.checkpoint_every={a.every}", "trainer.log_every=10", "trainer.progress_bar=false",
        f"trainer.seed={seed}", *getattr(a, "base_sets", []), *sets,
    ]
    conf = build_config(presets, [parse_override(o) for o in overrides])
    conf["out"] = str(run_dir)
    kind = conf["data"]["kind"]
    if kind == "unordered":
        conf["data"]["root"], conf["data"]["masks"] = str(data["train"]), str(data["masks"])
    elif kind == "correspondences":  # true correspondences between training frames
        conf["data"]["root"] = str(data["pairs"])
    elif kind == "collage":  # crops of the training frames, cut out by the estimated masks
        conf["data"]["root"] = str(data["train"])
        conf["data"]["collage"]["conf"] = {"mask_dir": str(data["masks"])}
    else:
        raise ValueError(f"{label}: data.kind {kind!r} has no data in this benchmark")
    if "fixed-camera" not in presets:
        conf["sampling"]["foreground_fraction"] = 0.0  # plain: masks only serve the validation scores
    if init is not None:
        conf["init"] = str(run_dir.parent / init / "last.safetensors")
    return conf


def run_keys(specs, confs: dict[str, dict[str, Any]], root: Path) -> dict[str, str]:
    """name -> key of the run's settings without its length: the configuration (paths inside
    ``root`` written relative to it, the data folder's name holding the data settings), the loss's
    meaning (``reuse.LOSS_SEMANTICS``) and, for a run started from another, that run's key and length."""
    keys: dict[str, str] = {}

    def key(name: str) -> str:
        if name not in keys:
            settings = json.loads(json.dumps(confs[name], default=str).replace(str(root), "<root>"))
            settings = keyed_conf(settings)  # renamed keys, options added later: the runs made before are reused
            settings.pop("out", None)
            settings["trainer"].pop("max_steps", None)
            if settings["model"].get("freeze_batchnorm"):  # earlier runs: a validation unfroze BatchNorm
                settings["batchnorm"] = "frozen through validation"
            init = specs[name][2]
            if init is not None:
                settings["init"] = f"run:{key(init)}:{specs[init][3]}"
            keys[name] = config_key(with_loss_semantics(settings, settings["loss"]["name"]))
        return keys[name]

    for name in specs:
        key(name)
    return keys


def train_run(run_dir: Path, spec, conf: dict[str, Any], key: str, keep_steps=()) -> Path:
    """Train (or resume, or reuse) one run of settings ``key`` (``common.train_keyed``); returns its
    folder. ``last.safetensors``: the final weights; ``kept/step=N.safetensors``: those of
    ``keep_steps``. Checkpoints stay: ``last.ckpt`` lets a longer ``--steps`` continue exactly."""
    train_keyed({**conf, "out": str(run_dir)}, key, label=spec[0], keep_steps=keep_steps)
    return run_dir


def evaluate(method, name: str, cache: Path, test, key: str, device: str = "cpu") -> dict[str, Any]:
    """Metrics and per-keypoint pixel errors (for paired intervals) of one model, cached in ``cache``
    (reused only for the same ``key``: the model's run and length, the test set and its sample)."""
    from cyclecorr.eval import run_benchmark

    cached = matching_record(cache, key)
    if cached is not None:
        return cached
    (r,) = run_benchmark([method], test, {"resize": None}, names=[name], progress=False, strict=True, device=device)
    diagonals = [float(np.hypot(*test.image(p["target"]).size)) for p in r.pairs]
    out = {"metrics": {c: r.metrics["keypoints"][c]["mean"] for c in COLUMNS},
           "pairs": r.metrics["num_pairs"], "keypoints": r.metrics["num_keypoints"],
           # per keypoint, in the order of the (seeded) pairs: enough to recompute every metric
           "errors": [round(float(e), 2) for e in np.concatenate(r.errors)],
           "diagonals": [d for d, e in zip(diagonals, r.errors, strict=True) for _ in range(len(e))], "key": key}
    cache.write_text(json.dumps(out))
    return out


def per_keypoint(result: dict[str, Any]) -> dict[str, np.ndarray]:
    from cyclecorr.eval.metrics import keypoint_table

    return keypoint_table(np.asarray(result["errors"]), np.asarray(result["diagonals"]))


def report(results: dict[int, dict[str, dict[str, Any]]], labels: dict[str, str], a: argparse.Namespace) -> str:
    """The comparison table (mean over the seeds that have each row) and the paired differences."""
    seeds = sorted(results)
    names = [n for n in labels if any(n in results[s] for s in seeds)]
    more = "" if continued_steps(a) == a.steps else f"; each run from another: {continued_steps(a)} steps"
    lines = [f"Test: up to {a.max_pairs} cross-scene pairs of the paper-mode test set per seed; S = {a.steps} "
             f"steps{more}; mean over seeds, ± = 95% interval over seeds.", "",
             "| row | seeds | " + " | ".join("norm. error" if c == "norm_error" else c.upper() for c in COLUMNS)
             + " |", "|---|---|" + "---|" * len(COLUMNS)]
    for n in names:
        have = [s for s in seeds if n in results[s]]
        cells = []
        for c in COLUMNS:
            m, h = seed_interval([results[s][n]["metrics"][c] for s in have])
            cells.append(f"{m:.3f}" + (f" ± {h:.3f}" if np.isfinite(h) else ""))
        lines.append(f"| {labels[n]} | {len(have)} | " + " | ".join(cells) + " |")
    lines += ["", "Paired differences, row − reference: per seed over the same keypoints (95% interval); "
              "`all`: the per-seed differences, 95% interval over seeds.", "",
              "| comparison | seed | AUC | PCK@5 | PCK@50 |", "|---|---|---|---|---|"]
    pairs = [(x, y) for x, y in COMPARED if x in names and y in names]
    pairs += [(n, CONTROL) for n in names if (n.startswith(("x-", "plain-ccl")) or n in SUPERVISED) and CONTROL in names]
    # an option, or labels, against plain CCL
    pairs += [(n, "ccl") for n in names if (n.startswith("x-") or n in SUPERVISED) and "ccl" in names]
    for item in getattr(a, "compare", None) or []:  # --compare X:Y, by run name
        x, _, y = item.partition(":")
        if x in names and y in names and (x, y) not in pairs:
            pairs.append((x, y))
    for x, y in pairs:
        diffs = []
        for s in seeds:
            if x not in results[s] or y not in results[s]:
                continue
            px, py = per_keypoint(results[s][x]), per_keypoint(results[s][y])
            if len(px["auc"]) != len(py["auc"]):
                continue
            d = [paired(px[c], py[c]) for c in ("auc", "pck@5", "pck@50")]
            diffs.append([m for m, _ in d])
            lines.append(f"| {labels[x]} − {labels[y]} | {s} | " + " | ".join(verdict(*v) for v in d) + " |")
        if len(diffs) > 1:
            cols = np.asarray(diffs).T
            lines.append(f"| {labels[x]} − {labels[y]} | all | " + " | ".join(verdict(*seed_interval(list(c)))
                                                                            for c in cols) + " |")
    curves = [n for n in names if any(results[s].get(n, {}).get("curve") for s in seeds)]
    if curves:
        lines += ["", "Test curves (`--keep-steps`): the run's weights at each step, mean over the seeds that have it.", "",
                  "| row | step | seeds | " + " | ".join(c.upper() for c in CURVE_COLUMNS) + " |",
                  "|---|---|---|" + "---|" * len(CURVE_COLUMNS)]
        for n in curves:
            steps = sorted({int(k) for s in seeds for k in results[s].get(n, {}).get("curve", {})})
            for step in steps:
                have = [results[s][n]["curve"][str(step)] for s in seeds if str(step) in results[s].get(n, {}).get("curve", {})]
                cells = [f"{np.mean([h[c] for h in have]):.3f}" for c in CURVE_COLUMNS]
                lines.append(f"| {labels[n]} | {step} | {len(have)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def merge_rows(saved: dict[int, dict[str, Any]], mine: dict[int, dict[str, Any]],
               seeds: list[int]) -> dict[int, dict[str, Any]]:
    """The rows of ``saved`` (the file, as another process may have left it) with this process's
    rows of ``seeds`` added row by row: a row of ``mine`` replaces the saved one, the others stay."""
    merged = {s: dict(v) for s, v in saved.items()}
    for s in seeds:
        if s in mine:
            merged[s] = {**merged.get(s, {}), **mine[s]}
    return merged


def _size(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--name", default="paper_regime")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=300, help="S: steps of IV, and of each run started from it")
    p.add_argument("--size", type=_size, default=(240, 320), help="rendering and training size HxW")
    p.add_argument("--frames", type=int, default=500)
    p.add_argument("--test", type=int, default=80)
    p.add_argument("--max-pairs", type=int, default=2000, help="test pairs per seed (seeded sample)")
    p.add_argument("--every", type=int, default=100, help="checkpoint and validation interval (steps)")
    p.add_argument("--epoch", type=int, default=100, help="trainer.batches_per_epoch")
    p.add_argument("--workers", type=int, default=1, help="data.num_workers")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--plain", action="store_true", help="also IV and CCL with the plain cpu preset (first seed)")
    p.add_argument("--supervised", action="store_true",
                   help="also GT-supervised and collage-supervised rows from IV (S) (first seed)")
    p.add_argument("--extra", nargs="*", metavar="LABEL=LOSS[:KEY=VALUE,...][@FROM]",
                   help="more rows, each started from run FROM (default iv; e.g. collage, cclv, or an earlier x-...)")
    p.add_argument("--continued-steps", type=int, default=None,
                   help="steps of every run started from another (default S): long continuations of one IV")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="sets",
                   help="training settings for every run, e.g. optim.lr=3e-5 (part of every run's key)")
    p.add_argument("--compare", nargs="*", default=[], metavar="X:Y",
                   help="more paired differences in the report, by run name (e.g. x-ccl-then-collage:x-collage-continued)")
    p.add_argument("--only", nargs="*", help="train only these runs (names as in the results folder)")
    p.add_argument("--keep-steps", type=int, nargs="*", default=[],
                   help="keep each run's weights at these steps and evaluate them (test curves)")
    p.add_argument("--quick", action="store_true",
                   help="tiny sizes and counts (2 steps, 6 frames of 64x80): checks the logic in about a minute")
    p.add_argument("--report-only", action="store_true")
    p.add_argument("--no-readme", action="store_true")
    a = p.parse_args(argv)
    a.base_sets = list(a.sets)
    if a.quick:
        for k, v in QUICK.items():  # where the command line left the default
            if getattr(a, k) == p.get_default(k):
                setattr(a, k, v)
        a.base_sets = ["sampling.num_points=50", "trainer.batch_size=2", "validation.fraction=0",
                       "model.head_init_batches=1", *a.sets]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    from cyclecorr.train.callbacks import quiet_lightning

    quiet_lightning()
    for noisy in ("lightning", "lightning.pytorch", "lightning.fabric"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    import torch

    torch.set_num_threads(a.threads)
    out = RESULTS / a.name
    summary_path = out / "summary.json"  # committed: the results of every seed and run done so far
    saved = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    results: dict[int, dict[str, dict[str, Any]]] = {int(k): v for k, v in saved.get("results", {}).items()}
    labels: dict[str, str] = {"imagenet": "ImageNet features (untrained)", **saved.get("labels", {})}

    def save() -> None:
        # Several processes may work on the same file (other seeds, other rows): merge this one's
        # rows into it, row by row.
        now = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        merged = merge_rows({int(k): v for k, v in now.get("results", {}).items()}, results, a.seeds)
        results.update(merged)
        tmp = summary_path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"args": {k: v for k, v in vars(a).items() if k not in ("report_only", "base_sets")},
                                   "labels": {**now.get("labels", {}), **labels}, "results": merged}))
        tmp.replace(summary_path)
        (out / "table.md").write_text(report(results, labels, a) + "\n")

    for seed in a.seeds:
        sdir = out / f"seed{seed}"
        sdir.mkdir(parents=True, exist_ok=True)
        results.setdefault(seed, {})
        specs = run_specs(a, seed)
        labels.update({k: v[0] for k, v in specs.items()})
        if a.report_only:
            continue
        folder = data_folder(out, seed, a)
        data = make_data(folder, seed, a, pairs="gt" in specs)
        (sdir / "data.json").write_text(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in data.items()},
                                                   indent=1))
        test = cross_scene_test(data["test"], a.max_pairs)  # one view per scene: all pairs cross-scene
        where = {"data": folder.name, "max_pairs": a.max_pairs}
        results[seed]["imagenet"] = evaluate("imagenet-efficientnet_lite0", "imagenet", sdir / "eval-imagenet.json", test,
                                             config_key({"method": "imagenet-efficientnet_lite0", **where}))
        save()
        confs = {n: run_conf(sdir / "runs" / n, spec, data, seed, a) for n, spec in specs.items()}
        keys = run_keys(specs, confs, out)
        row_keys = {n: config_key({"run": keys[n], "steps": specs[n][3], **where}) for n in specs}
        # Rows already in summary.json (an earlier sitting) are kept when their settings are these;
        # a run is trained only when its row is missing or stale, or such a row starts from it.
        needed = {n for n in specs if results[seed].get(n, {}).get("key") != row_keys[n]}
        for n in list(needed):
            while specs[n][2] is not None:
                n = specs[n][2]
                needed.add(n)
        for name, spec in specs.items():
            if name not in needed or (a.only and name not in a.only and spec[3] > 0):
                continue
            run_dir = train_run(sdir / "runs" / name, spec, confs[name], keys[name], a.keep_steps)
            row = evaluate(run_dir / "last.safetensors", name, run_dir / "eval.json", test, row_keys[name])
            row["curve"] = {}
            for step in sorted(s for s in a.keep_steps if 0 < s <= spec[3]):
                kept = run_dir / "kept" / f"step={step}.safetensors"
                if kept.exists():
                    r = evaluate(kept, name, run_dir / "kept" / f"eval-step={step}.json", test,
                                 config_key({"run": keys[name], "steps": step, **where}))
                    row["curve"][str(step)] = {c: r["metrics"][c] for c in CURVE_COLUMNS}
            results[seed][name] = row
            m = row["metrics"]
            log.info("seed %d %s: PCK@10 %.3f AUC %.3f", seed, spec[0], m["pck@10"], m["auc"])
            save()
    save()
    body = report(results, labels, a)
    print(body)
    if not a.no_readme:
        update_readme(BEGIN, END, body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
