"""``cyclecorr export``: a model as ONNX or TorchScript, checked against PyTorch on a real image."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "export a model to ONNX or TorchScript and check it against PyTorch (dynamic batch and image size)"


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 240x320, got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError(f"the example size must be at least 16x16, got {text!r}")
    return h, w


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cyclecorr.commands import MODEL_HELP as MODEL_PATH_HELP

    p.add_argument("model", metavar="MODEL", help=MODEL_PATH_HELP)
    p.add_argument("--format", required=True, choices=["onnx", "torchscript"], help="what to write")
    p.add_argument("--out", type=Path, default=None,
                   help="output file (default: beside the model, model.onnx / model.pt, with -upsample / -fp16)")
    p.add_argument("--upsample", action="store_true",
                   help="descriptors at input resolution (B, D, H, W) instead of the stride-8 map")
    p.add_argument("--fp16", action="store_true",
                   help="float16 weights and arithmetic inside the graph (input and output stay float32); for GPUs")
    p.add_argument("--image", default=None, help="photo for the parity check (default: scikit-image's astronaut)")
    p.add_argument("--size", type=_size, default=(240, 320), metavar="HxW", help="example size traced (240x320)")


def _default_out(model: str, fmt: str, upsample: bool, fp16: bool) -> Path:
    from cyclecorr.export import FORMATS
    from cyclecorr.models.checkpoint import resolve_model_path

    _, file = resolve_model_path(model)
    folder = file.parent.parent if file.parent.name == "checkpoints" else file.parent
    stem = "model" + ("-upsample" if upsample else "") + ("-fp16" if fp16 else "")
    return folder / f"{stem}{FORMATS[fmt]}"


def run(args: argparse.Namespace) -> int:
    from cyclecorr.api import as_image_tensor
    from cyclecorr.checks import check_output_file
    from cyclecorr.export import export_and_check, sample_photo
    from cyclecorr.models import load_any

    # the output first: a bad --out should not cost a model load, a trace and a parity check
    out = check_output_file(args.out or _default_out(args.model, args.format, args.upsample, args.fp16),
                            "output file (--out)")
    model = load_any(args.model)
    if args.image:
        from cyclecorr.data.images import load_image

        image, source = as_image_tensor(load_image(args.image)), args.image
    else:
        image, source = sample_photo()
    check = export_and_check(model, out, args.format, image=image, upsample=args.upsample, half=args.fp16,
                             image_size=args.size)
    print(f"wrote {check.path} ({args.format}, traced at {args.size[0]}x{args.size[1]}, "
          f"{'upsampled' if args.upsample else 'stride 8'}{', float16' if args.fp16 else ''})")
    for (b, h, w), diff in zip(check.sizes, check.diffs):
        print(f"  parity on {source}, batch {b} at {h}x{w}: max abs difference {diff:.2e}")
    print(f"max abs difference to PyTorch: {check.max_abs_diff:.2e}")
    return 0
