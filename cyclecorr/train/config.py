"""Training configuration: defaults (the paper's numbers), presets and command-line overrides.

A configuration is a nested dict. ``DEFAULT_CONF`` holds the paper's settings; the YAML presets in
``cyclecorr/configs/`` (``paper.yaml``: GPU, ResNet-50; ``cpu.yaml``: EfficientNet-Lite0, small
images, a CPU learning rate; ``fixed-camera.yaml``: the static-background remedies, layered over
one of the others) override parts of it, and ``--set key.sub=value`` overrides single
values. Unknown keys are errors.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import yaml

from cyclecorr.geometry.augment import PairAugmentation
from cyclecorr.utils import merge_conf

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"

DEFAULT_CONF: dict[str, Any] = {
    "model": {
        "backbone": "resnet50",
        "dim": 64,
        "pretrained": True,
        "weights": None,
        # random | pca: the 1x1 head set to the top-D principal components of the backbone's
        # features on the first training batches (cyclecorr/models/head_init.py); fresh starts only.
        "head_init": "random",
        "head_init_batches": 8,
        # BatchNorm layers in eval mode (statistics fixed): small batches of correlated views
        # otherwise pull the ImageNet statistics (benchmarks/README.md).
        "freeze_batchnorm": False,
        # Fraction of the backbone's parameter tensors (input side first) that do not train;
        # their BatchNorm layers are kept in eval mode too. 0: fine-tune everything (the paper).
        "frozen_fraction": 0.0,
    },
    "loss": {
        "name": "cycle",  # cycle | identical | cycle+identical | distributional
        "temperature": 0.03,
        "quantile": 0.35,
        "quantile_drop": True,
        "variance_scaling": True,
        "variance_unit": "cells",  # cells | pixels | normalized (METHOD_NOTES item 1)
        "weight_identical": 0.1,  # lambda of cycle+identical
        "reduction": "mean",
    },
    "data": {
        "root": None,  # folder of images or a text file listing them
        "kind": "unordered",  # unordered | correspondences | rgbd | collage
        "size": [480, 640],  # training resolution (H, W): keep aspect, scale to cover, crop
        "pairs": None,  # optional pair list file (unordered kind)
        "masks": None,  # optional folder of foreground masks (same file stems)
        "verify": True,  # decode every image at start: unreadable files are skipped and counted
        "num_workers": 2,
        "rgbd": {"gaps": [1, 10], "points": 500},
        # conf: CollageDataset.default_conf overrides as one mapping (None: its defaults)
        "collage": {"points": 500, "backgrounds": None, "conf": None},
    },
    # PairAugmentation.default_conf (cyclecorr/geometry/augment.py), e.g. augment.affine.degrees=180
    # for top-down recordings, where objects turn freely in the image plane.
    "augment": json.loads(json.dumps(PairAugmentation.default_conf)),  # tuples -> lists (YAML-safe)
    # foreground_fraction applies only when masks exist (data.masks): 0.8 as measured in
    # METHOD_NOTES item 8 and benchmarks/README.md (static regime).
    "sampling": {"num_points": 500, "foreground_fraction": 0.8},
    # Static backgrounds (docs/foreground.md): with masks (data.masks), replace the background of
    # A^ and of B, each independently with this probability, by random textures or by shifted
    # copies of other images of the batch.
    # foreground_cycle: with masks, a foreground point of A matches only B's foreground cells
    # (grown by foreground_cycle_dilation cells) in the cycle's first step (cyclecorr/losses/cycle.py).
    "background": {
        "randomize": 0.0,
        "replacement": "textures",  # textures | shifted
        "foreground_cycle": False,
        "foreground_cycle_dilation": 1,
    },
    # Validation at step 0 and at every checkpoint (trainer.checkpoint_every); model.safetensors is
    # the best-scoring model, the start included (cyclecorr/train/validation.py, docs/validation.md).
    "validation": {
        "fraction": 0.1,  # share of an unordered set held out (never trained on); 0: no validation split
        "min_images": 4,  # hold out at least this many (and at least 2 must stay for training)
        "max_images": 32,  # held-out images scored per validation (cost)
        "root": None,  # a separate folder of validation images instead of a split
        "keypoints": None,  # COCO keypoints file: labelled validation (PCK@10, AUC) instead
        "max_pairs": 100,  # labelled pairs scored per validation
        "resize": None,  # long side for labelled validation images (None: the training size's)
        "score": "auto",  # auto | cycle | mutual | identical | fg_to_fg | cycle_fg | ... | pck@10 | auc
        "radius": 8.0,  # pixels (training size) within which a label-free cycle counts as closed
        "points": 300,  # points per held-out image
        "patience": 0,  # early stop after this many validations without improvement (0: never)
        "save_models": False,  # also keep every validated model in validation/step=N.safetensors
    },
    "optim": {"lr": 3.0e-5, "weight_decay": 0.01},
    "trainer": {
        "batch_size": 4,
        "batches_per_epoch": 2000,
        "epochs": 10,
        "max_steps": -1,
        "precision": "auto",  # auto: 16-mixed on GPU, 32-true on CPU
        "accelerator": "auto",
        "devices": "auto",
        "num_nodes": 1,
        "strategy": "auto",  # ddp for multi-GPU / multi-node (torchrun or SLURM)
        "checkpoint_every": 500,  # steps
        "log_every": 10,  # steps
        "seed": 0,
        "progress_bar": True,
    },
    # Start from an earlier model (weights only, fresh optimizer; METHOD_NOTES item 4): a cyclecorr
    # .safetensors checkpoint or a training .ckpt.
    "init": None,
    "out": "runs/cyclecorr",
}

PRESETS = ("paper", "cpu", "fixed-camera")


def load_preset(name_or_path: str) -> dict[str, Any]:
    """A preset by name (``paper``, ``cpu``) or a YAML file path."""
    path = CONFIG_DIR / f"{name_or_path}.yaml" if name_or_path in PRESETS else Path(name_or_path)
    if not path.is_file():
        raise FileNotFoundError(f"config {name_or_path!r} not found (presets: {PRESETS}, or a YAML file)")
    with open(path) as f:
        conf = yaml.safe_load(f) or {}
    if not isinstance(conf, dict):
        raise ValueError(f"{path}: a config file must hold a mapping, got {type(conf).__name__}")
    return conf


def nested(key: str, value: Any) -> dict[str, Any]:
    """``nested("a.b", 3)`` -> ``{"a": {"b": 3}}``."""
    *parents, last = key.strip().split(".")
    out: dict[str, Any] = {last: value}
    for part in reversed(parents):
        out = {part: out}
    return out


def parse_override(item: str) -> dict[str, Any]:
    """``"a.b=3"`` -> ``{"a": {"b": 3}}``; values are parsed as YAML (numbers, lists, null, ...)."""
    if "=" not in item:
        raise ValueError(f"override {item!r} must look like key.sub=value")
    key, value = item.split("=", 1)
    return nested(key, yaml.safe_load(value))


def build_config(
    preset: str | list[str] | tuple[str, ...] | None = None, overrides: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """Defaults, then the preset(s) in order, then each override (later wins)."""
    presets = [preset] if isinstance(preset, str) else list(preset or [])
    conf = merge_conf(DEFAULT_CONF, None)
    for name in presets:
        conf = merge_conf(conf, load_preset(name))
    for override in overrides or []:
        conf = merge_conf(conf, override)
    return conf
