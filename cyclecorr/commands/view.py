"""``cyclecorr view``: the interactive heatmap viewer on localhost."""

from __future__ import annotations

import argparse

HELP = "serve an interactive heatmap viewer for a model and some images on localhost"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cyclecorr.commands import MODEL_HELP as MODEL_PATH_HELP

    p.add_argument("--model", required=True, help=MODEL_PATH_HELP)
    p.add_argument("images", nargs="+", help="two or more images")
    p.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1 (0: any free port)")
    p.add_argument("--max-side", type=int, default=640, help="downscale images so the longer side is at most this")
    p.add_argument("--device", default="cpu")


def run(args: argparse.Namespace) -> int:
    from cyclecorr.api import DescriptorModel
    from cyclecorr.commands import check_device
    from cyclecorr.viz.viewer import ViewerState, check_port, load_viewer_images, make_server, serve_until_interrupted

    check_port(args.port)  # before the model load and the descriptors
    if args.max_side is not None and args.max_side < 8:  # one descriptor cell of the stride-8 map
        raise ValueError(f"--max-side must be at least 8 pixels (one descriptor cell), got {args.max_side}")
    check_device(args.device)
    model = DescriptorModel.load(args.model, device=check_device(args.device))
    state = ViewerState(model, load_viewer_images(args.images, args.max_side, min_side=model.stride))
    server = make_server(state, args.port)
    host, port = server.server_address[:2]
    print(f"cyclecorr viewer on http://{host}:{port}/  (Ctrl-C to stop)", flush=True)
    serve_until_interrupted(server)
    return 0
