"""``cyclecorr demo``: the main job on an embedded default (simulate, train IV then CCL, evaluate, report)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = (
    "run the whole method on simulated data: render a training set and a benchmark (cached), train "
    "identical-view then CCL, evaluate against ImageNet features, write a report folder"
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
                        help="identical-view training steps (80)")
    parser.add_argument("--steps-cycle", type=_positive, default=None, metavar="N", help="CCL training steps (80)")
    parser.add_argument("--train-frames", type=_positive, default=None, metavar="N",
                        help="simulated training frames (200)")
    parser.add_argument("--bench-scenes", type=_positive, default=None, metavar="N", help="benchmark scenes (20)")
    parser.add_argument("--size", type=_size, default=None, metavar="HxW",
                        help="training size; the evaluation runs at its long side (120x160)")
    parser.add_argument("--max-pairs", type=_positive, default=None, metavar="N",
                        help="cross-scene benchmark pairs evaluated (60)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the data, the training and the pair sample (0)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from cyclecorr.demo import default_conf, run_demo, tiny_conf
    from cyclecorr.utils import merge_conf

    conf = tiny_conf() if args.tiny else {}
    given = {
        ("out",): None if args.out is None else str(args.out),
        ("cache",): None if args.cache is None else str(args.cache),
        ("seed",): args.seed,
        ("train", "steps_identical"): args.steps_identical,
        ("train", "steps_cycle"): args.steps_cycle,
        ("train", "size"): args.size,
        ("sim", "train_frames"): args.train_frames,
        ("sim", "bench_scenes"): args.bench_scenes,
        ("eval", "max_pairs"): args.max_pairs,
    }
    overrides: dict = {"progress": not args.no_progress}
    for keys, value in given.items():
        if value is None:
            continue
        node = overrides
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = value
    conf = merge_conf(conf if args.tiny else default_conf, overrides)
    run_demo(conf)
    return 0
