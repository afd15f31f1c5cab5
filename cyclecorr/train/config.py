"""Training configuration: defaults (the paper's numbers), presets and command-line overrides.

A configuration is a nested dict. ``DEFAULT_CONF`` holds the paper's settings; the YAML presets in
``cyclecorr/configs/`` (``paper.yaml``: GPU, ResNet-50; ``cpu.yaml``: EfficientNet-Lite0, small
images, a CPU learning rate; ``fixed-camera.yaml``: the static-background remedies, layered over
one of the others) override parts of it, and ``--set key.sub=value`` overrides single
values. Unknown keys are errors, and every value is checked when the configuration is built: its
type against the default's (``CONF_TYPES`` lists the keys that take several types) and its range
(``RANGE_RULES``), so a bad value fails before any work with a message naming the key.
"""

from __future__ import annotations

import copy
import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cyclecorr.checks import in_range, range_text
from cyclecorr.conf import (  # noqa: F401 - nested and parse_override are re-exported
    ConfigKeyError,
    ConfigValueError,
    load_yaml,
    merge_conf,
    nested,
    parse_override,
)
from cyclecorr.foreground.randomize import BACKGROUND_REPLACEMENTS
from cyclecorr.geometry.augment import PairAugmentation
from cyclecorr.losses import LOSSES, needs_correspondences, teacher_losses
from cyclecorr.losses.combined import REDUCTIONS
from cyclecorr.models.descriptor import DescriptorNet
from cyclecorr.models.head_init import HEAD_INITS
from cyclecorr.names import Registry
from cyclecorr.ops.correspondence import DEFAULT_TEMPERATURE, VARIANCE_UNITS
from cyclecorr.train.datasets import DATA_KINDS, is_image_folder
from cyclecorr.train.selection import SCORE_CHOICES

log = logging.getLogger(__name__)

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"

