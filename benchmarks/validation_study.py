"""Which label-free validation score predicts real cross-scene accuracy?

Trains a matrix of runs that differ in loss, learning rate, preset, data and seed (simulator sets
with a moving and with a fixed camera, 7-Scenes), each with validation on and every validated model
kept (``validation.save_models``), then evaluates every kept model on the data set's cross-scene
keypoint benchmark. Writes, per data set and per score, the Spearman rank correlation of the score
with the true PCK@10 and AUC over all checkpoints, and per run the true PCK@10 of the start, of the
model each score selects, of the last and of the best checkpoint (the oracle).

    python benchmarks/validation_study.py                 # the whole matrix (about 1 h on 2 idle cores)
    python benchmarks/validation_study.py --only sim-moving --steps 40 --every 10   # a quick look

Everything is resumable: a finished run (``done.json``) or evaluation (``eval.json``) is reused when
its settings are the current ones (``benchmarks/reuse.py``: a key in ``done.json``; a folder of other
settings is set aside as ``<run>.old-N``), so a killed study continues where it stopped. Results: ``benchmarks/results/<name>/``; the README
section between ``<!-- validation:begin -->`` and ``<!-- validation:end -->``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

from common import cross_scene_test, train_keyed, update_readme  # noqa: E402  (benchmarks/common.py)
from reuse import config_key, keyed_conf, with_loss_semantics  # noqa: E402  (benchmarks/reuse.py)

import compare  # noqa: E402  (the data sets of the comparison: same generators, same test sets)

log = logging.getLogger("validation_study")
BEGIN, END = "<!-- validation:begin -->", "<!-- validation:end -->"
PCA = ["model.head_init=pca", "model.freeze_batchnorm=true"]

# data set -> (compare.py sub-command and flags, runs: (label, loss, lr, seeds, extra --set, recipe))
MATRIX: dict[str, dict[str, Any]] = {
    "sim-moving": {
        "args": ["sim", "--size", "96x128", "--train-scenes", "5", "--jitter", "0.05", "--rgbd-views", "0"],
        "runs": [
            ("IV lr 3e-4", "identical", 3e-4, (0, 1, 2), [], False),
            ("CCL lr 3e-4", "cycle", 3e-4, (0,), [], False),
            ("CCL + IV lr 1e-3", "cycle+identical", 1e-3, (0,), [], False),
        ],
    },
    "sim-fixed": {
        "args": ["static", "--size", "144x192", "--bench-scenes", "40"],
        "runs": [
            ("CCL + IV lr 3e-4, fixed-camera recipe", "cycle+identical", 3e-4, (0, 1, 2), [], True),
            ("CCL lr 1e-3, plain", "cycle", 1e-3, (0, 1, 2), [], False),
            ("IV lr 3e-4, plain", "identical", 3e-4, (0,), [], False),
        ],
    },
    "7scenes": {
        "args": ["sevenscenes", "--size", "96x128", "--max-pairs", "60"],
        "runs": [
            ("IV lr 3e-4", "identical", 3e-4, (0,), [], False),
            ("CCL lr 1e-3", "cycle", 1e-3, (0,), [], False),
        ],
    },
}


def spearman(x: list[float], y: list[float]) -> float:
    from scipy.stats import spearmanr

    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 4 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
        return float("nan")
    return float(spearmanr(x[ok], y[ok]).statistic)


def data_and_test(dataset: str, seed: int, out: Path) -> dict[str, Any]:
    """Training data (a folder or list file, masks where the recipe needs them) and the test set."""
    a = compare.parser().parse_args(MATRIX[dataset]["args"] + ["--seed", str(seed), "--results", str(out)])
    sec = out / f"{dataset}-seed{seed}"
    if dataset == "sim-moving":
        dd = compare.data_dir(sec, a)
        sets = compare.make_sim_sets(dd, a)
        test = cross_scene_test(Path(sets["bench"]["annotations_file"]), a.max_pairs, a.seed)
        return {"root": dd / "train", "masks": None, "test": test, "resize": None, "size": a.size}
    if dataset == "sim-fixed":
        dd = compare.data_dir(sec, a)
        sets = compare.make_static_sets(dd, a)
        compare.masks_from_set(dd / "train", dd / "masks_est", dd / "train-masks")
        test = cross_scene_test(Path(sets["bench"]["annotations_file"]), a.max_pairs, a.seed)
        return {"root": dd / "train", "masks": dd / "masks_est", "test": test, "resize": None, "size": a.size}
    from cyclecorr.eval.datasets import load_dataset

    root = compare.DATA / "sevenscenes"
    if not root.is_dir():
        raise SystemExit(f"no 7-Scenes data at {root}")
    listing = sec / "train_frames.txt"
    listing.parent.mkdir(parents=True, exist_ok=True)
    lo, hi = a.train_range
    frames = sorted(p for p in root.glob("frame-*.color.*") if lo <= int(p.name[6:12]) < hi)
    listing.write_text("\n".join(str(p) for p in frames) + "\n")
    test = load_dataset("rgbd", root, gaps=tuple(a.test_gaps), max_pairs=a.max_pairs, frames=range(*a.test_range),
                        seed=seed)
    return {"root": listing, "masks": None, "test": test, "resize": max(a.size), "size": a.size}


def train_run(run_dir: Path, data: dict[str, Any], loss: str, lr: float, seed: int, sets: list[str], recipe: bool,
              a: argparse.Namespace) -> dict[str, Any]:
    from cyclecorr.train.config import build_config, parse_override

    overrides = PCA + sets + [
        f"data.size=[{data['size'][0]}, {data['size'][1]}]", "data.num_workers=0", f"sampling.num_points={a.points}",
        f"optim.lr={lr}", f"loss.name={loss}", f"trainer.batch_size={a.batch}", f"trainer.max_steps={a.steps}",
        f"trainer.batches_per_epoch={a.steps}", "trainer.epochs=1", f"trainer.checkpoint_every={a.every}",
        "trainer.log_every=5", "trainer.progress_bar=false", f"trainer.seed={seed}", "validation.save_models=true",
    ]
    presets = ["cpu"] + (["fixed-camera"] if recipe else [])
    conf = build_config(presets, [parse_override(o) for o in overrides])
    conf["data"]["root"] = str(data["root"])
    # Masks (where the set has them) serve the foreground scores of every run; plain runs sample
    # points uniformly all the same (foreground_fraction 0, no background randomisation).
    conf["data"]["masks"] = str(data["masks"]) if data["masks"] else None
    if data["masks"] and not recipe:
        conf["sampling"]["foreground_fraction"] = 0.0
    conf["out"] = str(run_dir)
    # Reused only with the same settings: the configuration (paths inside the study's folder relative
    # to it) and the test set, whose evaluations (eval.json) the run folder keeps.
    study = run_dir.parents[2]
    # renamed configuration keys under their former names: the runs made before are reused
    settings = {"conf": keyed_conf({k: v for k, v in conf.items() if k != "out"}), "test": repr(data["test"]),
                "resize": data["resize"]}
    if conf["model"]["freeze_batchnorm"]:  # earlier runs: a validation put frozen BatchNorm back in training mode
        settings["batchnorm"] = "frozen through validation"
    settings = json.loads(json.dumps(settings, default=str).replace(str(study), "<study>"))
    key = config_key(with_loss_semantics(settings, loss))

    def describe(run: Path) -> dict[str, Any]:
        return {"conf": {"loss": loss, "lr": lr, "seed": seed, "recipe": recipe}}

    # the kept validation models are what the study needs: the training checkpoints go
    return train_keyed(conf, key, keep_checkpoints=False, describe=describe)


def evaluate_checkpoints(run_dir: Path, data: dict[str, Any]) -> dict[int, dict[str, float]]:
    from cyclecorr.eval import run_benchmark

    cache = run_dir / "eval.json"
    results = {int(k): v for k, v in json.loads(cache.read_text()).items()} if cache.exists() else {}
    for path in sorted((run_dir / "validation").glob("step=*.safetensors")):
        step = int(path.stem.split("=")[1])
        if step in results:
            continue
        (r,) = run_benchmark([path], data["test"], {"resize": data["resize"]}, progress=False, strict=True)
        k = r.metrics["keypoints"]
        results[step] = {"pck@10": k["pck@10"]["mean"], "auc": k["auc"]["mean"]}
        cache.write_text(json.dumps(results, indent=1))
        log.info("%s step %d: PCK@10 %.3f AUC %.3f", run_dir.name, step, results[step]["pck@10"], results[step]["auc"])
    return results


def rows_of(record: dict[str, Any], truth: dict[int, dict[str, float]]) -> list[dict[str, Any]]:
    return [{**h, "true_pck": truth[h["step"]]["pck@10"], "true_auc": truth[h["step"]]["auc"]}
            for h in record["summary"]["history"] if h["step"] in truth]


def fmt(v: float) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:+.2f}" if v < 0 or v > 0 else "0.00"


def report(runs: dict[str, list[dict[str, Any]]], a: argparse.Namespace) -> str:
    from cyclecorr.train.validation import LABEL_FREE_SCORES

    scores = [s for s in LABEL_FREE_SCORES if any(s in r for rs in runs.values() for run in rs for r in run["rows"])]
    lines = ["| data set | runs | checkpoints | " + " | ".join(f"`{s}`" for s in scores) + " |",
             "|---|---|---|" + "---|" * len(scores)]
    pooled = {s: ([], []) for s in scores}
    for ds, rs in runs.items():
        rows = [r for run in rs for r in run["rows"]]
        cells = []
        for s in scores:
            x = [r.get(s, float("nan")) for r in rows]
            cells.append(f"{fmt(spearman(x, [r['true_pck'] for r in rows]))} / {fmt(spearman(x, [r['true_auc'] for r in rows]))}")
            pooled[s][0].extend(x)
            pooled[s][1].extend(r["true_pck"] for r in rows)
        lines.append(f"| {ds} | {len(rs)} | {len(rows)} | " + " | ".join(cells) + " |")
    # Within-run correlation: does the score rank the checkpoints of one run (what selection needs)?
    lines += ["", "Mean within-run Spearman correlation with the true PCK@10 (the ranking that model selection uses):", "",
              "| data set | " + " | ".join(f"`{s}`" for s in scores) + " |", "|---|" + "---|" * len(scores)]
    for ds, rs in runs.items():
        cells = []
        for s in scores:
            vals = [spearman([r.get(s, float("nan")) for r in run["rows"]], [r["true_pck"] for r in run["rows"]]) for run in rs]
            vals = [v for v in vals if np.isfinite(v)]
            cells.append(f"{np.mean(vals):+.2f} ({len(vals)})" if vals else "n/a")
        lines.append(f"| {ds} | " + " | ".join(cells) + " |")
    # Selection: start, selected by each score, last, oracle.
    sel_scores = [s for s in ("cycle", "mutual", "identical", "fg_to_fg") if s in scores]
    lines += ["", "True PCK@10 of the model each score selects (the start included), per run:", "",
              "| data set | run | seed | start | " + " | ".join(f"by `{s}`" for s in sel_scores) + " | last | oracle (step) |",
              "|---|---|---|---|" + "---|" * len(sel_scores) + "---|---|"]
    for ds, rs in runs.items():
        for run in rs:
            rows = run["rows"]
            if not rows:
                continue
            start = next((r["true_pck"] for r in rows if r["step"] == 0), float("nan"))
            cells = []
            for s in sel_scores:
                vals = [r.get(s, float("nan")) for r in rows]
                if all(not np.isfinite(v) for v in vals):
                    cells.append("n/a")
                    continue
                pick = rows[int(np.nanargmax(vals))]
                cells.append(f"{pick['true_pck']:.3f} (step {pick['step']})")
            best = max(rows, key=lambda r: r["true_pck"])
            lines.append(f"| {ds} | {run['label']} | {run['seed']} | {start:.3f} | " + " | ".join(cells)
                         + f" | {rows[-1]['true_pck']:.3f} | {best['true_pck']:.3f} ({best['step']}) |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--name", default="validation_study")
    p.add_argument("--only", nargs="+", choices=list(MATRIX), help="data sets to run (default: all)")
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--every", type=int, default=30, help="validation (and kept model) every this many steps")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--points", type=int, default=200)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--report-only", action="store_true", help="tables from the finished runs, no training")
    p.add_argument("--no-readme", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    for noisy in ("lightning", "lightning.pytorch", "lightning.fabric", "compare"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    warnings.filterwarnings("ignore", ".*LeafSpec.*")
    import torch

    torch.set_num_threads(a.threads)
    out = compare.RESULTS / a.name
    runs: dict[str, list[dict[str, Any]]] = {}
    for ds in a.only or list(MATRIX):
        runs[ds] = []
        for label, loss, lr, seeds, sets, recipe in MATRIX[ds]["runs"]:
            for seed in seeds:
                run_dir = out / f"{ds}-seed{seed}" / "runs" / f"{loss}-lr{lr:g}{'-recipe' if recipe else ''}"
                if a.report_only and not (run_dir / "done.json").exists():
                    continue
                data = data_and_test(ds, seed, out)
                record = train_run(run_dir, data, loss, lr, seed, list(sets), recipe, a)
                truth = evaluate_checkpoints(run_dir, data)
                runs[ds].append({"label": label, "seed": seed, "rows": rows_of(record, truth)})
                (out / "summary.json").write_text(json.dumps({"args": vars(a), "runs": runs}, indent=1, default=str))
    body = report(runs, a)
    (out / "table.md").write_text(body + "\n")
    print(body)
    if not a.no_readme:
        update_readme(BEGIN, END, body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
