"""``cyclecorr prepare``: a video or a folder of photos -> a folder of training frames."""

from __future__ import annotations

import argparse

HELP = "turn a video or a photo folder into a training folder (drops blurry and duplicate frames)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cyclecorr.commands import number

    parser.add_argument("input", help="a video file (anything OpenCV reads), a folder of images, or a list file")
    parser.add_argument("output", help="output folder (images/, masks/, contact_sheet.png, frames.csv, prepare.json)")
    parser.add_argument("--stride", type=number(int, 1), default=1, help="use every N-th frame / image (default 1)")
    parser.add_argument("--resize", type=number(int, 8), default=None, metavar="PIXELS",
                        help="shrink written frames to this long side (default: unchanged)")
    parser.add_argument("--max-frames", type=number(int, 1), default=None, help="stop after this many kept frames")
    parser.add_argument("--blur-threshold", type=number(float, 0), default=None,
                        help="fixed variance-of-Laplacian threshold (default: automatic, relative to the video)")
    parser.add_argument("--duplicate-threshold", type=number(float, 0, 1), default=0.002, metavar="FRACTION",
                        help="a frame is a duplicate when less than this fraction of its thumbnail changed "
                             "since the last kept frame (default 0.002; 0 keeps duplicates)")
    parser.add_argument("--format", choices=["png", "jpg"], default="png", help="image format of the frames")
    parser.add_argument("--jpeg-quality", type=number(int, 0, 100), default=95, help="0 to 100 (95)")
    parser.add_argument("--masks", choices=["auto", "always", "none"], default="auto",
                        help="foreground masks: when the set looks fixed-camera (auto), always, or never")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier prepare output folder")
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cyclecorr.checks import check_output_dir
    from cyclecorr.prepare import prepare

    # before reading the video: the output must be a folder, and its parent must take the
    # temporary folder that is renamed to it at the end
    out = Path(args.output).resolve()
    if out.exists() and not out.is_dir():
        raise ValueError(f"the output folder {args.output} is an existing file, not a folder: choose another path")
    check_output_dir(out.parent, "parent folder of the output")

    conf = {
        "stride": args.stride,
        "resize": args.resize,
        "max_frames": args.max_frames,
        "blur_threshold": args.blur_threshold,
        "duplicate_fraction": args.duplicate_threshold,
        "image_format": args.format,
        "jpeg_quality": args.jpeg_quality,
        "masks": args.masks,
        "overwrite": args.overwrite,
    }
    prepare(args.input, args.output, conf, log=None if args.quiet else print)
    return 0
