"""Which label-free score ranks the checkpoints of a fixed-camera run? A search over candidates.

Reads the runs of ``benchmarks/fixed_camera_path.py`` (each keeps every validated model in
``validation/step=N.safetensors`` and its true test PCK@10 / AUC in ``eval/``) and scores every
checkpoint on the run's own held-out frames (its ``split.json``, masks from the set's ``prepare``)
with each candidate below. Reported: the Spearman correlation of each candidate with the true
test PCK@10 and AUC within runs (mean over runs) and pooled over all checkpoints.

Candidates (``validation.label_free_points`` unless said otherwise):

* the validation's scores at its radius (8 px at the training size) and at finer radii (4, 2 px);
* ``far``: the same with B the held-out frame furthest in the recording order (half the held-out
  set away) instead of the next one;
* ``agree_start``: the share of foreground points whose nearest cell in B is within the radius of
  the start model's (the model's agreement with where it began);
* ``sharp_fg``: minus the mean spatial standard deviation (pixels) of the A -> B matching
  distribution at the training temperature on foreground points (how peaked the matches are).

    python benchmarks/label_free_search.py

Writes ``benchmarks/results/label_free_search/summary.json`` and ``table.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PATH_RESULTS = ROOT / "benchmarks" / "results" / "fixed_camera_path"
RESULTS = ROOT / "benchmarks" / "results" / "label_free_search"
RUN_KEYS = ("iv", "ccl", "iv-l", "ccl-l")  # the unordered-frame runs (collage runs hold nothing out)


def held_out(run: Path, prep: Path, size: tuple[int, int], limit: int = 32):
    """The run's held-out frames and their masks, as its validation loaded them."""
    from cyclecorr.data.images import match_masks
    from cyclecorr.train.validation import load_held_out

    paths = [Path(p) for p in json.loads((run / "split.json").read_text())["validation"]][:limit]
    masks = match_masks(prep / "masks", paths, root=prep / "images")
    return load_held_out(paths, masks, size)


# candidates whose selection is replayed (selection.decide over the checkpoints, as a run would)
SELECT = ("fg_to_fg@8", "cycle@8", "cycle_fg@8", "identical@8", "identical_fg@8", "cycle@4", "cycle_fg@4")


def candidate_scores(model, triplets, far, start_cells: torch.Tensor | None,
                     temperature: float) -> tuple[dict[str, float], torch.Tensor, dict]:
    from cyclecorr.ops.correspondence import argmax_match, match_distribution, sample_descriptors
    from cyclecorr.train.validation import describe_batches, label_free_points

    out: dict[str, float] = {}
    points_of = {}
    for radius in (8.0, 4.0, 2.0):
        for name, points in label_free_points(model, triplets, radius).items():
            if radius == 8.0 or name != "fg_to_fg":  # fg_to_fg does not depend on the radius
                out[f"{name}@{radius:g}"] = points.mean
                if f"{name}@{radius:g}" in SELECT:
                    points_of[f"{name}@{radius:g}"] = points
    for name, points in label_free_points(model, far, 8.0).items():
        out[f"far_{name}@8"] = points.mean
    model.eval()
    desc = describe_batches(model, triplets.images)
    stride = int(model.stride)
    fg = triplets.foreground.bool() & triplets.valid.bool()
    query = sample_descriptors(desc, triplets.points, stride)
    cells, _ = argmax_match(query, desc[triplets.partner], stride)
    if start_cells is not None:
        out["agree_start@8"] = float(((cells - start_cells).norm(dim=-1) <= 8.0)[fg].double().mean())
    dist = match_distribution(query, desc[triplets.partner], stride, temperature)
    out["sharp_fg"] = -float(dist.var.sum(-1).clamp_min(0).sqrt()[fg].mean())
    return out, cells, points_of


def spearman(x, y) -> float:
    from scipy.stats import spearmanr

    ok = [i for i in range(len(x)) if np.isfinite(x[i]) and np.isfinite(y[i])]
    if len(ok) < 3 or len({x[i] for i in ok}) < 2:
        return float("nan")
    return float(spearmanr([x[i] for i in ok], [y[i] for i in ok]).statistic)


