"""``cyclecorr sim``: render tabletop scenes with ground truth (unordered RGB, multi-view RGB-D, benchmark)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HELP = (
    "render tabletop scenes with pybullet: unordered RGB training sets, multi-view RGB-D folders, keypoint benchmarks"
)

DEFAULT_NUM = {"unordered": 200, "multiview": 60, "benchmark": 20, "paper": 500}


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 240x320, got {text!r}") from None
    if h < 8 or w < 8:
        raise argparse.ArgumentTypeError(f"image size must be at least 8x8, got {text!r}")
    return h, w


def _range(text: str) -> tuple[int, int]:
    try:
        parts = [int(v) for v in text.split("-")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or MIN-MAX, got {text!r}") from None
    lo, hi = (parts[0], parts[0]) if len(parts) == 1 else parts[:2]
    if len(parts) > 2 or lo < 0 or hi < lo:
        raise argparse.ArgumentTypeError(f"expected N or MIN-MAX with 0 <= MIN <= MAX, got {text!r}")
    return lo, hi


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cyclecorr.commands import number

    parser.add_argument(
        "mode",
        choices=["unordered", "multiview", "benchmark", "paper"],
        help="unordered: RGB only, one camera, objects re-arranged per frame; multiview: RGB-D "
        "frames + poses per scene (7-Scenes layout); benchmark: many scenes with COCO keypoints; "
        "paper: the paper's regime, a fixed top-down camera over 12 objects all shuffled every frame "
        "(train/) and a keypoint test set of other scenes (test/)",
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument(
        "--num",
        type=int,
        default=None,
        help="unordered: frames (200); multiview: views per scene (60); benchmark: scenes (20); "
        "paper: training frames (500)",
    )
    parser.add_argument("--scenes", type=int, default=2, help="multiview: number of scene folders (2)")
    parser.add_argument("--views", type=int, default=3, help="benchmark: views per scene (3)")
    parser.add_argument("--test", type=int, default=80, help="paper: test images, one scene each (80)")
    parser.add_argument("--val", type=int, default=0,
                        help="paper: also write this many labelled validation scenes, drawn like the test scenes but "
                        "never one of them (val/annotations.json, for train --val-keypoints; 0)")
    parser.add_argument(
        "--pairs", type=int, default=0,
        help="paper: also write this many training-frame pairs with ground-truth correspondences from the object "
        "poses (train-pairs/pairs.txt, for --kind correspondences; 0)",
    )
    parser.add_argument("--pair-points", type=int, default=500, help="paper: correspondences per pair at most (500)")
    parser.add_argument("--seed", type=int, default=0, help="random seed: same seed, same files")
    parser.add_argument("--size", type=_size, default=(240, 320), metavar="HxW", help="image size (240x320)")
    parser.add_argument("--hfov", type=number(float, 0, 180, low_open=True, high_open=True), default=60.0,
                        help="horizontal field of view in degrees, in (0, 180) (60)")
    parser.add_argument(
        "--objects",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder of .obj meshes (textures via their .mtl map_Kd or a same-name image) added "
        "to the built-in objects",
    )
    parser.add_argument("--only-objects", action="store_true", help="use only the meshes of --objects")
    parser.add_argument("--num-objects", type=_range, default=None, metavar="MIN-MAX", help="objects per scene (3-6)")
    parser.add_argument(
        "--distractors",
        type=_range,
        default=None,
        metavar="MIN-MAX",
        help="distractor objects per scene (0-3; benchmark 1-3)",
    )
    parser.add_argument(
        "--jitter",
        type=number(float, 0),
        default=0.0,
        metavar="M",
        help="unordered: per-frame camera jitter, metres (~radians x 2) (0)",
    )
    parser.add_argument(
        "--top-down",
        action="store_true",
        help="unordered: fixed top-down camera, static table and light (static background)",
    )
    parser.add_argument(
        "--small-objects", action="store_true", help="unordered: 1-3 small objects per frame, no distractors"
    )
    parser.add_argument(
        "--masks",
        type=Path,
        default=None,
        metavar="DIR",
        help="unordered: write true foreground masks here (default with --top-down: <out>-masks)",
    )
    parser.add_argument(
        "--trajectory",
        choices=["orbit", "random"],
        default="orbit",
        help="multiview: smooth orbit (small motion between frames) or random views",
    )
    parser.add_argument("--keypoints", type=int, default=10, help="benchmark, paper: keypoints per object (10)")
    parser.add_argument("--no-masks", action="store_true", help="benchmark: do not write instance masks")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from cyclecorr.checks import check_output_dir
    from cyclecorr.sim import assets as sim_assets
    from cyclecorr.sim import writers

    console = Console()
    if args.mode != "unordered":
        wrong = [
            flag
            for flag, used in (
                ("--top-down", args.top_down),
                ("--small-objects", args.small_objects),
                ("--masks", args.masks is not None),
                ("--jitter", args.jitter != 0),
            )
            if used
        ]
        if wrong:
            raise ValueError(f"{', '.join(wrong)} only apply to the unordered mode")
    if args.mode != "paper" and (args.pairs or args.val):
        raise ValueError(f"{'--pairs' if args.pairs else '--val'} only applies to the paper mode")
    if args.val == 1 or args.val < 0:
        raise ValueError(f"--val must be 0 or at least 2 (labelled pairs), got {args.val}")
    if args.pairs < 0 or args.pair_points < 1:
        raise ValueError(f"--pairs must be at least 0 and --pair-points at least 1, got {args.pairs}, {args.pair_points}")
    if args.mode == "paper":
        wrong = [
            flag
            for flag, used in (
                ("--num-objects", args.num_objects is not None),
                ("--distractors", args.distractors is not None),
                ("--only-objects", args.only_objects),
            )
            if used
        ]
        if wrong:
            raise ValueError(f"{', '.join(wrong)} do not apply to the paper mode (its scenes are fixed by the mode)")
    check_output_dir(args.out, "output folder (--out)")  # before any scene is built
    assets = [] if args.only_objects else sim_assets.builtin_assets()
    if args.objects is not None:
        # the paper mode takes the first 12 objects: the user's meshes come first there
        extra = sim_assets.folder_assets(args.objects)
        assets = extra + assets if args.mode == "paper" else assets + extra
    elif args.only_objects:
        raise ValueError("--only-objects needs --objects DIR")
    if not assets:
        raise ValueError("no object meshes found (is pybullet installed?)")
    h, w = args.size
    conf = {"height": h, "width": w, "hfov": args.hfov}
    if args.num_objects is not None:
        conf["num_objects"] = args.num_objects
    if args.distractors is not None:
        conf["num_distractors"] = args.distractors
    num = DEFAULT_NUM[args.mode] if args.num is None else args.num
    if num < 1:
        raise ValueError(f"--num must be at least 1, got {num}")
    sources = sorted({a.source for a in assets})
    console.print(
        f"sim {args.mode}: {len(assets)} objects ({', '.join(a.name for a in assets)}) from {', '.join(sources)}"
    )
    start = time.perf_counter()
    common = {"seed": args.seed, "assets": assets, "scene_conf": conf, "progress": not args.no_progress}
    if args.mode == "unordered":
        summary = writers.generate_unordered(
            args.out,
            num,
            jitter=args.jitter,
            top_down=args.top_down,
            small_objects=args.small_objects,
            masks_dir=args.masks,
            **common,
        )
        frames = num
    elif args.mode == "multiview":
        summary = writers.generate_multiview(args.out, num, scenes=args.scenes, trajectory=args.trajectory, **common)
        frames = num * args.scenes
    elif args.mode == "paper":
        summary = writers.generate_paper(args.out, num, test=args.test, num_keypoints=args.keypoints, pairs=args.pairs,
                                          pair_points=args.pair_points, val=args.val, **common)
        frames = num + args.test + args.val
    else:
        summary = writers.generate_benchmark(
            args.out, num, views=args.views, num_keypoints=args.keypoints, write_masks=not args.no_masks, **common
        )
        frames = num * args.views
    elapsed = time.perf_counter() - start
    for key, value in summary.items():
        console.print(f"  {key}: {value}")
    console.print(
        f"  {frames} frames in {elapsed:.1f} s ({frames / elapsed:.1f} frames/s including scene building and writing)"
    )
    return 0
