"""``cyclecorr list``: the names the other commands take (methods, formats, backbones, presets, losses, kinds)."""

from __future__ import annotations

import argparse

HELP = "list evaluation methods, dataset formats, backbones, training presets, losses and data kinds"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cyclecorr.registry import KINDS

    parser.add_argument("what", nargs="*", metavar="WHAT",
                        help=f"what to list: {', '.join(KINDS)} (default: all)")


def run(args: argparse.Namespace) -> int:
    from cyclecorr.registry import format_listing

    print(format_listing(args.what or None))
    return 0