def main(argv=None) -> int:
    import yaml

    from cyclecorr.models import load_model
    from cyclecorr.train.selection import decide
    from cyclecorr.train.validation import Triplets, build_triplets

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--path-results", type=Path, default=PATH_RESULTS, help="the fixed-camera path's results folder")
    p.add_argument("--sets", nargs="+", default=None, help="only these sets (default: all)")
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args(argv)
    torch.set_grad_enabled(False)
    rows: dict[str, dict[str, dict]] = {}
    cache = a.out / "summary.json"
    if cache.is_file():
        # JSON keys are strings: the steps back to ints
        rows = {name: {k if k == "kept" else int(k): v for k, v in run.items()}
                for name, run in json.loads(cache.read_text())["runs"].items()}
    for run_set in sorted(d for d in (a.path_results / "runs").iterdir() if d.is_dir() and ".old-" not in d.name
                          and (a.sets is None or d.name in a.sets)):
        for key in RUN_KEYS:
            run = run_set / key
            name = f"{run_set.name}/{key}"
            if name in rows or not (run / "summary.json").is_file():
                continue
            steps = sorted(int(f.stem.split("=")[1]) for f in (run / "validation").glob("step=*.safetensors"))
            truths = {s: a.path_results / "eval" / run_set.name / key / f"step={s}.json" for s in steps}
            if len(steps) < 3 or not all(t.is_file() for t in truths.values()) or 0 not in steps:
                continue
            conf = yaml.safe_load((run / "config.yaml").read_text())
            images, masks = held_out(run, a.path_results / "prep" / run_set.name, tuple(conf["data"]["size"]))
            triplets = build_triplets(images, masks, conf["augment"], int(conf["validation"]["points"]),
                                      int(conf["trainer"]["seed"]))
            v = images.shape[0]
            far = Triplets(**{**triplets.__dict__, "partner": (torch.arange(v) + v // 2) % v})
            start_cells = None
            per_step = {}
            kept = {c: (None, None) for c in SELECT}
            for step in steps:
                model = load_model(run / "validation" / f"step={step}.safetensors")
                scores, cells, points_of = candidate_scores(model, triplets, far, start_cells,
                                                            float(conf["loss"]["temperature"]))
                if step == 0:
                    start_cells = cells
                    scores["agree_start@8"] = 1.0
                for c in SELECT:
                    if decide(points_of[c], kept[c][1], 0.95).replace:
                        kept[c] = (step, points_of[c])
                per_step[step] = {"scores": scores, "truth": json.loads(truths[step].read_text())}
            rows[name] = {**per_step, "kept": {c: kept[c][0] for c in SELECT}}
            a.out.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps({"runs": rows}, indent=1))
            print(f"{name}: {len(steps)} checkpoints", flush=True)
    table = report(rows)
    print(table)
    (a.out / "table.md").write_text(table)
    return 0


def steps_of(run: dict) -> dict:
    return {k: v for k, v in run.items() if k != "kept"}


def report(rows: dict[str, dict]) -> str:
    kept = {name: run.get("kept", {}) for name, run in rows.items()}
    rows = {name: steps_of(run) for name, run in rows.items()}
    names = sorted({n for run in rows.values() for s in run.values() for n in s["scores"]})
    checkpoints = sum(len(r) for r in rows.values())
    lines = [f"{len(rows)} runs, {checkpoints} checkpoints.", "",
             "| candidate | within-run Spearman, PCK@10 (runs) | within-run, AUC | pooled, PCK@10 | pooled, AUC |",
             "|---|---|---|---|---|"]
    for n in names:
        within = {m: [] for m in ("pck@10", "auc")}
        pooled = {m: ([], []) for m in ("pck@10", "auc")}
        for run in rows.values():
            steps = sorted(run, key=int)
            x = [run[s]["scores"].get(n, float("nan")) for s in steps]
            for m in within:
                y = [run[s]["truth"][m] for s in steps]
                r = spearman(x, y)
                if np.isfinite(r):
                    within[m].append(r)
                pooled[m][0].extend(x)
                pooled[m][1].extend(y)
        lines.append(f"| {n} | {np.mean(within['pck@10']):+.2f} ({len(within['pck@10'])}) | {np.mean(within['auc']):+.2f} | "
                     f"{spearman(*pooled['pck@10']):+.2f} | {spearman(*pooled['auc']):+.2f} |")
    lines += ["", "Selection replayed with each candidate (95% paired interval over the held-out points, as "
              "`validation.score` would keep): runs where the kept model is not the start, and its true test AUC "
              "against the start's (mean gain over all runs; runs kept below the start).", "",
              "| candidate | moved (runs) | kept above start on the test | kept below | mean test AUC gain |",
              "|---|---|---|---|---|"]
    for c in SELECT:
        moved = above = below = 0
        gains = []
        for name in rows:
            step = kept[name].get(c)
            if step is None:
                continue
            truth, start = rows[name][step]["truth"]["auc"], rows[name][0]["truth"]["auc"]
            moved += int(step) != 0
            above += truth > start
            below += truth < start
            gains.append(truth - start)
        lines.append(f"| {c} | {moved} ({len(gains)}) | {above} | {below} | {np.mean(gains):+.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
