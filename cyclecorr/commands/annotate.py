"""``cyclecorr annotate``: label named points on a few frames, with proposals from a model."""

from __future__ import annotations

import argparse

HELP = "label named keypoints on a few chosen frames in the browser, with model proposals (COCO keypoints)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cyclecorr.commands import MODEL_HELP as MODEL_PATH_HELP
    from cyclecorr.commands import number

    p.add_argument("images", nargs="+", metavar="IMAGES",
                   help="the recording: a folder of images (recursive), a list file, or image files")
    p.add_argument("--out", required=True, help="labels file (COCO keypoints JSON); an existing one is continued")
    p.add_argument("--model", required=True,
                   help=MODEL_PATH_HELP + " (the untrained start: cyclecorr train --steps 0 --set model.head_init=pca)")
    p.add_argument("--frames", default="8",
                   help="how many frames to choose (default 8), or a text file naming the frames, one per line")
    p.add_argument("--names", help="point names, comma separated (else typed in the page)")
    p.add_argument("--port", type=int, default=8766, help="port on 127.0.0.1 (0: any free port)")
    p.add_argument("--max-side", type=number(int, 8), default=640,
                   help="the model sees frames scaled to at most this many pixels on the longer side")
    p.add_argument("--device", default="cpu")


def frames_option(text: str):
    """``--frames``: a whole number >= 1, or a text file of image names (one a line, ``#`` comments)."""
    from pathlib import Path

    if text.strip().isdigit():
        count = int(text)
        if count < 1:
            raise ValueError("--frames 0: choose at least 1 frame")
        return count
    path = Path(text)
    if not path.is_file():
        raise ValueError(f"--frames {text}: neither a number of frames nor an existing text file of image names")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"--frames {text}: cannot read it ({err})") from None
    names = [line.strip() for line in lines if line.strip() and not line.strip().startswith("#")]
    if not names:
        raise ValueError(f"--frames {text}: names no image")
    return names


def recording(sources: list[str]):
    """The images of IMAGES: one folder or list file, or image files."""
    from pathlib import Path

    from cyclecorr.data.images import IMAGE_EXTENSIONS, find_images

    if len(sources) == 1 and Path(sources[0]).suffix.lower() not in IMAGE_EXTENSIONS:
        if not Path(sources[0]).exists():
            raise ValueError(f"IMAGES {sources[0]}: no such folder or list file")
        return find_images(sources[0])
    paths = [Path(s) for s in sources]
    for p in paths:
        if not p.is_file():
            raise ValueError(f"IMAGES: {p} is not an image file")
    return paths


def run(args: argparse.Namespace) -> int:
    import os
    from pathlib import Path

    from cyclecorr.api import DescriptorModel
    from cyclecorr.checks import check_output_file
    from cyclecorr.commands import check_device
    from cyclecorr.viz.annotate import open_session, parse_names, read_labels
    from cyclecorr.viz.viewer import check_port, make_server, serve_until_interrupted

    check_port(args.port)  # every check before the model load and the descriptors
    check_device(args.device)
    names = parse_names(args.names)
    frames = frames_option(args.frames)
    out = Path(args.out)
    if out.suffix.lower() != ".json":
        raise ValueError(f"--out {out}: give a .json file name (COCO keypoints)")
    check_output_file(out, "labels file (--out)")
    if out.exists() and not os.access(out, os.W_OK):
        raise ValueError(f"--out {out}: the file is not writable (check its permissions, or choose another path)")
    data = read_labels(out)
    images = recording(args.images)
    if data is None and isinstance(frames, int) and len(images) < frames:
        raise ValueError(f"IMAGES {' '.join(args.images)}: {len(images)} image(s), fewer than --frames {frames}")
    model = DescriptorModel.load(args.model, device=check_device(args.device))
    session = open_session(model, images, out, frames, names, data, args.max_side)
    server = make_server(session, args.port)
    host, port = server.server_address[:2]
    print(f"cyclecorr annotate on http://{host}:{port}/  ({session.progress()}; saving to {out}; Ctrl-C to stop)",
          flush=True)
    serve_until_interrupted(server)
    print(f"{session.progress()}; saved {out}")
    return 0
