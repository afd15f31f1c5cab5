"""The demo's configuration: ``default_conf``, the ``TINY`` preset, ``--set`` checking, ``DemoError``."""

from __future__ import annotations

from typing import Any

from cyclecorr.utils import merge_conf

default_conf: dict[str, Any] = {
    "out": "cyclecorr-demo",
    "cache": None,  # None: $XDG_CACHE_HOME/cyclecorr/demo or ~/.cache/cyclecorr/demo
    "seed": 0,
    "sim": {
        "train_frames": 200,  # unordered-RGB training frames
        "train_size": [240, 320],  # rendered size (H, W); the loader scales to train.size
        "jitter": 0.02,  # per-frame camera jitter (m): breaks the static-background shortcut (docs/method.md, Pitfalls)
        "bench_scenes": 20,
        "bench_views": 3,
        "bench_size": [240, 320],
        "keypoints": 10,  # per object
    },
    "train": {
        "preset": "cpu",
        "size": [120, 160],  # training resolution (H, W); the evaluation runs at its long side
        "steps_identical": 80,
        "steps_cycle": 80,
        "batch_size": 4,
        "num_points": 500,
        "num_workers": 1,
        # The start that measured best without labels (benchmarks/README.md): the ImageNet features
        # reduced to 64-D by PCA, their BatchNorm statistics kept. Validation keeps the best model of
        # each run, the start included, so a run that makes matching worse hands on its start.
        "head_init": "pca",
        "freeze_batchnorm": True,
        "validations": 4,  # validations per run after the start (at evenly spaced steps)
        "overrides": [],  # extra "key.sub=value" strings for both runs (cyclecorr train --set)
    },
    "eval": {
        "baseline": "imagenet-efficientnet_lite0",
        "max_pairs": 60,  # seeded sample of the cross-scene pairs
        "resize": None,  # long side of the methods' input; None: max(train.size)
        "cross_scene": True,  # only pairs of images from different scenes
    },
    "heatmaps": {"queries": 2},  # query points shown (each: target with the object, target without)
    "progress": True,
}

# Tiny: the whole pipeline in well under a minute of CPU (tests, a quick smoke run).
TINY: dict[str, Any] = {
    "sim": {"train_frames": 10, "train_size": [96, 128], "bench_scenes": 4, "bench_views": 1, "bench_size": [96, 128]},
    "train": {"size": [64, 96], "steps_identical": 2, "steps_cycle": 2, "batch_size": 2, "num_points": 64,
              "num_workers": 0},
    "eval": {"max_pairs": 4},
    "heatmaps": {"queries": 1},
}


class DemoError(ValueError):
    """A demo that cannot run as asked (unwritable folder, missing simulator); the message says why."""


def tiny_conf(conf: dict[str, Any] | None = None) -> dict[str, Any]:
    """``default_conf`` with the ``TINY`` preset, then ``conf``."""
    return merge_conf(merge_conf(default_conf, TINY), conf)


def build_conf(overrides: list[dict[str, Any]] | None = None, tiny: bool = False) -> dict[str, Any]:
    """``default_conf`` (with ``TINY`` when ``tiny``), then each override mapping in order (later wins).

    Every value is checked against the type of its default (``merge_conf(check_types=True)``):
    unknown keys are a ``KeyError``, wrongly typed values a ``ValueError``, both naming the key.
    ``cyclecorr demo`` passes its flags and each ``--set key.sub=value`` through here.
    """
    conf = tiny_conf() if tiny else merge_conf(default_conf, None)
    for override in overrides or []:
        conf = merge_conf(conf, override, check_types=True)
    return conf
