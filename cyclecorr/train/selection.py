"""Which validated model to keep: a paired gain that must clear its own noise.

A validation score is a mean over held-out points (label-free scores: sampled points of held-out
images; labelled scores: annotated keypoints of labelled pairs). Two models scored on the same
points differ by a paired mean, and its noise is known from the points themselves, so a candidate
replaces the kept model only when its gain is larger than that noise: the lower end of the
two-sided ``confidence`` interval of the gain is above zero. Points of one image (or pair) are not
independent, so the standard error is cluster-robust over the images (pairs): for per-point
differences ``d_ij`` of cluster ``i``, ``se = sqrt(sum_i (sum_j (d_ij - mean d))^2) / n``.

A score that is NaN (no point to score) never wins, and a kept model whose score is NaN is
replaced by any candidate with a finite score.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cyclecorr.eval.metrics import paired_difference

# The names validation.score takes (cyclecorr/train/validation/ computes the scores).
LABEL_FREE_SCORES = ("cycle", "mutual", "identical", "fg_to_fg", "cycle_fg", "mutual_fg", "identical_fg")
LABELLED_SCORES = ("pck@10", "auc")
# What ``validation.score: auto`` selects by, as measured (benchmarks/README.md, "Validation
# scores" and "Label-free selection on fixed-camera runs"): labels when given; with foreground
# masks (a fixed camera) cycle_fg, whose selection kept a model above the start on the test in every
# fixed-camera run replayed (fg_to_fg saturates at the start); otherwise no label-free score
# predicted accuracy (the self-consistency scores rose while cross-scene accuracy fell), so the
# start is kept: "start".
SELECTION_RULES = ("start",)
SCORE_CHOICES = ("auto", *SELECTION_RULES, *LABEL_FREE_SCORES, *LABELLED_SCORES)


@dataclass
class PointScores:
    """Per-point values of one score of one model: ``values (P,)`` in [0, 1] (NaN: not scored)
    and ``clusters (P,)`` the image (or labelled pair) each point belongs to."""

    values: np.ndarray
    clusters: np.ndarray

    @property
    def mean(self) -> float:
        ok = np.isfinite(self.values)
        return float(self.values[ok].mean()) if ok.any() else float("nan")

    def to_state(self) -> dict[str, list]:
        """Plain lists (a training checkpoint loads them with ``weights_only=True``)."""
        return {"values": [float(v) for v in self.values], "clusters": [int(c) for c in self.clusters]}

    @classmethod
    def from_state(cls, state: dict[str, list]) -> PointScores:
        return cls(np.asarray(state["values"], dtype=np.float64), np.asarray(state["clusters"], dtype=np.int64))


@dataclass
class Decision:
    """A candidate against the kept model: ``replace`` and why, with the gain and its interval."""

    replace: bool
    gain: float
    low: float
    high: float
    reason: str

    def to_dict(self) -> dict:
        def num(v: float):
            return None if not math.isfinite(v) else round(v, 6)

        return {"replace": self.replace, "gain": num(self.gain), "interval": [num(self.low), num(self.high)],
                "reason": self.reason}


def paired_gain(candidate: PointScores, kept: PointScores, confidence: float) -> tuple[float, float, float]:
    """``(gain, low, high)``: the mean of ``candidate - kept`` over the points both scored, and its
    two-sided ``confidence`` interval (cluster-robust normal; ``confidence`` 0 gives a zero-width
    interval)."""
    if candidate.values.shape != kept.values.shape or not np.array_equal(candidate.clusters, kept.clusters):
        raise ValueError("paired_gain: the two models were scored on different points")
    return paired_difference(candidate.values, kept.values, candidate.clusters, confidence)


def decide(candidate: PointScores | None, kept: PointScores | None, confidence: float) -> Decision:
    """Whether ``candidate`` replaces ``kept`` (None: no kept model yet, or a selection rule)."""
    nan = float("nan")
    if kept is None:
        return Decision(True, nan, nan, nan, "first model")
    if candidate is None or not math.isfinite(candidate.mean):
        return Decision(False, nan, nan, nan, "the candidate's score is not a number")
    if not math.isfinite(kept.mean):
        return Decision(True, nan, nan, nan, "the kept model's score is not a number")
    gain, low, high = paired_gain(candidate, kept, confidence)
    if not math.isfinite(gain):
        return Decision(False, gain, low, high, "no point scored by both")
    if confidence <= 0:
        return Decision(gain > 1e-12, gain, low, high, "higher" if gain > 1e-12 else "not higher")
    level = f"{confidence:.0%}"
    if low > 0:
        return Decision(True, gain, low, high, f"gain {gain:+.4f} clears its {level} interval [{low:+.4f}, {high:+.4f}]")
    if high < 0:
        return Decision(False, gain, low, high,
                        f"worse: gain {gain:+.4f}, {level} interval [{low:+.4f}, {high:+.4f}] below zero")
    return Decision(False, gain, low, high,
                    f"gain {gain:+.4f} within the noise ({level} interval [{low:+.4f}, {high:+.4f}])")