DEFAULT_CONF: dict[str, Any] = {
    "model": {
        # The training default is the paper's ResNet-50 (the ``paper`` preset's network); the library
        # default for building a network, DescriptorNet.default_conf["backbone"], is EfficientNet-Lite0
        # (its ImageNet weights ship in a PyPI package: offline, CPU-sized), and the ``cpu`` preset
        # selects it for training. Every other architecture default comes from DescriptorNet.
        "backbone": "resnet50",
        "dim": DescriptorNet.default_conf["dim"],
        # DescriptorNet's head: hidden_dim 0 is a single 1x1 convolution (the paper's; needed by
        # head_init=pca), > 0 adds a hidden 1x1 layer with batch norm and ReLU.
        "head": copy.deepcopy(DescriptorNet.default_conf["head"]),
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
        "name": "cycle",  # a registered loss: cycle | identical | cycle+identical | distributional | ...
        "temperature": DEFAULT_TEMPERATURE,  # stored in the model file: tracking and viewing use it
        "quantile": 0.35,
        "quantile_drop": True,
        "variance_scaling": True,
        "variance_unit": "cells",  # cells | pixels | normalized (docs/method.md, Pitfalls)
        "weight_identical": 0.1,  # lambda of cycle+identical
        # mean: per point (cycle: per kept point); sum: the paper's sums. cycle+identical divides
        # the paper's L_cycle + lambda L_identical by the valid points (cyclecorr/losses/combined.py).
        "reduction": "mean",
    },
    "data": {
        "root": None,  # folder of images or a text file listing them
        "kind": "unordered",  # a registered data kind: unordered | correspondences | rgbd | collage | ...
        "size": [480, 640],  # training resolution (H, W): keep aspect, scale to cover, crop
        "pairs": None,  # optional pair list file (unordered kind)
        "masks": None,  # optional folder of foreground masks (same file stems)
        "pattern": None,  # only files whose name matches this shell pattern, e.g. "*.color.jpg"
        "verify": True,  # decode every image at start: unreadable files are skipped and counted
        "num_workers": 2,
        # gap_range: [min, max] frame gaps, inclusive (RGBDCorrespondenceDataset's gap_range);
        # num_points: correspondences per frame pair (the datasets' num_points)
        "rgbd": {"gap_range": [1, 10], "num_points": 500},
        # conf: CollageDataset.default_conf overrides as one mapping (None: its defaults)
        "collage": {"num_points": 500, "backgrounds": None, "conf": None},
    },
    # PairAugmentation.default_conf (cyclecorr/geometry/augment.py), e.g. augment.affine.degrees=180
    # for top-down recordings, where objects turn freely in the image plane.
    "augment": json.loads(json.dumps(PairAugmentation.default_conf)),  # tuples -> lists (YAML-safe)
    # foreground_fraction applies only when masks exist (data.masks): 0.8 as measured in
    # docs/method.md, Pitfalls, and benchmarks/README.md (static regime).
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
    # Validation at step 0 and every validation.every steps; model.safetensors is the best model,
    # the start included, replaced only by a gain beyond its noise (cyclecorr/train/selection.py,
    # docs/validation.md).
    "validation": {
        "every": 0,  # steps between validations (0: at every checkpoint, trainer.checkpoint_every)
        # two-sided confidence of the paired gain a candidate needs over the kept model (0: any gain)
        "confidence": 0.95,
        "fraction": 0.1,  # share of an unordered set held out (never trained on); 0: no validation split
        "min_images": 4,  # hold out at least this many (and at least 2 must stay for training)
        "max_images": 32,  # held-out images scored per validation (cost)
        "root": None,  # a separate folder of validation images instead of a split
        "keypoints": None,  # COCO keypoints file: labelled validation (PCK@10, AUC) instead
        "max_pairs": 100,  # labelled pairs scored per validation
        "resize": None,  # long side for labelled validation images (None: the training size's)
        # auto: auc with keypoints, cycle_fg with masks, else "start" (keep the start: no label-free
        # score predicted accuracy there); or a score by name: cycle | mutual | identical | fg_to_fg |
        # cycle_fg | mutual_fg | identical_fg | pck@10 | auc
        "score": "auto",
        "radius": 8.0,  # pixels (training size) within which a label-free cycle counts as closed
        "points": 300,  # points per held-out image
        "patience": 0,  # early stop after this many validations without improvement (0: never)
        "save_models": False,  # also keep every validated model in validation/step=N.safetensors
    },
    "optim": {"lr": 3.0e-5, "weight_decay": 0.01},
    # Beyond the paper (docs/training.md, "Beyond the paper"): three options aimed at the decline of
    # unordered training below its untrained start. All off by default, so default training is the
    # paper's step, unchanged, until a benchmark decides.
    # anchor.weight (mu): adds mu * mean over the cells of (1 - cosine) between the network's
    # descriptors and those of a frozen copy of the start network (after the PCA head or --init
    # weights), on [A, A^, B]: the descriptors may only drift from the start where the loss pays for it.
    "anchor": {"weight": 0.0},
    # pairing.mode: random (the paper: B uniform over the other images) or retrieval: B uniform
    # over the pairing.k training images most similar to A by the start network's global descriptor
    # (mean-pooled descriptor map), so that B more often shows what A shows and the cycle has a
    # real correspondence to find. The lists are written to OUT/neighbours.json and read back on resume.
    "pairing": {"mode": "random", "k": 10},
    # teacher.ema: 0 off; else the decay of a mean teacher (an exponential moving average of the
    # network, updated after every optimizer step) whose descriptors of B the cycle matches
    # through: a slowly moving target for the cycle's middle step instead of the network itself.
    "teacher": {"ema": 0.0},
    # joint_collage.weight (w): 0 off; else each step of an unordered run with masks (data.masks)
    # adds w * the distributional loss on a batch of collages of the training frames' objects, cut
    # out by those masks (the collage kind's pairs with known correspondences, data.collage's
    # settings; docs/collage.md): the two label-free signals in one training instead of one after
    # the other.
    "joint_collage": {"weight": 0.0},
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
        # Weights and activations in channels-last memory order: 1.35x faster training steps on a
        # CPU at 240x320 with EfficientNet-Lite0, same losses up to rounding (benchmarks/README.md,
        # "Throughput"); the cpu preset turns it on.
        "channels_last": False,
    },
    # Start from an earlier model (weights only, fresh optimizer; docs/method.md, Pitfalls): a cyclecorr
    # .safetensors checkpoint or a training .ckpt.
    "init": None,
    "out": "runs/cyclecorr",
}

PRESETS = ("paper", "cpu", "fixed-camera")

