"""``cyclecorr demo``: the main job on an embedded default (simulate, train IV then CCL, evaluate, report)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = (
    "run the whole method on simulated data: render the paper-mode training set and test set (cached), "
    "choose the recipe, train identical view then CCL + IV, evaluate against the untrained start, write a report folder"
)


def _size(text: str) -> list[int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 120x160, got {text!r}") from None
    if h < 32 or w < 32:
        raise argparse.ArgumentTypeError(f"training size must be at least 32x32, got {text!r}")
    return [h, w]


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=None, help="report folder (cyclecorr-demo)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="folder for the simulated data (~/.cache/cyclecorr/demo); reused when the settings match")
    parser.add_argument("--tiny", action="store_true",
                        help="a tiny configuration (a few frames and steps; about a minute): checks the pipeline only")
    parser.add_argument("--steps-identical", type=_positive, default=None, metavar="N",
                        help="identical-view training steps (100)")
    parser.add_argument("--steps-cycle", type=_positive, default=None, metavar="N", help="CCL + IV training steps (100)")
    parser.add_argument("--train-frames", type=_positive, default=None, metavar="N",
                        help="simulated training frames (200)")
    parser.add_argument("--bench-scenes", type=_positive, default=None, metavar="N", help="test scenes, one image each (40)")
    parser.add_argument("--size", type=_size, default=None, metavar="HxW",
                        help="training size; the evaluation runs at its long side (120x160)")
    parser.add_argument("--max-pairs", type=_positive, default=None, metavar="N",
                        help="cross-scene test pairs evaluated (200)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the data, the training and the pair sample (0)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="any demo setting (cyclecorr.demo.default_conf), e.g. train.steps_identical=40, "
                             "sim.train_frames=50, eval.baseline=imagenet-resnet50; values are YAML, typed "
                             "like the defaults; repeatable, after the flags (later wins)")


# flag (argparse dest) -> the demo configuration key it sets (cyclecorr.demo.default_conf)
FLAG_KEYS = {
    "out": "out",
    "cache": "cache",
    "seed": "seed",
    "steps_identical": "train.steps_identical",
    "steps_cycle": "train.steps_cycle",
    "size": "train.size",
    "train_frames": "sim.train_frames",
    "bench_scenes": "sim.bench_scenes",
    "max_pairs": "eval.max_pairs",
}


def run(args: argparse.Namespace) -> int:
    from cyclecorr.conf import nested, parse_override
    from cyclecorr.demo import build_conf, run_demo

    overrides = []
    for dest, key in FLAG_KEYS.items():
        value = getattr(args, dest)
        if value is not None:
            overrides.append(nested(key, str(value) if isinstance(value, Path) else value))
    if args.no_progress:
        overrides.append({"progress": False})
    overrides += [parse_override(item) for item in args.set]  # after the flags: --set wins
    run_demo(build_conf(overrides, tiny=args.tiny))
    return 0
