"""Keypoint-matching metrics: PCK@k, AUC over k = 1..50, normalised mean pixel error.

Definitions (``e_i`` the pixel error of keypoint ``i``, in original target-image pixels;
``diag_i`` the diagonal of its target image; ``[.]`` is 1 when true, else 0):

* ``PCK@k = mean_i [e_i <= k]``: fraction of keypoints found within ``k`` pixels.
* ``AUC@[1..50] = mean_{k=1..50} PCK@k``: the mean of PCK at the 50 integer thresholds
  1, 2, ..., 50 (equivalently ``mean_i a_i`` with ``a_i = mean_k [e_i <= k]``, the per-keypoint
  score). The paper's AUC numbers are on another scale (see ``docs/evaluation.md``): compare
  methods with each other under this definition, not with the paper.
* ``normalised error = mean_i e_i / diag_i``.

Each is reported as mean and standard deviation over keypoints (as the paper's tables):
for PCK the std of the 0/1 indicators ``[e_i <= k]``, for AUC the std of the per-keypoint scores
``a_i``, for the error the std of ``e_i / diag_i``. All standard deviations are population ones
(``ddof = 0``). The ``per_pair`` block gives the same quantities averaged within each pair first,
then mean and std over pairs (every pair weighs the same regardless of its keypoint count).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

PCK_THRESHOLDS = (3, 5, 10, 25, 50)
AUC_THRESHOLDS = tuple(range(1, 51))
# Paper's column order: PCK@3 | @5 | @10 | @25 | @50 | AUC@[1..50] | normalised mean pixel error.
COLUMNS = tuple(f"pck@{k}" for k in PCK_THRESHOLDS) + ("auc", "norm_error")


def pixel_errors(predicted: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Euclidean errors ``(N,)`` between ``(N, 2)`` predicted and ground-truth points."""
    predicted, target = np.asarray(predicted, dtype=np.float64), np.asarray(target, dtype=np.float64)
    if predicted.shape != target.shape or predicted.ndim != 2 or predicted.shape[1] != 2:
        raise ValueError(f"expected two (N, 2) arrays, got {predicted.shape} and {target.shape}")
    return np.linalg.norm(predicted - target, axis=1)