_NONE = type(None)
# Keys that legitimately take several types; every other key takes the type of its default (any
# type where the default is None).
CONF_TYPES: dict[str, tuple[type, ...]] = {
    "model.weights": (_NONE, str),
    "data.root": (_NONE, str),
    "data.pairs": (_NONE, str),
    "data.masks": (_NONE, str),
    "data.pattern": (_NONE, str),
    "data.collage.backgrounds": (_NONE, str),
    "data.collage.conf": (_NONE, dict),
    "trainer.precision": (str, int),  # auto, 32-true, 16-mixed, bf16-mixed, 16, 32
    "trainer.devices": (str, int, list),  # auto, a count, or a list of device ids
    "init": (_NONE, str),
    "validation.root": (_NONE, str),
    "validation.keypoints": (_NONE, str),
    "validation.resize": (_NONE, int),
}


def _interval(low: float | None = None, high: float | None = None, low_open: bool = False,
              high_open: bool = False) -> tuple[Callable[[Any], bool], str]:
    """A range rule: (test, description) for finite numbers in the interval (NaN and infinities
    fail every rule: ``cyclecorr.checks.in_range``)."""
    return (lambda v: in_range(v, low, high, low_open, high_open)), range_text(low, high, low_open, high_open)


def _one_of(*choices: str) -> tuple[Callable[[Any], bool], str]:
    return (lambda v: v in choices), "one of " + ", ".join(choices)


def _registered(registry: Registry) -> tuple[Callable[[Any], bool], Callable[[], str]]:
    """A rule for a name from ``registry``, read when checked: names registered later count."""
    return (lambda v: v in registry), (lambda: "one of " + ", ".join(registry.list()))


# The smallest training side: 4 descriptor cells of the stride-8 networks (the cycle needs cells to choose among).
MIN_TRAINING_SIDE = 32
_POSITIVE = _interval(1)
_FRACTION = _interval(0, 1)
# Dotted key -> (test, description), checked by build_config on numbers (and the listed strings);
# the description of a registered name is a function, so that it lists the names registered by then.
RANGE_RULES: dict[str, tuple[Callable[[Any], bool], str | Callable[[], str]]] = {
    "model.dim": _POSITIVE,
    "model.head.hidden_dim": _interval(0),
    "model.head_init": _one_of(*HEAD_INITS),
    "model.head_init_batches": _POSITIVE,
    "model.frozen_fraction": _FRACTION,
    "loss.name": _registered(LOSSES),
    "loss.temperature": _interval(0, low_open=True),
    "loss.quantile": _interval(0, 1, low_open=True),
    "loss.variance_unit": _one_of(*VARIANCE_UNITS),
    "loss.weight_identical": _interval(0),
    # per_term_mean: only cycle+identical, the former reduction (cyclecorr/losses/combined.py)
    "loss.reduction": _one_of(*REDUCTIONS),
    "data.kind": _registered(DATA_KINDS),
    "data.size": ((lambda v: len(v) == 2 and all(in_range(x, MIN_TRAINING_SIDE) for x in v)),
                  f"two positive integers [H, W] of at least {MIN_TRAINING_SIDE} pixels: the losses match points "
                  f"between descriptor cells of 8 pixels, and a smaller image has fewer than "
                  f"{MIN_TRAINING_SIDE // 8}x{MIN_TRAINING_SIDE // 8} of them"),
    "data.num_workers": _interval(0),
    "data.rgbd.num_points": _POSITIVE,
    "data.rgbd.gap_range": ((lambda v: len(v) == 2 and 1 <= v[0] <= v[1]),
                            "two frame gaps [min, max] with 1 <= min <= max (inclusive)"),
    "data.collage.num_points": _POSITIVE,
    "sampling.num_points": _POSITIVE,
    "sampling.foreground_fraction": _FRACTION,
    "background.randomize": _FRACTION,
    "background.replacement": _one_of(*BACKGROUND_REPLACEMENTS),
    "background.foreground_cycle_dilation": _interval(0),
    "anchor.weight": _interval(0),
    "pairing.mode": _one_of("random", "retrieval"),
    "pairing.k": _POSITIVE,
    "teacher.ema": _FRACTION,
    "joint_collage.weight": _interval(0),
    "optim.lr": _interval(0, low_open=True),
    "optim.weight_decay": _interval(0),
    "trainer.batch_size": _POSITIVE,
    "trainer.batches_per_epoch": _POSITIVE,
    "trainer.epochs": _POSITIVE,
    "trainer.max_steps": ((lambda v: v >= -1), "-1 (no limit) or >= 0 (0: the start, untrained)"),
    "trainer.num_nodes": _POSITIVE,
    "trainer.checkpoint_every": _POSITIVE,
    "trainer.log_every": _POSITIVE,
    "trainer.seed": _interval(0, 2**32 - 1),  # numpy's seeds
    "validation.fraction": _interval(0, 1, high_open=True),
    "validation.every": _interval(0),
    "validation.confidence": _interval(0, 1, high_open=True),
    "validation.min_images": _interval(2),
    "validation.max_images": _interval(2),
    "validation.max_pairs": _POSITIVE,
    "validation.radius": _interval(0, low_open=True),
    "validation.points": _POSITIVE,
    "validation.patience": _interval(0),
    "validation.score": _one_of(*SCORE_CHOICES),
}


