"""Slow: the ImageNet EfficientNet-Lite0 baseline on the real HPatches and Oxford graf sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cyclecorr.eval.datasets import load_dataset
from cyclecorr.eval.matching import evaluate
from cyclecorr.eval.methods import create_method
from tests.conftest import shared_data


@pytest.mark.slow
@pytest.mark.parametrize("fmt,folder", [("hpatches", "hpatches"), ("oxford", "oxford_graf")])
def test_imagenet_baseline_on_homography_sets(fmt, folder):
    root = shared_data(folder)
    dataset = load_dataset(fmt, root)
    method = create_method("imagenet-efficientnet_lite0")
    result = evaluate(method, dataset, resize=480, progress=False)
    m = result.metrics
    print(f"\n{fmt}: {m['num_pairs']} pairs, {m['num_keypoints']} keypoints, timing {result.timing}")
    for column, stats in m["keypoints"].items():
        print(f"  {column}: {stats['mean']:.3f} ± {stats['std']:.3f}")
    assert m["num_pairs"] == len(dataset.pairs) >= 5
    assert result.timing["describe_calls"] == len(dataset.images)
    for stats in m["keypoints"].values():
        assert math.isfinite(stats["mean"]) and math.isfinite(stats["std"])
    # PCK rises with the threshold, AUC sits within the curve's range
    curve = np.array(m["pck_curve"])
    assert (np.diff(curve) >= 0).all() and curve[0] <= m["keypoints"]["auc"]["mean"] <= curve[-1]
    # easy pairs (1 -> 2): far above chance (about pi * 10^2 / (W * H) < 0.01 for PCK@10)
    easy = [p for p in result.pairs if p["name"].endswith("1->2")]
    assert easy and min(p["pck@10"] for p in easy) > 0.2
    assert 0.0 < m["keypoints"]["norm_error"]["mean"] < 0.3
