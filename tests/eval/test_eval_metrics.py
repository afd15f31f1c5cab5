"""Metric functions on hand-computed arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cyclecorr.eval import metrics as M


def test_pixel_errors():
    pred = np.array([[0.0, 0.0], [3.0, 4.0], [1.0, 1.0]])
    gt = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 2.0]])
    assert np.allclose(M.pixel_errors(pred, gt), [0.0, 5.0, 1.0])
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        M.pixel_errors(pred, gt[:2])


def test_pck_inclusive_thresholds():
    errors = np.array([0.0, 3.0, 3.5, 10.0, 60.0])
    # <= k: 3 px counts at PCK@3, 3.5 does not
    assert np.allclose(M.pck(errors, (3, 5, 10, 25, 50)), [2 / 5, 3 / 5, 4 / 5, 4 / 5, 4 / 5])


def test_auc_is_mean_of_pck_1_to_50():
    errors = np.array([0.0, 10.0, 100.0])
    # e=0 counts at all 50 thresholds, e=10 at k=10..50 (41), e=100 at none
    assert M.auc(errors) == pytest.approx((50 + 41 + 0) / (3 * 50))
    assert M.auc(errors) == pytest.approx(np.mean(M.pck(errors, range(1, 51))))
    assert np.allclose(M.keypoint_auc(errors), [1.0, 41 / 50, 0.0])
    # a keypoint between thresholds: 2.5 px is counted from k=3 on (48 of 50)
    assert M.auc(np.array([2.5])) == pytest.approx(48 / 50)


def test_summarize_means_stds_and_per_pair():
    # pair A: errors 0 and 4 in a 30x40 image (diagonal 50); pair B: one error 30, diagonal 100
    result = M.summarize([np.array([0.0, 4.0]), np.array([30.0])], [50.0, 100.0])
    kp, pp = result["keypoints"], result["per_pair"]
    assert result["num_keypoints"] == 3 and result["num_pairs"] == 2
    # PCK@3 indicators 1, 0, 0: mean 1/3, population std sqrt(p (1 - p))
    assert kp["pck@3"]["mean"] == pytest.approx(1 / 3)
    assert kp["pck@3"]["std"] == pytest.approx(math.sqrt(1 / 3 * 2 / 3))
    assert kp["pck@5"]["mean"] == pytest.approx(2 / 3)
    assert kp["pck@50"]["mean"] == pytest.approx(1.0) and kp["pck@50"]["std"] == 0.0
    # normalised errors 0, 0.08, 0.3
    norm = np.array([0.0, 0.08, 0.3])
    assert kp["norm_error"]["mean"] == pytest.approx(norm.mean())
    assert kp["norm_error"]["std"] == pytest.approx(norm.std())
    # AUC per keypoint: 1, 47/50 (k >= 4), 21/50 (k >= 30)
    scores = np.array([1.0, 47 / 50, 21 / 50])
    assert kp["auc"]["mean"] == pytest.approx(scores.mean())
    assert kp["auc"]["std"] == pytest.approx(scores.std())
    # per pair: means (0.5, 0) for PCK@3 -> mean .25, std .25
    assert pp["pck@3"]["mean"] == pytest.approx(0.25) and pp["pck@3"]["std"] == pytest.approx(0.25)
    assert pp["norm_error"]["mean"] == pytest.approx((0.04 + 0.3) / 2)
    assert result["pck_curve"][0] == pytest.approx(1 / 3)  # PCK@1
    assert result["pck_curve"][29] == pytest.approx(1.0)  # PCK@30
    assert len(result["pck_curve"]) == 50
    assert result["mean_pixel_error"] == pytest.approx(34 / 3)
    assert result["median_pixel_error"] == pytest.approx(4.0)


def test_summarize_empty_is_nan_not_error():
    result = M.summarize([], [])
    assert result["num_keypoints"] == 0
    assert math.isnan(result["keypoints"]["pck@3"]["mean"])
    with pytest.raises(ValueError):
        M.summarize([np.zeros(2)], [])


# -- paired_difference: hand-computed intervals, one case per verdict ---------------------------
Z95 = 1.959963984540054  # the normal's 97.5% quantile


@pytest.mark.parametrize("a, b, interval, verdict", [
    # d = a - b = 1, 2, 3: mean 2, se = sqrt(sum (d - 2)^2) / 3 = sqrt(2) / 3
    ([2.0, 3.0, 4.0], [1.0, 1.0, 1.0], (2.0 - Z95 * 2**0.5 / 3, 2.0 + Z95 * 2**0.5 / 3), "better than"),
    # the same pairs the other way round: the interval below zero
    ([1.0, 1.0, 1.0], [2.0, 3.0, 4.0], (-2.0 - Z95 * 2**0.5 / 3, -2.0 + Z95 * 2**0.5 / 3), "worse than"),
    # d = 1, -1, 2, -2: mean 0, se = sqrt(10) / 4: the interval holds zero
    ([1.0, 0.0, 2.0, 0.0], [0.0, 1.0, 0.0, 2.0], (-Z95 * 10**0.5 / 4, Z95 * 10**0.5 / 4), "not distinguishable from"),
    # d = 0.5, 0.1, 0.3, 0.3 (+ a NaN point, left out): mean 0.3, se = sqrt(0.08) / 4; 0.3 > 1.96 * 0.0707
    ([1.5, 1.1, np.nan, 1.3, 1.3], [1.0, 1.0, 5.0, 1.0, 1.0], (0.3 - Z95 * 0.08**0.5 / 4, 0.3 + Z95 * 0.08**0.5 / 4),
     "better than"),
])
def test_paired_difference_is_the_hand_computed_interval_of_a_minus_b(a, b, interval, verdict):
    from cyclecorr.demo.report import verdict as verdict_of

    mean, low, high = M.paired_difference(np.array(a), np.array(b))
    assert mean == pytest.approx((interval[0] + interval[1]) / 2, abs=1e-12)
    assert (low, high) == pytest.approx(interval, abs=1e-12)
    assert verdict_of((mean, low, high)) == verdict


def test_paired_difference_clusters_sum_the_deviations_of_each_cluster():
    a, b = np.array([1.0, 1.0, 3.0, 3.0]), np.zeros(4)  # d = 1, 1, 3, 3: mean 2
    # every point its own cluster: se = sqrt(4 * 1) / 4 = 0.5
    assert M.paired_difference(a, b) == pytest.approx((2.0, 2.0 - Z95 * 0.5, 2.0 + Z95 * 0.5), abs=1e-12)
    # two clusters of two: their deviations sum to -2 and 2, se = sqrt(8) / 4: wider, and no longer above zero at 99.9%
    se = 8**0.5 / 4
    assert M.paired_difference(a, b, np.array([7, 7, 9, 9])) == pytest.approx((2.0, 2.0 - Z95 * se, 2.0 + Z95 * se),
                                                                               abs=1e-12)
    z999 = 3.2905267314918945
    assert M.paired_difference(a, b, np.array([7, 7, 9, 9]), confidence=0.999)[1] == pytest.approx(2.0 - z999 * se)
    assert M.paired_difference(a, b, np.array([7, 7, 9, 9]), confidence=0.999)[1] < 0 < \
        M.paired_difference(a, b, confidence=0.999)[1]
    # 50%: z = 0.6744897501960817; confidence 0: a zero-width interval
    assert M.paired_difference(a, b, confidence=0.5)[1] == pytest.approx(2.0 - 0.6744897501960817 * 0.5, abs=1e-12)
    assert M.paired_difference(a, b, confidence=0.0) == (2.0, 2.0, 2.0)
