"""The demo's configuration: ``default_conf``, the ``TINY`` preset, ``--set`` checking, ``DemoError``."""

from __future__ import annotations

from typing import Any

from cyclecorr.conf import merge_conf

default_conf: dict[str, Any] = {
    "out": "cyclecorr-demo",
    "cache": None,  # None: $XDG_CACHE_HOME/cyclecorr/demo or ~/.cache/cyclecorr/demo
    "seed": 0,
    "sim": {
        # the simulator's paper mode (cyclecorr.sim.generate_paper, docs/sim.md): one fixed top-down
        # camera over the 12 objects, all shuffled every frame; a test set of other scenes
        "train_frames": 200,  # unordered-RGB training frames
        "bench_scenes": 40,  # test scenes, one image each (every pair is a cross-scene pair)
        "size": [240, 320],  # rendered size (H, W) of both; the loader scales to train.size
        "keypoints": 10,  # per object in the test set
        # labelled validation scenes, rendered like the test set but never in it: the simulator's
        # stand-in for a few frames annotated with `cyclecorr annotate` (train --val-keypoints);
        # each run keeps its best model by their AUC. 0: label-free validation only.
        "val_scenes": 8,
    },
    "train": {
        "preset": "cpu",  # under the recipe's presets (fixed-camera for these frames), under the settings below
        "size": [120, 160],  # training resolution (H, W); the evaluation runs at its long side
        "steps_identical": 100,
        "steps_cycle": 100,
        "ccl_loss": "cycle+identical",  # the second run's loss, from the first run's written model
        # the third run: collage-supervised training from IV's written model, on crops of the frames cut
        # out by the recipe's masks (no labels; README's fixed-camera step). 0, or no masks: not run
        "steps_collage": 100,
        # whether the collage run also selects by the labelled validation scenes; false: it writes its
        # last model, as `train --kind collage` does without --val-keypoints (8 scenes did not see its
        # gain, docs/demo.md)
        "collage_validation": False,
        "batch_size": 4,
        "num_points": 500,
        "num_workers": 1,
        # The start that measured best without labels (benchmarks/README.md): the ImageNet features
        # reduced to 64-D by PCA, their BatchNorm statistics kept. Validation keeps the best model of
        # each run, the start included: a candidate replaces the kept model only when its paired gain
        # clears its noise (validation.confidence); without labels, with the recipe's masks, by cycle_fg.
        "head_init": "pca",
        "freeze_batchnorm": True,
        "validations": 4,  # validations per run after the start (validation.every = steps / validations)
        "recipe": True,  # choose the recipe from the frames, as `cyclecorr train --recipe auto` does
        "overrides": [],  # extra "key.sub=value" strings for both runs (cyclecorr train --set)
    },
    "eval": {
        "baseline": "imagenet-efficientnet_lite0",
        "max_pairs": 200,  # seeded sample of the test set's (cross-scene) pairs
        "resize": None,  # long side of the methods' input; None: max(train.size)
    },
    "heatmaps": {"queries": 2},  # query points shown (each: target with the object, target without)
    "progress": True,
}

# Tiny: the whole pipeline in well under a minute of CPU (tests, a quick smoke run).
TINY: dict[str, Any] = {
    "sim": {"train_frames": 10, "bench_scenes": 4, "size": [96, 128], "val_scenes": 3},
    "train": {"size": [64, 96], "steps_identical": 2, "steps_cycle": 2, "steps_collage": 2, "batch_size": 2,
              "num_points": 64, "num_workers": 0, "validations": 1},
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
