"""``cyclecorr viz``: PNG pictures of a model (matching heatmaps, PCA colours, confidence maps)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "draw matching heatmaps, PCA descriptor images or confidence maps as PNG files"


def _point(text: str) -> tuple[float, float]:
    import math

    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"point {text!r} must look like X,Y") from err
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"point {text!r}: coordinates must be finite numbers")
    return x, y


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cyclecorr.commands import MODEL_HELP as MODEL_PATH_HELP

    sub = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    h = sub.add_parser("heatmap", help="matching distribution of reference points over target images")
    h.add_argument("--model", required=True, help=MODEL_PATH_HELP)
    h.add_argument("--reference", required=True)
    h.add_argument("--points", type=_point, nargs="+", required=True, metavar="X,Y")
    h.add_argument("--targets", nargs="+", required=True)
    h.add_argument("--out", default="heatmaps.png")
    c = sub.add_parser("pca", help="descriptor images as RGB (one PCA fitted over all images)")
    c.add_argument("--model", required=True, help=MODEL_PATH_HELP)
    c.add_argument("images", nargs="+")
    c.add_argument("--out", default="pca")
    f = sub.add_parser("confidence", help="per-pixel matching variance of IMAGE over REFERENCE")
    f.add_argument("--model", required=True, help=MODEL_PATH_HELP)
    f.add_argument("--image", required=True)
    f.add_argument("--reference", required=True)
    f.add_argument("--out", default="confidence.png")
    for q in (h, c, f):
        q.add_argument("--device", default="cpu")


def run(args: argparse.Namespace) -> int:
    from PIL import Image

    from cyclecorr.api import DescriptorModel
    from cyclecorr.checks import check_output_dir, check_output_file
    from cyclecorr.commands import check_device
    from cyclecorr.data.images import load_image
    from cyclecorr.viz.heatmap import figure_path

    check_device(args.device)
    # the output first: a bad --out should not cost a model load and a forward pass
    if args.what == "pca":
        check_output_dir(args.out, "output folder (--out)")
    else:
        check_output_file(args.out, "output file (--out)")  # a folder given as the file is refused as given
        args.out = str(figure_path(args.out))  # the file matplotlib really writes (.png added when none)
        check_output_file(args.out, "output file (--out)")
    model = DescriptorModel.load(args.model, device=check_device(args.device))

    def read(path: str):
        """The image at ``path``, refused with its name when it is smaller than a descriptor cell."""
        image = load_image(path)
        if min(image.shape[:2]) < model.stride:
            raise ValueError(f"{path}: {image.shape[1]}x{image.shape[0]} pixels is smaller than one descriptor cell "
                             f"({model.stride}x{model.stride} pixels); give a larger image")
        return image

    if args.what == "heatmap":
        from cyclecorr.viz.heatmap import plot_matching_heatmaps

        path = plot_matching_heatmaps(model, read(args.reference), args.points, [read(t) for t in args.targets], args.out)
        print(f"wrote {path}")
    elif args.what == "pca":
        from collections import Counter

        from cyclecorr.viz.pca import fit_pca

        images = [read(p) for p in args.images]
        descs = [model.describe(img)[0].cpu() for img in images]
        pca = fit_pca(descs)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        stems = Counter(Path(src).stem for src in args.images)
        for k, (src, desc) in enumerate(zip(args.images, descs)):
            # images of the same name (from different folders) each get their own file
            name = Path(src).stem + (f"_{k}" if stems[Path(src).stem] > 1 else "")
            target = out / f"{name}_pca.png"
            Image.fromarray(pca.to_rgb(desc)).save(target)
            print(f"wrote {target}")
    else:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from cyclecorr.viz.heatmap import confidence_map

        image = read(args.image)
        var = confidence_map(model, image, read(args.reference))
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
        ax[0].imshow(image)
        im = ax[1].imshow(var.numpy(), cmap="magma_r")
        fig.colorbar(im, ax=ax[1], label="matching variance (px²), low = confident")
        for a in ax:
            a.axis("off")
        fig.tight_layout()
        fig.savefig(args.out, dpi=100)
        print(f"wrote {args.out}")
    return 0
