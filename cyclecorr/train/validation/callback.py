"""The ``Validation`` callback: scores at the start and every ``every`` steps, keeps the best model,
writes the summary."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.callbacks import Callback

from cyclecorr.models import save_model
from cyclecorr.train.selection import SELECTION_RULES, PointScores, decide
from cyclecorr.train.validation.figure import heatmap_figure
from cyclecorr.train.validation.label_free import Triplets, label_free_points
from cyclecorr.train.validation.labelled import labelled_points
from cyclecorr.train.validation.summary import summary_sentence, write_summary

log = logging.getLogger("cyclecorr.train")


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

        from cyclecorr.models.checkpoint import load_network_weights, read_checkpoint_info

        self.rescore = False
        path = self.out / "model.safetensors"
        if not path.is_file() or self.score in SELECTION_RULES:
            log.warning("no kept model to re-score (%s); the next validation is kept", path)
            self.best = None
            return
        model = copy.deepcopy(module.model)
        model.load_state_dict(load_network_weights(path))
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