# Dotted keys that were renamed -> (new key, what changed): a configuration that sets an old key
# (an earlier run's config.yaml, say) is read under the new name with a warning naming both
# (build_config, on every preset and override); one that sets both to different values is an error.
RENAMED_KEYS: dict[str, tuple[str, str]] = {
    "data.rgbd.gaps": ("data.rgbd.gap_range", "the same [min, max] frame gaps, inclusive"),
    "data.rgbd.points": ("data.rgbd.num_points", "the same correspondences per frame pair"),
    "data.collage.points": ("data.collage.num_points", "the same correspondences per pair"),
}


def upgrade_renamed_keys(conf: Any) -> Any:
    """``conf`` (a preset or an override) with each key of ``RENAMED_KEYS`` it sets moved to its
    new name (a copy; a warning names both). ``ConfigKeyError`` when it sets the old and the new
    key to different values."""
    if not isinstance(conf, dict):
        return conf
    conf = copy.deepcopy(conf)
    for old, (new, same) in RENAMED_KEYS.items():
        section, _, last = old.rpartition(".")
        parent = _get(conf, section)
        if not isinstance(parent, dict) or last not in parent:
            continue
        value, new_last = parent.pop(last), new.rpartition(".")[2]
        if new_last in parent and parent[new_last] != value:
            raise ConfigKeyError(f"config key {old!r} was renamed to {new!r} ({same}), and both are set to different "
                                 f"values ({value!r}, {parent[new_last]!r}): keep only {new}")
        parent[new_last] = value
        log.warning("config key %s is now %s (%s): read as %s", old, new, same, new)
    return conf


def _get(conf: dict[str, Any], key: str) -> Any:
    for part in key.split("."):
        if not isinstance(conf, dict) or part not in conf:
            return None
        conf = conf[part]
    return conf


def _non_finite(conf: Any, prefix: str = "") -> tuple[str, float] | None:
    """The first key (dotted) of ``conf`` holding a NaN or infinite number, with that number."""
    if isinstance(conf, dict):
        for key, value in conf.items():
            found = _non_finite(value, f"{prefix}{key}.")
            if found:
                return found
    elif isinstance(conf, (list, tuple)):
        for value in conf:
            found = _non_finite(value, prefix)
            if found:
                return found
    elif isinstance(conf, float) and not math.isfinite(conf):
        return prefix[:-1], conf
    return None


def check_ranges(conf: dict[str, Any]) -> None:
    """Check ``conf`` against ``RANGE_RULES``; ``ConfigValueError`` names the key, value and range.
    No number anywhere may be NaN or infinite (``.nan``, ``.inf`` in YAML, ``--lr inf``)."""
    found = _non_finite(conf)
    if found:
        key, value = found
        rule = RANGE_RULES.get(key)
        must = f"; must be {rule[1]}" if rule is not None and isinstance(rule[1], str) else ""
        raise ConfigValueError(f"config {key}: {value!r} is not a finite number{must}", key)
    for key in RANGE_RULES:
        check_value(key, _get(conf, key))


def check_value(key: str, value: Any) -> None:
    """Check one value against its rule in ``RANGE_RULES`` (the check of :func:`check_ranges`, for
    the code that reads the value: it raises the same ``ConfigValueError``, naming the key).
    ``None`` and booleans pass (their types are checked against the defaults)."""
    test, text = RANGE_RULES[key]
    if value is None or isinstance(value, bool):
        return
    text = text() if callable(text) else text
    if isinstance(value, str) and not text.startswith("one of"):
        return  # a multi-type key's string form (e.g. "auto"): not a number to range-check
    try:
        ok = bool(test(value))
    except TypeError:
        ok = False
    if not ok and text.startswith("one of "):
        choices = text[len("one of "):].split(", ")
        allowed = ", ".join(choices[:-1]) + " or " + choices[-1] if len(choices) > 1 else choices[0]
        raise ConfigValueError(f"config {key}: {value!r} is not allowed; {key} must be {allowed}", key)
    if not ok:
        raise ConfigValueError(f"config {key}: {value!r} is out of range; must be {text}", key)


