"""``cyclecorr grasp``: predict annotated grasp axes in a new image."""

from __future__ import annotations

import argparse
import json

HELP = "predict grasp axes (2D, and a 6D gripper pose with depth) from a reference annotation"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cyclecorr.commands import MODEL_HELP as MODEL_PATH_HELP
    from cyclecorr.commands import number

    p.add_argument("--model", required=True, help=MODEL_PATH_HELP)
    p.add_argument("--reference", required=True,
                   help="JSON: {image, objects: [{name, points: [[x1,y1],[x2,y2]]}]}, or COCO keypoints "
                        "(cyclecorr annotate: keypoints 1-2, 3-4, ... of a category are axes)")
    p.add_argument("--reference-frame", metavar="NAME",
                   help="with a COCO reference: the image to take the axes from (default: the first with one)")
    p.add_argument("--image", required=True)
    p.add_argument("--depth", help="depth of IMAGE: 16-bit PNG (millimetres) or .npy (metres)")
    p.add_argument("--depth-scale", type=number(float, 0, low_open=True), default=1000.0,
                   help="PNG depth units per metre (> 0)")
    p.add_argument("--intrinsics", help="3x3 camera matrix text file (needed with --depth)")
    p.add_argument("--out", help="write the predictions as JSON")
    p.add_argument("--device", default="cpu")


def run(args: argparse.Namespace) -> int:
    from cyclecorr.api import DescriptorModel
    from cyclecorr.checks import check_output_file
    from cyclecorr.commands import check_device
    from cyclecorr.data.images import load_image
    from cyclecorr.grasp import predict_grasps, read_depth, read_intrinsics, read_reference

    check_device(args.device)
    if args.out:  # before the model and the images: a bad --out costs nothing
        check_output_file(args.out, "output file (--out)")
    ref_path, objects = read_reference(args.reference, args.reference_frame)
    model = DescriptorModel.load(args.model, device=check_device(args.device))
    depth = read_depth(args.depth, args.depth_scale) if args.depth else None
    K = read_intrinsics(args.intrinsics) if args.intrinsics else None
    grasps = predict_grasps(model, load_image(ref_path), objects, load_image(args.image), depth, K)
    for g in grasps:
        line = f"{g.name}: centre ({g.center[0]:.1f}, {g.center[1]:.1f}) px, angle {g.angle:.1f} deg, length {g.length:.1f} px, confidence {g.confidence:.2f}"
        if g.pose is not None:
            x, y, z = g.pose[:3, 3]
            line += f", position ({x:.3f}, {y:.3f}, {z:.3f}) m, width {g.width:.3f} m"
        print(line)
    if args.out:
        with open(args.out, "w") as f:
            json.dump([g.to_dict() for g in grasps], f, indent=2)
    return 0
