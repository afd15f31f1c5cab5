"""The README's path on fixed-camera recordings, with no hand-added flags: does the user get the gain?

Per set: ``cyclecorr prepare FRAMES PREP``, then ``cyclecorr train --config cpu --data PREP --loss
identical --set model.head_init=pca`` (IV) and ``--loss cycle+identical --init IV`` (CCL + IV), the
commands of README.md, run in-process through the CLI. Only the benchmark's own bookkeeping is
added: the training size and length (``--size``, ``--steps``), and ``validation.save_models`` so that
every validated checkpoint can be scored against the truth. Each checkpoint, the untrained start,
the written model (``model.safetensors``) and the last step are evaluated on the set's cross-scene
keypoint test set (true PCK@10, AUC).

Sets (all from the simulator's paper mode: one fixed top-down camera, the 12 objects shuffled in
every frame): ``paper-0/1/2/5`` as rendered (four seeds), and ``occluder-3/4``: the same kind of
set with a dark arm-like occluder entering from a side in 80% of the frames and 10% of the frames
replaced by crops of another size (the camera test must still say fixed; the crops are left out
of the camera test and get their own masks).

The same two runs are repeated with ``--val-keypoints`` on the set's 8 labelled validation scenes
(``generate_paper(val=8)``, never test scenes): the path with a few annotated frames. The README's
collage step (``--config fixed-camera --kind collage --loss distributional --data PREP/images --set
data.collage.conf.mask_dir=PREP/masks --init IV``) runs from each IV: without labels it does not
validate and writes its last model; with ``--val-keypoints`` it selects by them.

Reported: whether the recipe ran (the line ``train`` printed), the written checkpoint's true
PCK@10 beside the best checkpoint's and the start's, per run; and, over all runs and checkpoints,
the Spearman correlation of each label-free validation score with the true PCK@10 (within runs,
then pooled).

    python benchmarks/fixed_camera_path.py --frames 150 --size 120 160 --steps 80 --every 20

Results in ``benchmarks/results/fixed_camera_path/`` (resumable: finished sets, runs and evaluations
are reused when they were made with the current settings, ``benchmarks/reuse.py``; work of other
settings is set aside as ``<folder>.old-N``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import RESULTS, cross_scene_test  # noqa: E402  (benchmarks/common.py)
from reuse import config_key, matching_record, set_aside, with_loss_semantics  # noqa: E402  (benchmarks/reuse.py)

WORK = RESULTS / "fixed_camera_path"
LABEL_FREE = ("cycle", "mutual", "identical", "fg_to_fg", "cycle_fg", "mutual_fg", "identical_fg")
# the README path (label-free selection), then the same with --val-keypoints (labelled selection)
RUNS = {"iv": "IV", "ccl": "CCL + IV", "iv-l": "IV, --val-keypoints", "ccl-l": "CCL + IV, --val-keypoints",
        "collage": "collage from IV", "collage-l": "collage from IV, --val-keypoints"}
# runs of the README's collage step (not a frame folder: without labels it does not validate and
# writes its last model) and the run each starts from
COLLAGE = {"collage": "iv", "collage-l": "iv-l"}
FINAL = ("ccl", "collage", "ccl-l", "collage-l")  # the path's last models, against the untrained start


def occlude(folder: Path, seed: int) -> None:
    """An arm-like bar entering from a side in 80% of the frames; 10% of the frames become crops."""
    rng = np.random.default_rng(seed)
    files = sorted(folder.glob("*.png"))
    for k, path in enumerate(files):
        img = cv2.imread(str(path))
        h, w = img.shape[:2]
        if rng.uniform() < 0.8:
            thick = int(rng.uniform(0.1, 0.16) * h)
            y0, reach = rng.uniform(0.2, 0.8) * h, rng.uniform(0.3, 0.6) * w
            side = rng.integers(0, 2)
            start = (w + thick, int(y0)) if side else (-thick, int(y0))
            end = (int(w - reach), int(y0 + rng.uniform(-0.2, 0.2) * h)) if side else \
                (int(reach), int(y0 + rng.uniform(-0.2, 0.2) * h))
            arm = np.zeros((h, w), np.uint8)
            cv2.line(arm, start, end, 1, thick)
            cv2.circle(arm, end, int(thick * 0.8), 1, -1)
            img[arm > 0] = (np.array([55, 60, 70]) + rng.integers(0, 20, 3)).astype(np.uint8)
        if k % 10 == 5:
            y, x = int(rng.integers(0, h // 5)), int(rng.integers(0, w // 5))
            img = img[y:y + int(h * 0.75), x:x + int(w * 0.75)]
        cv2.imwrite(str(path), img)


def make_set(name: str, seed: int, a: argparse.Namespace) -> Path:
    from cyclecorr.sim import generate_paper, write_paper_val

    folder = a.work / "data" / name
    settings = {"seed": seed, "frames": a.frames, "test": a.test, "render": list(a.render)}
    done = folder / "done.json"
    if not (done.is_file() and {k: v for k, v in json.loads(done.read_text()).items() if k != "val"} == settings):
        generate_paper(folder, a.frames, test=a.test, seed=seed, scene_conf={"height": a.render[0], "width": a.render[1]},
                       progress=False)
        if name.startswith("occluder"):
            occlude(folder / "train", seed)
        done.write_text(json.dumps(settings))
    if json.loads(done.read_text()).get("val") != a.val:  # the labelled validation scenes (also for older sets)
        write_paper_val(folder, a.val, seed=seed, scene_conf={"height": a.render[0], "width": a.render[1]},
                        progress=False)
        done.write_text(json.dumps({**settings, "val": a.val}))
    return folder


def cli(*args: str) -> None:
    from cyclecorr.cli import main

    code = main([str(x) for x in args])
    if code != 0:
        raise RuntimeError(f"cyclecorr {' '.join(map(str, args))} exited with {code}")


def work_key(name: str, set_settings: dict[str, Any], a: argparse.Namespace) -> str:
    """The key of a set's preparation, runs and evaluations: the set (name and the settings its
    ``done.json`` records) and the training settings; ``cycle+identical`` with its meaning."""
    settings = {"set": name, "data": set_settings, "size": list(a.size), "steps": a.steps, "every": a.every,
                "batchnorm": "frozen through validation"}  # earlier runs: moving statistics after a validation
    if getattr(a, "lr", None):  # only when given: the keys of runs at the preset's rate stay as they were
        settings["lr"] = a.lr
    return config_key(with_loss_semantics(settings, "cycle+identical"))


def train_runs(folder: Path, a: argparse.Namespace, log_lines: list[str]) -> dict[str, Path]:
    prep, runs = a.work / "prep" / folder.name, a.work / "runs" / folder.name
    # The set's preparation, runs and evaluations are reused only for this set and these settings:
    # a sidecar <folder>.key.json records them; work of other settings is set aside (renamed).
    key = work_key(folder.name, json.loads((folder / "done.json").read_text()), a)
    for work in (prep, runs, a.work / "eval" / folder.name):
        sidecar = work.with_name(work.name + ".key.json")
        if matching_record(sidecar, key) is None:
            set_aside(work, "made with other settings or before settings keys")
            work.parent.mkdir(parents=True, exist_ok=True)
            sidecar.write_text(json.dumps({"key": key}))
    if not (prep / "prepare.json").is_file():
        cli("prepare", folder / "train", prep, "--overwrite")
    common = ["--config", "cpu", "--data", prep, "--size", *a.size, "--steps", a.steps,
              "--set", "validation.save_models=true", "--set", f"validation.every={a.every}",
              "--set", f"trainer.checkpoint_every={a.every}"] + (["--lr", a.lr] if getattr(a, "lr", None) else [])
    handler = _Capture(log_lines)
    logging.getLogger("cyclecorr.train").addHandler(handler)
    try:
        if not (runs / "iv" / "summary.json").is_file():
            cli("train", *common, "--loss", "identical", "--set", "model.head_init=pca", "--out", runs / "iv")
        if not (runs / "ccl" / "summary.json").is_file():
            cli("train", *common, "--loss", "cycle+identical", "--init", runs / "iv", "--out", runs / "ccl")
        # the same path with a few labelled frames: --val-keypoints (the set's validation scenes)
        labelled = ["--val-keypoints", folder / "val" / "annotations.json"]
        if "iv-l" in a.runs and not (runs / "iv-l" / "summary.json").is_file():
            cli("train", *common, *labelled, "--loss", "identical", "--set", "model.head_init=pca", "--out", runs / "iv-l")
        if "ccl-l" in a.runs and not (runs / "ccl-l" / "summary.json").is_file():
            cli("train", *common, *labelled, "--loss", "cycle+identical", "--init", runs / "iv-l", "--out", runs / "ccl-l")
        # the README's collage step: crops cut out of the frames by prepare's masks, from IV
        for key, init in COLLAGE.items():
            if key in a.runs and not (runs / key / "summary.json").is_file():
                cli("train", *common, "--config", "fixed-camera", "--kind", "collage", "--loss", "distributional",
                    "--data", prep / "images", "--set", f"data.collage.conf.mask_dir={prep / 'masks'}",
                    *(labelled if key.endswith("-l") else []), "--init", runs / init, "--out", runs / key)
    finally:
        logging.getLogger("cyclecorr.train").removeHandler(handler)
    return {key: runs / key for key in RUNS if key in a.runs}


class _Capture(logging.Handler):
    def __init__(self, lines: list[str]) -> None:
        super().__init__()
        self.lines = lines

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def recipe_ran(run: Path) -> bool:
    """The run trained with masks and the fixed-camera settings (its saved configuration)."""
    import yaml

    conf = yaml.safe_load((run / "config.yaml").read_text())
    return bool(conf["data"]["masks"]) and float(conf["background"]["randomize"]) > 0


def true_score(model: Path, test_json: Path, cache: Path) -> dict[str, float]:
    from cyclecorr.eval import run_benchmark

    if cache.is_file():
        return json.loads(cache.read_text())
    data = cross_scene_test(test_json, 200)
    (r,) = run_benchmark([model], data, {"resize": None}, names=["m"], progress=False, strict=True)
    out = {"pck@10": r.metrics["keypoints"]["pck@10"]["mean"], "auc": r.metrics["keypoints"]["auc"]["mean"]}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(out))
    return out


def replay_labelled(run: Path, val_json: Path, steps: list[int], cache: Path, confidence: float = 0.95) -> dict[str, Any]:
    """The run's selection replayed with labelled validation on its saved checkpoints: for each
    labelled score (``pck@10``, ``auc`` of ``validation.labelled_points``), the step that
    ``selection.decide`` keeps going through the checkpoints in order, as ``--val-keypoints
    --set validation.score=NAME`` would have chosen (the selection does not change training)."""
    import yaml

    from cyclecorr.eval.datasets import load_dataset
    from cyclecorr.models import load_model
    from cyclecorr.train.selection import decide
    from cyclecorr.train.validation import LABELLED_SCORES, labelled_points

    if cache.is_file():
        return json.loads(cache.read_text())
    conf = yaml.safe_load((run / "config.yaml").read_text())
    validation = conf["validation"]
    data = load_dataset("coco", val_json)
    data.limit_pairs(int(validation["max_pairs"]), seed=0)  # as build_validation does
    resize = validation["resize"] or max(conf["data"]["size"])
    kept: dict[str, Any] = {name: (None, None) for name in LABELLED_SCORES}
    means: dict[int, dict[str, float]] = {}
    for step in steps:
        points = labelled_points(load_model(run / "validation" / f"step={step}.safetensors"), data, resize)
        means[step] = {name: points[name].mean for name in LABELLED_SCORES}
        for name in LABELLED_SCORES:
            if decide(points[name], kept[name][1], confidence).replace:
                kept[name] = (step, points[name])
    out = {"kept": {name: kept[name][0] for name in LABELLED_SCORES}, "scores": means}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(out))
    return out


def spearman(x: list[float], y: list[float]) -> float:
    from scipy.stats import spearmanr

    ok = [i for i in range(len(x)) if np.isfinite(x[i]) and np.isfinite(y[i])]
    if len(ok) < 3:
        return float("nan")
    return float(spearmanr([x[i] for i in ok], [y[i] for i in ok]).statistic)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sets", nargs="+", default=["paper-0", "paper-1", "paper-2", "occluder-3", "occluder-4", "paper-5"])
    p.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS), help="which runs per set (all)")
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--test", type=int, default=40)
    p.add_argument("--render", type=int, nargs=2, default=[240, 320])
    p.add_argument("--size", type=int, nargs=2, default=[120, 160])
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--every", type=int, default=20)
    p.add_argument("--val", type=int, default=8, help="labelled validation scenes per set (for --val-keypoints)")
    p.add_argument("--lr", type=float, default=None, help="a learning rate instead of the preset's (use its own --work)")
    p.add_argument("--work", type=Path, default=WORK)
    a = p.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    results = json.loads((a.work / "summary.json").read_text()) if (a.work / "summary.json").is_file() else {}
    for name in a.sets:
        seed = int(name.rsplit("-", 1)[1])
        # a row is reused only for the settings that made it (its key; rows from before keys are made again)
        key_now = work_key(name, {"seed": seed, "frames": a.frames, "test": a.test, "render": list(a.render),
                                  "val": a.val}, a)
        if results.get(name, {}).get("key") != key_now:
            results.pop(name, None)
        if name in results and all("written_truth" in results[name].get(key, {}) for key in a.runs):
            continue
        folder = make_set(name, seed, a)
        lines: list[str] = []
        runs = train_runs(folder, a, lines)
        test_json = folder / "test" / "annotations.json"
        row: dict[str, Any] = results.get(name) or {"recipe": recipe_ran(runs["ccl"]), "recipe_line": next(
            (m for m in lines if "fixed-camera" in m and "training with" in m), None),
            "prepare": json.loads((a.work / "prep" / name / "prepare.json").read_text())["camera"], "key": key_now,
            "batchnorm_fixed": True}
        for key, run in runs.items():
            if key in row and "written_truth" in row[key]:
                continue
            summary = json.loads((run / "summary.json").read_text())
            if "history" not in summary:  # no validation (collage without labels): the last model
                start = true_score(runs[COLLAGE[key]] / "model.safetensors", test_json,
                                   a.work / "eval" / name / COLLAGE[key] / "written.json")
                written = true_score(run / "model.safetensors", test_json, a.work / "eval" / name / key / "written.json")
                row[key] = {"written": summary["written"], "written_truth": written, "last_truth": written,
                            "best_step": None, "best_truth": None, "start_truth": start, "checkpoints": {},
                            "sentence": summary["sentence"]}
                continue
            checkpoints = {}
            for h in summary["history"]:
                path = run / "validation" / f"step={h['step']}.safetensors"
                if path.is_file():
                    truth = true_score(path, test_json, a.work / "eval" / name / key / f"step={h['step']}.json")
                    checkpoints[h["step"]] = {"truth": truth, **{s: h.get(s) for s in LABEL_FREE if s in h}}
            written = true_score(run / "model.safetensors", test_json, a.work / "eval" / name / key / "written.json")
            last = true_score(run / "last.safetensors", test_json, a.work / "eval" / name / key / "last.json")
            best_step = max(checkpoints, key=lambda s: checkpoints[s]["truth"]["pck@10"])
            steps = sorted(int(h["step"]) for h in summary["history"]
                           if (run / "validation" / f"step={h['step']}.safetensors").is_file())
            replay = replay_labelled(run, folder / "val" / "annotations.json", steps,
                                     a.work / "eval" / name / key / "replay.json")
            row[key] = {"written": summary["written"], "written_truth": written, "last_truth": last, "replay": replay,
                        "best_step": best_step, "best_truth": checkpoints[best_step]["truth"],
                        "start_truth": checkpoints.get(0, {}).get("truth"), "checkpoints": checkpoints,
                        "sentence": summary["sentence"]}
        # another process may be running other sets into the same folder: keep its rows
        summary_path = a.work / "summary.json"
        on_disk = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
        results = {**on_disk, **results, name: row}
        tmp = summary_path.with_name(".summary.json.tmp")
        tmp.write_text(json.dumps(results, indent=1))
        tmp.replace(summary_path)
        print(f"{name}: done", flush=True)
    if (a.work / "summary.json").is_file():
        results = {**json.loads((a.work / "summary.json").read_text()), **results}
    print(report(results))
    (a.work / "table.md").write_text(report(results))
    return 0


def report(results: dict[str, Any]) -> str:
    lines = ["| set | recipe ran | camera shift (cells at 640) | run | written | PCK@10 written | best (step) | start | last |",
             "|---|---|---|---|---|---|---|---|---|"]
    per_score: dict[str, list[float]] = {s: [] for s in LABEL_FREE}
    pooled: dict[str, tuple[list[float], list[float]]] = {s: ([], []) for s in LABEL_FREE}
    for name, row in results.items():
        for key in RUNS:
            if key not in row:
                continue
            r = row[key]
            start = r["start_truth"]["pck@10"] if r["start_truth"] else float("nan")
            mark = "" if "key" in row else " (*)"  # made before the combined loss's reduction changed
            mark += "" if row.get("batchnorm_fixed") else " (bn)"  # validation unfroze BatchNorm
            best = f"{r['best_truth']['pck@10']:.3f} ({r['best_step']})" if r["best_truth"] else "n/a"
            lines.append(f"| {name}{mark} | {'yes' if row['recipe'] else 'no'} | {row['prepare'].get('shift_cells', float('nan')):.3f} | "
                         f"{RUNS[key]} | {r['written']} | {r['written_truth']['pck@10']:.3f} | "
                         f"{best} | {start:.3f} | {r['last_truth']['pck@10']:.3f} |")
            steps = sorted(r["checkpoints"], key=int)
            truth = [r["checkpoints"][s]["truth"]["pck@10"] for s in steps]
            for s in LABEL_FREE:
                vals = [r["checkpoints"][st].get(s) for st in steps]
                if all(v is not None for v in vals):
                    per_score[s].append(spearman(vals, truth))
                    pooled[s][0].extend(vals)
                    pooled[s][1].extend(truth)
    lines += ["", "Labelled selection replayed on the same checkpoints (the set's 8 labelled validation scenes, 95% "
              "paired interval): the step kept and its true test PCK@10 / AUC, beside the start and the best.", "",
              "| set | run | kept by pck@10 | kept by auc | test PCK@10: start / pck@10-kept / auc-kept / best | "
              "test AUC: start / pck@10-kept / auc-kept / best |", "|---|---|---|---|---|---|"]
    for name, row in results.items():
        for key in RUNS:
            r = row.get(key)
            if not r or "replay" not in r:
                continue
            truth = {int(k): v["truth"] for k, v in r["checkpoints"].items()}
            kept = r["replay"]["kept"]
            best_auc = max(truth.values(), key=lambda t: t["auc"])["auc"]

            def at(metric: str, step, truth=truth) -> str:
                return f"{truth[int(step)][metric]:.3f}" if step is not None and int(step) in truth else "n/a"

            lines.append(f"| {name} | {RUNS[key]} | {kept['pck@10']} | {kept['auc']} | {at('pck@10', 0)} / "
                         f"{at('pck@10', kept['pck@10'])} / {at('pck@10', kept['auc'])} / {r['best_truth']['pck@10']:.3f} | "
                         f"{at('auc', 0)} / {at('auc', kept['pck@10'])} / {at('auc', kept['auc'])} / {best_auc:.3f} |")
    lines += ["", "The model each run wrote against the untrained start (IV's step 0: ImageNet features, PCA head) "
              "on the set's test: PCK@10 / AUC.", "",
              "| set | untrained start | " + " | ".join(RUNS[k] for k in FINAL) + " |",
              "|---|---|" + "---|" * len(FINAL)]
    above = {k: [0, 0] for k in FINAL}
    for name, row in results.items():
        start = (row.get("iv") or {}).get("start_truth")
        if not start:
            continue
        cells = []
        for k in FINAL:
            w = (row.get(k) or {}).get("written_truth")
            cells.append(f"{w['pck@10']:.3f} / {w['auc']:.3f}" if w else "")
            if w:
                above[k][0] += w["auc"] > start["auc"]
                above[k][1] += 1
        lines.append(f"| {name} | {start['pck@10']:.3f} / {start['auc']:.3f} | " + " | ".join(cells) + " |")
    lines.append("| written AUC above the start | | " + " | ".join(f"{a} of {n}" for a, n in above.values()) + " |")
    lines += ["", "| label-free score | mean within-run Spearman with true PCK@10 (runs) | pooled Spearman (checkpoints) |",
              "|---|---|---|"]
    for s in LABEL_FREE:
        if per_score[s]:
            within = [v for v in per_score[s] if np.isfinite(v)]
            lines.append(f"| {s} | {np.mean(within):+.2f} ({len(within)}) | {spearman(*pooled[s]):+.2f} ({len(pooled[s][0])}) |")
    if any("key" not in row for row in results.values()):
        lines += ["", "(*) runs made before the combined loss weighed the paper's sums: their CCL + IV used "
                  "`loss.reduction=per_term_mean` (lambda about 0.035 in the paper's terms); IV runs are unaffected."]
    if any(not row.get("batchnorm_fixed") for row in results.values()):
        lines += ["", "(bn) runs made while a validation put the frozen BatchNorm layers back in training mode: "
                  "their validated runs trained with moving statistics after the first validation after the start."]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