def load_preset(name_or_path: str) -> dict[str, Any]:
    """A preset by name (``paper``, ``cpu``) or a YAML file path."""
    path = CONFIG_DIR / f"{name_or_path}.yaml" if name_or_path in PRESETS else Path(name_or_path)
    if not path.is_file():
        raise FileNotFoundError(f"config {name_or_path!r} not found (presets: {PRESETS}, or a YAML file)")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read the config file ({err})") from None
    conf = load_yaml(text, str(path)) or {}
    if not isinstance(conf, dict):
        raise ValueError(f"{path}: a config file must hold a mapping, got {type(conf).__name__}")
    return conf


def build_config(
    preset: str | list[str] | tuple[str, ...] | None = None, overrides: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """Defaults, then the preset(s) in order, then each override (later wins).

    Every value is checked (types against the defaults and ``CONF_TYPES``, then ``RANGE_RULES``):
    ``KeyError`` for unknown keys, ``ValueError`` (:class:`ConfigValueError`) for bad values; a
    preset's errors name its file.
    """
    presets = [preset] if isinstance(preset, str) else list(preset or [])
    conf = merge_conf(DEFAULT_CONF, None)
    for name in presets:
        try:
            layer = upgrade_renamed_keys(load_preset(name))
            conf = merge_conf(conf, layer, check_types=True, types=CONF_TYPES)
            check_ranges(layer)  # the values this file sets, so that the message can name it
        except ConfigValueError as err:  # name the file the bad value came from
            raise ConfigValueError(f"{name}: {err}", err.key) from None
        except ConfigKeyError as err:
            raise ConfigKeyError(f"{name}: {err}") from None
    for override in overrides or []:
        conf = merge_conf(conf, upgrade_renamed_keys(override), check_types=True, types=CONF_TYPES)
    check_ranges(conf)
    check_option_combinations(conf)
    if conf["model"]["head_init"] == "pca" and conf["model"]["head"]["hidden_dim"]:
        raise ConfigValueError(
            f"config model.head_init: pca sets a single 1x1 convolution head, but model.head.hidden_dim is "
            f"{conf['model']['head']['hidden_dim']}; use model.head.hidden_dim=0 or model.head_init=random",
            "model.head_init",
        )
    return conf


def check_option_combinations(conf: dict[str, Any]) -> None:
    """The options beyond the paper that do not fit the rest of ``conf``: ``ConfigValueError``
    naming the key (configurations without those sections, saved before they existed, pass)."""
    teacher = (conf.get("teacher") or {}).get("ema", 0.0)
    if teacher and conf["loss"]["name"] not in teacher_losses():
        raise ConfigValueError(
            f"config teacher.ema: {teacher} needs a loss that matches through B ({' or '.join(teacher_losses())}); "
            f"the {conf['loss']['name']!r} loss does not use a teacher's descriptors of B", "teacher.ema"
        )
    joint = (conf.get("joint_collage") or {}).get("weight", 0.0)
    if joint:
        data = conf["data"]
        if data["kind"] != "unordered" or needs_correspondences(conf["loss"]["name"]):
            raise ConfigValueError(
                f"config joint_collage.weight: {joint} adds collages to a run on unordered images (data.kind "
                f"unordered, a cycle or identical-view loss), not to data.kind {data['kind']!r} with the "
                f"{conf['loss']['name']!r} loss (for collages alone: data.kind collage)", "joint_collage.weight")
    if (conf.get("pairing") or {}).get("mode", "random") == "retrieval":
        if not is_image_folder(conf["data"]["kind"]):
            raise ConfigValueError(
                f"config pairing.mode: retrieval draws B for unordered images; data.kind {conf['data']['kind']!r} "
                "brings its own pairs", "pairing.mode"
            )
        if conf["data"]["pairs"]:
            raise ConfigValueError("config pairing.mode: retrieval and a pair list (data.pairs) exclude each other: "
                                   "the pair list fixes B", "pairing.mode")
