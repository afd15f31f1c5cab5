"""Validation during training: held-out images, label-free scores, labelled PCK, the best model.

Unordered training has no labels, and its loss keeps falling while cross-scene matching can get
worse than the untrained start (docs/validation.md). Every run therefore holds out a share of its
images (never trained on) and scores the network on them at step 0 and at every checkpoint.

Label-free scores (higher is better, all in [0, 1]), on fixed held-out triplets ``(A, A^, B)``:
``A`` a held-out image, ``A^`` a fixed augmented copy of it (known map), ``B`` another held-out
image. Matching is hard (argmax over the stride-8 cells), not the training's soft expectation:

* ``cycle``: A's point -> its nearest cell in B -> that cell's nearest cell in A^ lands within
  ``radius`` pixels of the point's true place in A^ (the training cycle, made discrete).
* ``mutual``: the same cycle back into A itself (no augmentation): nearest neighbours that are mutual
  within ``radius``.
* ``identical``: A's point -> its nearest cell in A^ within ``radius`` (augmentation invariance).
* ``fg_to_fg`` (with masks only): the share of A's foreground points whose nearest cell in B is on
  B's foreground: a static-scene shortcut sends them to the background where the object stood.
* ``*_fg``: ``cycle``, ``mutual``, ``identical`` over A's foreground points only (with masks).

Labelled validation (``validation.keypoints``, COCO keypoints as ``cyclecorr evaluate`` reads them):
PCK@10 and AUC of :func:`cyclecorr.eval.evaluate` with the network being trained. The labelled
images are taken out of the training images first (:func:`annotated_images`: by resolved path, and
by file name for entries that hold only a name) and named in ``split.json`` (``annotated``).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from cyclecorr.files import atomic_write_text
from cyclecorr.geometry.augment import PairAugmentation, sample_keypoints
from cyclecorr.models import save_model
from cyclecorr.ops.correspondence import argmax_match, pixel_to_cell, sample_descriptors
from cyclecorr.train.config import check_value
from cyclecorr.train.datasets import is_image_folder
from cyclecorr.train.selection import (  # noqa: F401 - the score names are re-exported
    LABEL_FREE_SCORES,
    LABELLED_SCORES,
    SCORE_CHOICES,
    SELECTION_RULES,
    PointScores,
    decide,
)

log = logging.getLogger("cyclecorr.train")


# -- the split ---------------------------------------------------------------------------------
def split_holdout(count: int, fraction: float, minimum: int, seed: int) -> tuple[list[int], list[int]]:
    """Indices ``(train, held_out)`` of ``count`` images, the held-out ones chosen by ``seed``:
    ``round(fraction * count)`` of them, raised to ``minimum`` where that keeps three quarters for
    training. ``held_out`` is empty when ``fraction`` is 0 or fewer than two would be held out (a
    set of fewer than 8 images)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"validation.fraction must be in [0, 1), got {fraction}")
    n_val = max(int(round(fraction * count)), min(int(minimum), count // 4)) if fraction > 0 else 0
    if n_val < 2 or count - n_val < 2:
        return list(range(count)), []
    rng = np.random.default_rng([int(seed), 7])
    held = sorted(int(i) for i in rng.choice(count, n_val, replace=False))
    chosen = set(held)
    return [i for i in range(count) if i not in chosen], held


def write_split(path: Path, train: Sequence[str], held_out: Sequence[str], seed: int, source: str,
                annotated: Sequence[str] = ()) -> None:
    """The split as JSON (``source``, ``seed``, ``train``, ``validation`` file lists, and
    ``annotated``: the training folder's images that the labelled keypoints use, never trained on)."""
    record = {"source": source, "seed": seed, "train": [str(p) for p in train], "validation": [str(p) for p in held_out],
              "annotated": [str(p) for p in annotated]}
    atomic_write_text(path, json.dumps(record, indent=1))


def annotated_images(paths: Sequence[str | Path], labels: str | Path) -> list[int]:
    """Indices of ``paths`` (training images) that the COCO keypoints file ``labels`` labels.

    An image entry matches a training image when its ``file_name``, resolved as the COCO reader
    resolves it (relative to the file's folder, its ``images/``, ...), is the same file (resolved
    path, links followed); an entry that holds only a name (``frame-000012.png``, no folder: CVAT
    and Label Studio exports) also matches every training image of that name, wherever it lies.
    """
    from cyclecorr.eval.datasets.coco import labelled_images

    entries = labelled_images(labels)
    files = {p.resolve() for _, p in entries if p.exists()}
    names = {Path(name).name for name, _ in entries if len(Path(name).parts) == 1}
    return [i for i, p in enumerate(paths) if Path(p).name in names or Path(p).resolve() in files]


# -- label-free scores -------------------------------------------------------------------------
@dataclass
class Triplets:
    """Fixed held-out triplets: ``A (V, 3, H, W)``, its augmented copy ``A^``, the index of B per A,
    points ``(V, N, 2)`` in A and their true places in A^, ``valid (V, N)``, ``foreground (V, N)``
    (None without masks) and the cell masks of B's foreground ``(V, h, w)`` (None without masks)."""

    images: torch.Tensor
    augmented: torch.Tensor
    partner: torch.Tensor
    points: torch.Tensor
    points_augmented: torch.Tensor
    valid: torch.Tensor
    foreground: torch.Tensor | None
    masks: torch.Tensor | None


def build_triplets(images: torch.Tensor, masks: torch.Tensor | None, augment_conf: dict[str, Any],
                   num_points: int, seed: int) -> Triplets:
    """Held-out triplets from ``images (V, 3, H, W)`` (V >= 2) and optional ``masks (V, 1, H, W)``:
    the augmentation and the points are drawn once, from ``seed``, so every validation of a run
    (and of a resumed run) scores the same triplets. With masks, half the points lie on the
    foreground (where there is one)."""
    if images.shape[0] < 2:
        raise ValueError(f"validation needs at least 2 held-out images, got {images.shape[0]}")
    view = PairAugmentation(augment_conf)(images, masks, seed=int(seed))
    generator = torch.Generator().manual_seed(int(seed) + 1)
    sample = sample_keypoints(
        view, num_points, generator=generator, foreground=masks,
        foreground_fraction=0.5 if masks is not None else 0.0,
    )
    v = images.shape[0]
    partner = (torch.arange(v) + 1) % v  # B: the next held-out image (always another image)
    return Triplets(images, view.image, partner, sample.points_a, sample.points_b, sample.valid,
                    sample.on_foreground if masks is not None else None, masks)


def _share(hit: torch.Tensor, where: torch.Tensor) -> float:
    count = where.sum()
    return float((hit & where).sum() / count) if count > 0 else float("nan")


@torch.no_grad()
def describe_batches(model: torch.nn.Module, images: torch.Tensor, batch: int = 8) -> torch.Tensor:
    """``model`` over ``images`` in batches, on the model's device: ``(V, D, h, w)`` float32, CPU."""
    device = next(model.parameters()).device
    return torch.cat([model(images[i : i + batch].to(device)).float().cpu() for i in range(0, images.shape[0], batch)])


@torch.no_grad()
def label_free_points(model: torch.nn.Module, triplets: Triplets, radius: float) -> dict[str, PointScores]:
    """Per-point values (1 hit, 0 miss, NaN not scored) of the label-free scores of ``model`` (a
    ``DescriptorNet``; evaluated in eval mode, its training mode restored) on ``triplets``, each
    point's cluster its held-out image. Keys: ``LABEL_FREE_SCORES`` that apply (the ``fg`` ones
    need masks)."""
    was_training = model.training
    model.eval()
    try:
        desc_a = describe_batches(model, triplets.images)
        desc_ahat = describe_batches(model, triplets.augmented)
    finally:
        model.train(was_training)
    stride = int(getattr(model, "stride", 8))
    desc_b = desc_a[triplets.partner]
    query = sample_descriptors(desc_a, triplets.points, stride)  # V, N, D
    in_b, _ = argmax_match(query, desc_b, stride)  # V, N, 2 (cell centres of B)
    # The descriptor of B's matched cell itself (hard matching: no interpolation).
    cells = pixel_to_cell(in_b, stride).round().long()
    h, w = desc_b.shape[-2:]
    flat = desc_b.flatten(2)  # V, D, h*w
    index = (cells[..., 1].clamp(0, h - 1) * w + cells[..., 0].clamp(0, w - 1))  # V, N
    back_query = torch.gather(flat, 2, index.unsqueeze(1).expand(-1, flat.shape[1], -1)).transpose(1, 2)
    cycle_pred, _ = argmax_match(back_query, desc_ahat, stride)
    mutual_pred, _ = argmax_match(back_query, desc_a, stride)
    identical_pred, _ = argmax_match(query, desc_ahat, stride)

    valid = triplets.valid.bool()
    clusters = torch.arange(valid.shape[0]).unsqueeze(1).expand_as(valid).reshape(-1).numpy()

    def points(hit: torch.Tensor, where: torch.Tensor) -> PointScores:
        values = torch.where(where, hit.double(), torch.full_like(hit, float("nan"), dtype=torch.float64))
        return PointScores(values.reshape(-1).numpy(), clusters)

    hits = {
        "cycle": (cycle_pred - triplets.points_augmented).norm(dim=-1) <= radius,
        "mutual": (mutual_pred - triplets.points).norm(dim=-1) <= radius,
        "identical": (identical_pred - triplets.points_augmented).norm(dim=-1) <= radius,
    }
    out = {name: points(hit, valid) for name, hit in hits.items()}
    if triplets.foreground is not None and triplets.masks is not None:
        fg = triplets.foreground.bool() & valid
        for name, hit in hits.items():
            out[f"{name}_fg"] = points(hit, fg)
        cell_fg = torch.nn.functional.adaptive_max_pool2d(triplets.masks.float(), (h, w))[:, 0] > 0.5
        b_fg = cell_fg[triplets.partner].flatten(1)  # V, h*w
        out["fg_to_fg"] = points(torch.gather(b_fg, 1, index), fg)
    return out


def label_free_scores(model: torch.nn.Module, triplets: Triplets, radius: float) -> dict[str, float]:
    """The label-free scores of ``model`` on ``triplets``: the means of :func:`label_free_points`."""
    return {name: p.mean for name, p in label_free_points(model, triplets, radius).items()}


# -- labelled scores ---------------------------------------------------------------------------
class LiveDescriber:
    """The network being trained as a ``cyclecorr.eval`` method (its stride-8 map, unit length)."""

    def __init__(self, model: torch.nn.Module, name: str = "training") -> None:
        self.model, self.name = model, name
        self.device = next(model.parameters()).device

    @torch.no_grad()
    def describe_coarse(self, image: torch.Tensor) -> tuple[torch.Tensor, int]:
        return self.model(image.to(self.device, torch.float32)).float().cpu(), int(self.model.stride)

    @torch.no_grad()
    def describe(self, image: torch.Tensor) -> torch.Tensor:
        return self.model.describe(image.to(self.device, torch.float32), upsample=True).float().cpu()


def labelled_points(model: torch.nn.Module, dataset, resize: int | None) -> dict[str, PointScores]:
    """Per-keypoint PCK@10 and AUC of ``model`` on a keypoint dataset (``cyclecorr.eval``, eval
    mode), each keypoint's cluster its labelled pair."""
    from cyclecorr.eval import evaluate
    from cyclecorr.eval.metrics import keypoint_table

    was_training = model.training
    model.eval()
    try:
        result = evaluate(LiveDescriber(model), dataset, resize=resize, progress=False)
    finally:
        model.train(was_training)
    tables = [keypoint_table(np.asarray(e, dtype=np.float64), 1.0) for e in result.errors]
    clusters = np.concatenate([np.full(len(e), i) for i, e in enumerate(result.errors)] or [np.zeros(0)]).astype(np.int64)
    out = {}
    for name in LABELLED_SCORES:
        values = np.concatenate([t[name] for t in tables]) if tables else np.zeros(0)
        out[name] = PointScores(values.astype(np.float64), clusters)
    return out


def labelled_scores(model: torch.nn.Module, dataset, resize: int | None) -> dict[str, float]:
    """PCK@10 and AUC of ``model`` on a keypoint dataset: the means of :func:`labelled_points`."""
    return {name: p.mean for name, p in labelled_points(model, dataset, resize).items()}


def heatmap_figure(model: torch.nn.Module, dataset, resize: int | None):
    """A matplotlib figure of one query of the first pair: source point, similarity over the target,
    the true and the predicted location (logged to TensorBoard with labelled validation)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch.nn.functional as F

    from cyclecorr.data.images import resize_long_side, to_tensor

    pair = dataset.pairs[0]
    src, tgt = dataset.load_image(pair.source), dataset.load_image(pair.target)
    # as evaluate(resize=...) sees the images; pixel centres scale about the corner
    src_r, tgt_r = resize_long_side(src, resize), resize_long_side(tgt, resize)
    scale, tscale = src_r.shape[1] / src.shape[1], tgt_r.shape[1] / tgt.shape[1]
    src, tgt = src_r, tgt_r
    point = (torch.as_tensor(pair.points_source[:1], dtype=torch.float32) + 0.5) * scale - 0.5
    truth = (np.asarray(pair.points_target[0]) + 0.5) * tscale - 0.5
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            desc_s = model.describe(to_tensor(src)[None], upsample=True)
            desc_t = model.describe(to_tensor(tgt)[None], upsample=True)
    finally:
        model.train(was_training)
    q = sample_descriptors(desc_s, point[None])[0, 0]
    heat = torch.einsum("d,dhw->hw", q, F.normalize(desc_t[0], dim=0)).numpy()
    pred = np.unravel_index(np.argmax(heat), heat.shape)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    axes[0].imshow(src)
    axes[0].plot(point[0, 0], point[0, 1], "c+", markersize=12, mew=2)
    axes[0].set_title("query")
    axes[1].imshow(tgt)
    axes[1].imshow(heat, cmap="jet", alpha=0.5, vmin=-1, vmax=1)
    axes[1].plot(truth[0], truth[1], "g+", markersize=12, mew=2, label="true")
    axes[1].plot(pred[1], pred[0], "rx", markersize=10, mew=2, label="best match")
    axes[1].legend(loc="lower right", fontsize=7)
    axes[1].set_title("cosine similarity")
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    return fig


def summary_sentence(score: str, start: float | None, best: float, best_step: int, last: float, last_step: int,
                     confidence: float = 0.0) -> str:
    """One sentence a user understands about what the run wrote as ``model.safetensors``."""
    fmt = lambda v: "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"  # noqa: E731
    if last_step == 0:
        return f"no training steps: wrote the start (the {score} score {fmt(start)})"
    if score == "start":
        return ("without labels or foreground masks no validation score tells whether training helped "
                f"(docs/validation.md), so the start was kept; the network after step {last_step} is in "
                "last.safetensors (--val-keypoints selects by labelled keypoints)")
    if best_step == 0:
        tail = "" if last_step == 0 else f" (last: {fmt(last)} at step {last_step}, in last.safetensors)"
        noise = f" beyond its {confidence:.0%} interval" if confidence > 0 else ""
        return f"training did not improve on the start by the {score} score ({fmt(start)}){noise}{tail}; wrote the start"
    tail = "" if best_step == last_step else f" (last: {fmt(last)} at step {last_step}, in last.safetensors)"
    return f"training improved the {score} score from {fmt(start)} to {fmt(best)} at step {best_step}{tail}; wrote that model"


# -- the callback ------------------------------------------------------------------------------
class Validation(Callback):
    """Scores the network at step 0 (the start) and every ``every`` steps, logs the scores
    (``val/<name>`` in TensorBoard and CSV), keeps the best model so far, the start included, in
    ``out/model.safetensors``, and at the end writes ``out/summary.json``.

    A candidate replaces the kept model only when its paired gain over the kept model's scores on
    the same held-out points clears the two-sided ``confidence`` interval
    (:mod:`cyclecorr.train.selection`); each decision is printed and kept in the history.

    The selection state (the history, the kept model's step and per-point values) is part of the
    training checkpoint (``state_dict``), so a resumed run keeps it. A run resumed with another
    ``validation.score`` re-scores the kept model (``model.safetensors``) by the new score.
    """

    def __init__(self, out: Path, score: str, every: int, triplets: Triplets | None = None, radius: float = 8.0,
                 keypoints=None, resize: int | None = None, patience: int = 0, save_models: bool = False,
                 held_out: int = 0, confidence: float = 0.95) -> None:
        self.out, self.score, self.every = Path(out), score, max(1, int(every))
        self.triplets, self.radius = triplets, float(radius)
        self.keypoints, self.resize = keypoints, resize
        self.patience, self.save_models, self.held_out = int(patience), bool(save_models), int(held_out)
        self.confidence = float(confidence)
        self.history: list[dict[str, Any]] = []
        self.best: dict[str, Any] | None = None  # {"step", "value", "points": PointScores state or None}
        self.since_best = 0
        self.summary: dict[str, Any] | None = None
        self.seconds = 0.0  # time spent scoring in this process (the cost of validation)
        self.validations = 0  # validations run in this process
        self.rescore = False  # the checkpoint selected by another score: re-score the kept model

    # Lightning keeps this in every checkpoint (plain types only: loads with weights_only=True).
    def state_dict(self) -> dict[str, Any]:
        return {"history": self.history, "best": self.best, "since_best": self.since_best, "score": self.score}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.history = list(state.get("history", []))
        self.since_best = int(state.get("since_best", 0))
        self.best = state.get("best")
        if state.get("score", self.score) != self.score:
            log.warning("the checkpoint selected by validation score %s, now %s: the kept model is re-scored by %s",
                        state.get("score"), self.score, self.score)
            self.rescore = True

    def point_scores(self, model: torch.nn.Module) -> dict[str, PointScores]:
        out: dict[str, PointScores] = {}
        if self.triplets is not None:
            out.update(label_free_points(model, self.triplets, self.radius))
        if self.keypoints is not None:
            out.update(labelled_points(model, self.keypoints, self.resize))
        return out

    def scores(self, model: torch.nn.Module) -> dict[str, float]:
        return {name: p.mean for name, p in self.point_scores(model).items()}

    def selection_value(self, step: int, scores: dict[str, float]) -> float:
        if self.score == "start":  # the rule, not a measurement: the start is the model
            return 1.0 if step == 0 else 0.0
        return scores[self.score]

    def _kept_points(self) -> PointScores | None:
        points = (self.best or {}).get("points")
        return PointScores.from_state(points) if points is not None else None

    def rescore_kept(self, module) -> None:
        """Score ``model.safetensors`` (the kept model) by the current score: the new reference."""
        import copy

        from cyclecorr.models.checkpoint import load_state_dict_file, read_checkpoint_info

        self.rescore = False
        path = self.out / "model.safetensors"
        if not path.is_file() or self.score in SELECTION_RULES:
            log.warning("no kept model to re-score (%s); the next validation is kept", path)
            self.best = None
            return
        model = copy.deepcopy(module.model)
        model.load_state_dict(load_state_dict_file(path))
        points = self.point_scores(model)[self.score]
        extra = read_checkpoint_info(path).get("extra") or {}
        step = int(extra.get("step", (self.best or {}).get("step", 0)))
        self.best = {"step": step, "value": points.mean, "points": points.to_state()}
        log.info("re-scored the kept model (step %d) by %s: %.4f", step, self.score, points.mean)

    def validate(self, trainer, module) -> None:
        step = int(trainer.global_step)
        if self.history and self.history[-1]["step"] >= step:
            return  # this step was scored already (skipped steps, the end of a run at a checkpoint step)
        if self.rescore:
            self.rescore_kept(module)
        started = time.perf_counter()
        points = self.point_scores(module.model)
        self.seconds += time.perf_counter() - started
        self.validations += 1
        scores = {name: p.mean for name, p in points.items()}
        if self.score not in scores and self.score not in SELECTION_RULES:
            raise ValueError(f"validation.score {self.score!r} is not available here; computed: {sorted(scores)}")
        for logger in trainer.loggers:
            logger.log_metrics({f"val/{k}": v for k, v in scores.items()}, step=step)
        if self.keypoints is not None:
            self._log_figure(trainer, module, step)
        value = self.selection_value(step, scores)
        if self.score in SELECTION_RULES:
            replace = self.best is None
            record = {"replace": replace, "reason": "first model" if replace else "the rule keeps the start"}
        else:
            decision = decide(points[self.score], self._kept_points() if self.best else None, self.confidence)
            replace, record = decision.replace, decision.to_dict()
        self.history.append({"step": step, **scores, "decision": record})
        if replace:
            kept = points.get(self.score)
            self.best = {"step": step, "value": value, "points": kept.to_state() if kept is not None else None}
            self.since_best = 0
            if trainer.is_global_zero:
                save_model(module.model, self.out / "model.safetensors", extra={"step": step, "score": self.score,
                                                                               "value": value})
        else:
            self.since_best += 1
        if self.save_models and trainer.is_global_zero:
            save_model(module.model, self.out / "validation" / f"step={step}.safetensors", extra={"step": step})
        shown = ", ".join(f"{k} {v:.3f}" for k, v in scores.items())
        verdict = "kept this model" if replace else f"kept step {self.best['step']}"
        log.info("validation at step %d: %s; by %s: %s (%s)", step, shown, self.score, verdict, record["reason"])
        if self.patience and self.since_best >= self.patience:
            log.info("early stop: %d validations without improvement of %s", self.since_best, self.score)
            trainer.should_stop = True

    def _log_figure(self, trainer, module, step: int) -> None:
        for logger in trainer.loggers:
            if hasattr(getattr(logger, "experiment", None), "add_figure"):
                try:
                    fig = heatmap_figure(module.model, self.keypoints, self.resize)
                except Exception as err:  # a figure is never worth a failed run
                    log.warning("validation heatmap figure failed: %s", err)
                    return
                logger.experiment.add_figure("val/heatmap", fig, global_step=step)

    def on_train_start(self, trainer, module) -> None:
        if trainer.global_step == 0:
            self.validate(trainer, module)
        elif self.rescore:
            self.rescore_kept(module)

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        if trainer.global_step > 0 and trainer.global_step % self.every == 0:
            self.validate(trainer, module)

    def on_train_end(self, trainer, module) -> None:
        self.finish(trainer, module)

    def finish(self, trainer, module) -> None:
        """The last validation and the summary (Lightning runs no training hook for 0 steps: the
        caller finishes then)."""
        self.validate(trainer, module)
        self.summary = self.make_summary()
        if trainer.is_global_zero:
            write_summary(self.out, self.summary)
        log.info(self.summary["sentence"])

    def make_summary(self) -> dict[str, Any]:
        first, last = self.history[0], self.history[-1]
        for h in self.history:  # the selection rule's value beside the measured scores
            h.setdefault(self.score, self.selection_value(h["step"], h))
        start = first[self.score] if first["step"] == 0 else None
        best_step = int(self.best["step"])
        best = next((h for h in self.history if h["step"] == best_step), {self.score: self.best["value"]})
        return {
            "score": self.score,
            "confidence": self.confidence if self.score not in SELECTION_RULES else None,
            "held_out_images": self.held_out,
            "start": start,
            "best": {"step": best_step, "value": best[self.score]},
            "last": {"step": int(last["step"]), "value": last[self.score]},
            "written": "start" if best_step == 0 else f"step {best_step}",
            "model": str(self.out / "model.safetensors"),
            "last_model": str(self.out / "last.safetensors"),
            "sentence": summary_sentence(self.score, start, best[self.score], best_step, last[self.score],
                                         int(last["step"]), self.confidence),
            "validations": len(self.history),
            "validation_every": self.every,
            "validation_seconds": round(self.seconds, 2),
            "seconds_per_validation": round(self.seconds / self.validations, 3) if self.validations else None,
            "history": self.history,
        }


# -- from a training config --------------------------------------------------------------------
def load_held_out(paths: Sequence[Path], masks: Sequence[Path] | None, size: tuple[int, int]):
    """Held-out images ``(V, 3, H, W)`` at the training size ``(H, W)`` (centre crop) and their masks
    ``(V, 1, H, W)`` (None without), as validation scores them."""
    from cyclecorr.data.images import apply_resize, load_image, load_mask, plan_resize, to_tensor

    images, mask_tensors = [], []
    for k, path in enumerate(paths):
        image = load_image(path)
        plan = plan_resize(image.shape[:2], size, "crop")  # the centre crop: the same every time
        images.append(to_tensor(apply_resize(image, plan)))
        if masks is not None:
            mask = apply_resize(load_mask(masks[k]), plan, interpolation="nearest")
            mask_tensors.append((to_tensor(mask) > 0.5).float())
    return torch.stack(images), (torch.stack(mask_tensors) if masks is not None else None)


def choose_score(conf: dict[str, Any], has_masks: bool, labelled: bool) -> str:
    """``validation.score``; ``auto``: AUC with keypoints (over PCK@1..50: with a few labelled frames
    PCK@10 alone is too coarse to see a gain through its interval), else the measured label-free
    default."""
    name = conf["validation"]["score"]
    check_value("validation.score", name)  # the configuration's own check (a dict not built by build_config)
    if name == "auto":
        return "auc" if labelled else "fg_to_fg" if has_masks else "start"
    if name in LABELLED_SCORES and not labelled:
        raise ValueError(f"validation.score {name!r} needs labelled keypoints (validation.keypoints, --val-keypoints)")
    if (name.endswith("_fg") or name == "fg_to_fg") and not has_masks:
        raise ValueError(f"validation.score {name!r} needs foreground masks (data.masks, --masks)")
    return name


def build_validation(conf: dict[str, Any], dataset, out: Path) -> Validation | None:
    """The validation of a run, or None when it has none. Holds the images out of ``dataset``
    (an ``UnorderedImageDataset``: its ``keep_images``) and writes ``out/split.json``; a resumed
    run reads the split back from that file, so it holds out the same images."""
    v = conf["validation"]
    every = int(v["every"]) or int(conf["trainer"]["checkpoint_every"])
    size = tuple(conf["data"]["size"])
    keypoints = None
    if v["keypoints"]:
        from cyclecorr.eval.datasets import load_dataset

        keypoints = load_dataset("coco", v["keypoints"])
        if not keypoints.pairs:
            raise ValueError(f"{v['keypoints']}: no keypoint pairs to validate with")
        keypoints.limit_pairs(v["max_pairs"], seed=0)
    held_paths: list[Path] = []
    held_masks: list[Path] | None = None
    annotated: list[Path] = []
    if keypoints is not None and hasattr(dataset, "keep_images"):  # image folders and collage crop sources
        annotated = _take_out_annotated(dataset, v["keypoints"])
    if v["root"]:
        from cyclecorr.data.images import find_images

        held_paths = find_images(v["root"])
        if len(held_paths) < 2:
            raise ValueError(f"validation folder {v['root']}: needs at least 2 images, found {len(held_paths)}")
    elif is_image_folder(conf["data"]["kind"]) and hasattr(dataset, "keep_images") and v["fraction"] > 0:
        held_paths, held_masks = _split(dataset, conf, out, annotated)
    if annotated and not (out / "split.json").is_file():  # no held-out split: still name them
        out.mkdir(parents=True, exist_ok=True)
        write_split(out / "split.json", [str(p) for p in dataset.paths], [], int(conf["trainer"]["seed"]),
                    str(conf["data"]["root"]), annotated)
    if not held_paths and keypoints is None:
        return None
    triplets = None
    if held_paths:
        use = slice(0, int(v["max_images"]))
        images, masks = load_held_out(held_paths[use], held_masks[use] if held_masks else None, size)
        triplets = build_triplets(images, masks, conf["augment"], int(v["points"]), int(conf["trainer"]["seed"]))
    score = choose_score(conf, triplets is not None and triplets.masks is not None, keypoints is not None)
    if triplets is None and score not in LABELLED_SCORES:
        raise ValueError(f"validation.score {score!r} needs held-out images")
    resize = v["resize"] if v["resize"] else max(size)
    log.info("validation every %d steps on %s; selecting by %s", every,
             ", ".join(filter(None, [f"{len(held_paths)} held-out images" if held_paths else "",
                                     f"{len(keypoints.pairs)} labelled pairs" if keypoints else ""])), score)
    return Validation(out, score, every, triplets, float(v["radius"]), keypoints, resize, int(v["patience"]),
                      bool(v["save_models"]), held_out=len(held_paths), confidence=float(v["confidence"]))


def _take_out_annotated(dataset, labels: str | Path) -> list[Path]:
    """Remove the images ``labels`` labels from ``dataset`` (never trained on); their paths."""
    paths = [Path(p) for p in dataset.paths]
    taken = set(annotated_images(paths, labels))
    if not taken:
        log.info("--val-keypoints %s: none of its images is among the training images", labels)
        return []
    if len(paths) - len(taken) < 2:
        raise ValueError(f"--val-keypoints {labels}: labels {len(taken)} of the {len(paths)} training images; "
                         "they are never trained on, and fewer than 2 would be left: add images to the training data")
    dataset.keep_images([i for i in range(len(paths)) if i not in taken])
    log.info("took the %d labelled images of %s out of the training images (never trained on; named in split.json)",
             len(taken), labels)
    return [paths[i] for i in sorted(taken)]


def write_summary(out: Path, summary: dict[str, Any]) -> None:
    """``out/summary.json``, atomically: the one writer of a run's summary (a validated run's
    :meth:`Validation.make_summary`, else :func:`unvalidated_summary`)."""
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))


def unvalidated_summary(out: Path, steps: int) -> dict[str, Any]:
    """The summary of a run without validation: no score, the last model written."""
    return {"score": None, "written": "last", "model": str(out / "model.safetensors"), "steps": int(steps),
            "sentence": f"no validation (nothing held out: validation.fraction 0, a set too small to split or "
                        f"not an unordered set, and no --val / --val-keypoints); wrote the last model (step {steps})"}


def _split(dataset, conf: dict[str, Any], out: Path,
           annotated: Sequence[Path] = ()) -> tuple[list[Path], list[Path] | None]:
    v = conf["validation"]
    paths = [Path(p) for p in dataset.paths]
    split_file = out / "split.json"
    if split_file.is_file():
        try:
            held = {str(p) for p in json.loads(split_file.read_text())["validation"]}
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{split_file}: cannot read the run's validation split ({err!r:.100}); delete it to "
                             "split anew") from None
        known = ({str(p) for p in paths} | {str(p) for p in getattr(dataset, "skipped", ())}
                 | {str(p) for p in annotated})
        absent = sorted(held - known)
        if absent:
            raise ValueError(
                f"{split_file}: {len(absent)} of {len(held)} held-out images it names are not in the training data "
                f"{conf['data']['root']} (e.g. {absent[0]}): the split belongs to other data; delete the file to "
                "split anew, or give another --out for a new run")
        held_idx = [i for i, p in enumerate(paths) if str(p) in held]
        train_idx = [i for i, p in enumerate(paths) if str(p) not in held]
    else:
        train_idx, held_idx = split_holdout(len(paths), float(v["fraction"]), int(v["min_images"]),
                                            int(conf["trainer"]["seed"]))
    if not held_idx:
        log.warning("validation off: %d images are too few to hold out %d (validation.min_images) and train "
                    "on the rest", len(paths), int(v["min_images"]))
        return [], None
    masks = getattr(dataset, "mask_paths", None)
    held_paths = [paths[i] for i in held_idx]
    held_masks = [masks[i] for i in held_idx] if masks is not None else None
    dataset.keep_images(train_idx)
    out.mkdir(parents=True, exist_ok=True)
    if not split_file.is_file():
        write_split(split_file, [paths[i] for i in train_idx], held_paths, int(conf["trainer"]["seed"]),
                    str(conf["data"]["root"]), annotated)
    log.info("held out %d of %d images for validation (never trained on; %s)", len(held_paths), len(paths), split_file)
    return held_paths, held_masks