def pck_indicators(errors: np.ndarray, thresholds: Sequence[float] = PCK_THRESHOLDS) -> np.ndarray:
    """``(N, T)`` float 0/1: ``[e_i <= k]`` for each error and threshold."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1, 1)
    return (errors <= np.asarray(thresholds, dtype=np.float64).reshape(1, -1)).astype(np.float64)


def pck(errors: np.ndarray, thresholds: Sequence[float] = PCK_THRESHOLDS) -> np.ndarray:
    """``(T,)`` PCK at each threshold: fraction of errors ``<= k`` (NaN for no errors)."""
    ind = pck_indicators(errors, thresholds)
    return ind.mean(0) if len(ind) else np.full(len(thresholds), np.nan)


def keypoint_auc(errors: np.ndarray, thresholds: Sequence[float] = AUC_THRESHOLDS) -> np.ndarray:
    """``(N,)`` per-keypoint scores ``a_i = mean_k [e_i <= k]`` (their mean is the AUC)."""
    return pck_indicators(errors, thresholds).mean(1)


def auc(errors: np.ndarray, thresholds: Sequence[float] = AUC_THRESHOLDS) -> float:
    """Mean of PCK@k over ``thresholds`` (default the integers 1..50)."""
    scores = keypoint_auc(errors, thresholds)
    return float(scores.mean()) if len(scores) else float("nan")


def _mean_std(values: np.ndarray) -> dict[str, float]:
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return {"mean": float("nan"), "std": float("nan")}
    return {"mean": float(values.mean()), "std": float(values.std())}


def keypoint_table(errors: np.ndarray, diagonals: np.ndarray) -> dict[str, np.ndarray]:
    """Per-keypoint values whose means are the metrics: ``{column: (N,)}`` (see ``COLUMNS``)."""
    errors = np.asarray(errors, dtype=np.float64)
    diagonals = np.broadcast_to(np.asarray(diagonals, dtype=np.float64), errors.shape)
    ind = pck_indicators(errors, PCK_THRESHOLDS)
    table = {f"pck@{k}": ind[:, j] for j, k in enumerate(PCK_THRESHOLDS)}
    table["auc"] = keypoint_auc(errors)
    table["norm_error"] = errors / diagonals
    return table


def summarize(pair_errors: Sequence[np.ndarray], pair_diagonals: Sequence[float]) -> dict:
    """All metrics of an evaluation.

    Args:
        pair_errors: per pair, the ``(N_p,)`` pixel errors of its keypoints (original pixels).
        pair_diagonals: per pair, the diagonal ``sqrt(W^2 + H^2)`` of its target image.

    Returns:
        ``{"keypoints": {column: {"mean", "std"}}, "per_pair": {column: {"mean", "std"}},
        "pck_curve": [PCK@1..50], "mean_pixel_error", "median_pixel_error", "num_keypoints",
        "num_pairs"}``.
    """
    if len(pair_errors) != len(pair_diagonals):
        raise ValueError(f"{len(pair_errors)} error arrays but {len(pair_diagonals)} diagonals")
    pair_errors = [np.asarray(e, dtype=np.float64).reshape(-1) for e in pair_errors]
    nonempty = [(e, d) for e, d in zip(pair_errors, pair_diagonals) if e.size]
    if nonempty:
        errors = np.concatenate([e for e, _ in nonempty])
        diagonals = np.concatenate([np.full(e.size, float(d)) for e, d in nonempty])
    else:
        errors = diagonals = np.zeros(0)
    table = keypoint_table(errors, diagonals)
    per_pair_tables = [keypoint_table(e, d) for e, d in nonempty]
    per_pair = {c: np.array([t[c].mean() for t in per_pair_tables]) for c in COLUMNS}
    return {
        "keypoints": {c: _mean_std(table[c]) for c in COLUMNS},
        "per_pair": {c: _mean_std(per_pair[c]) for c in COLUMNS},
        "pck_curve": [float(v) for v in pck(errors, AUC_THRESHOLDS)],
        "mean_pixel_error": float(errors.mean()) if errors.size else float("nan"),
        "median_pixel_error": float(np.median(errors)) if errors.size else float("nan"),
        "num_keypoints": int(errors.size),
        "num_pairs": len(nonempty),
    }


def paired_difference(a: np.ndarray, b: np.ndarray, clusters: np.ndarray | None = None,
                      confidence: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean of the paired difference ``a - b`` (the same points scored
    twice, e.g. per-keypoint AUC scores of two models) and its two-sided ``confidence`` interval.

    Values of one cluster (``clusters (N,)``: the keypoints of one pair, the points of one image) are
    not independent, so the standard error is cluster-robust: for the differences ``d_ij`` of
    cluster ``i``, ``se = sqrt(sum_i (sum_j (d_ij - mean d))^2) / N`` (None: every value its own
    cluster, ``se = std(d) / sqrt(N)``), and the interval is ``mean ± z se`` with the normal ``z``.
    Points where either value is NaN are left out; none left gives NaNs. ``confidence`` 0 gives a
    zero-width interval. The training's model selection (``cyclecorr.train.selection``) and the demo
    both use it.
    """
    from statistics import NormalDist

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or (clusters is not None and np.shape(clusters) != a.shape):
        raise ValueError(f"paired_difference: {a.shape} against {b.shape} values (clusters "
                         f"{None if clusters is None else np.shape(clusters)}): not the same points")
    ok = np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        return float("nan"), float("nan"), float("nan")
    d = a[ok] - b[ok]
    mean = float(d.mean())
    if confidence <= 0:
        return mean, mean, mean
    if clusters is None:
        deviations = d - mean
    else:
        _, inverse = np.unique(np.asarray(clusters)[ok], return_inverse=True)
        deviations = np.bincount(inverse, weights=d - mean)
    se = float(np.sqrt(np.sum(deviations ** 2)) / d.size)
    half = NormalDist().inv_cdf(0.5 + confidence / 2) * se
    return mean, mean - half, mean + half
