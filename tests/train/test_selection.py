"""The selection rule: a paired gain with a cluster-robust interval; NaN never wins."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cyclecorr.train.selection import PointScores, decide, paired_gain


def scores(values, clusters=None) -> PointScores:
    values = np.asarray(values, dtype=np.float64)
    clusters = np.arange(values.size) if clusters is None else np.asarray(clusters)
    return PointScores(values, clusters)


def test_paired_gain_matches_the_formula():
    # differences 1, 0, 1, 0 in two clusters {0, 1} and {2, 3}: mean 0.5, cluster sums of d - mean
    # are 0 and 0: no spread between clusters, a zero-width interval
    cand, kept = scores([1, 1, 1, 1], [0, 0, 1, 1]), scores([0, 1, 0, 1], [0, 0, 1, 1])
    gain, low, high = paired_gain(cand, kept, 0.95)
    assert gain == pytest.approx(0.5) and low == pytest.approx(0.5) and high == pytest.approx(0.5)
    # one point per cluster: the usual standard error of a mean, sqrt(sum (d - mean)^2) / n
    d = np.array([1.0, 0.0, 1.0, 0.0, 1.0, 1.0])
    cand, kept = scores(d), scores(np.zeros(6))
    gain, low, high = paired_gain(cand, kept, 0.95)
    se = math.sqrt(np.sum((d - d.mean()) ** 2)) / d.size
    assert gain == pytest.approx(d.mean()) and high - gain == pytest.approx(1.959964 * se, rel=1e-5)
    assert gain - low == pytest.approx(high - gain)


def test_not_a_number_points_are_left_out_of_the_pair():
    cand, kept = scores([1, np.nan, 1, 0]), scores([0, 1, np.nan, 0])
    gain, _, _ = paired_gain(cand, kept, 0.0)
    assert gain == pytest.approx(0.5)  # points 0 and 3 only


def test_a_gain_within_its_noise_does_not_replace():
    rng = np.random.default_rng(0)
    kept = scores(rng.integers(0, 2, 300), np.repeat(np.arange(30), 10))
    small = kept.values.copy()
    small[:2] = 1.0  # two points of 300 better: the kind of gain that is noise
    decision = decide(PointScores(small, kept.clusters), kept, 0.95)
    assert decision.gain >= 0 and not decision.replace and "within the noise" in decision.reason
    big = kept.values.copy()
    big[:150] = 1.0
    decision = decide(PointScores(big, kept.clusters), kept, 0.95)
    assert decision.replace and decision.low > 0 and "clears" in decision.reason
    worse = kept.values.copy()
    worse[np.flatnonzero(worse == 1)[:150]] = 0.0
    decision = decide(PointScores(worse, kept.clusters), kept, 0.95)
    assert not decision.replace and decision.high < 0 and decision.reason.startswith("worse")
    # confidence 0: any gain replaces
    assert decide(PointScores(small, kept.clusters), kept, 0.0).replace == bool(small.sum() > kept.values.sum())


def test_nan_never_wins_and_a_nan_kept_model_is_replaced():
    finite, nan = scores([1, 0, 1]), scores([np.nan] * 3)
    assert not decide(nan, finite, 0.95).replace
    assert not decide(nan, finite, 0.0).replace
    assert decide(finite, nan, 0.95).replace
    assert decide(finite, None, 0.95).replace  # the first model is kept


def test_scores_on_other_points_are_an_error():
    with pytest.raises(ValueError, match="different points"):
        paired_gain(scores([1, 0]), scores([1, 0, 1]), 0.95)


def test_state_round_trip_is_plain():
    p = scores([1.0, np.nan, 0.0], [0, 0, 1])
    state = p.to_state()
    assert all(isinstance(v, float) for v in state["values"]) and all(isinstance(c, int) for c in state["clusters"])
    back = PointScores.from_state(state)
    assert np.array_equal(back.clusters, p.clusters) and np.allclose(back.values, p.values, equal_nan=True)
    d = decide(scores([1, 1, 1]), scores([0, 0, 0]), 0.95).to_dict()
    assert d["replace"] and d["gain"] == 1.0 and d["interval"] == [1.0, 1.0]
