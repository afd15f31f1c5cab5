"""The ``cyclecorr`` command line: wires sub-commands to library modules; holds no logic.

Each sub-command lives in ``cyclecorr/commands/<name>.py`` and defines ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only when their command
runs, so ``cyclecorr --help`` is fast and one broken optional dependency breaks one command only.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> module; the order is the order in ``cyclecorr --help``.
COMMANDS = {
    "train": "cyclecorr.commands.train",
    "prepare": "cyclecorr.commands.prepare",
    "viz": "cyclecorr.commands.viz",
    "grasp": "cyclecorr.commands.grasp",
    "view": "cyclecorr.commands.view",
    "evaluate": "cyclecorr.commands.evaluate",
    "sim": "cyclecorr.commands.sim",
    "demo": "cyclecorr.commands.demo",
    "export": "cyclecorr.commands.export",
    "list": "cyclecorr.commands.list",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cyclecorr",
        description="Dense visual descriptors from unordered RGB images (Cycle-Correspondence Loss).",
    )
    from cyclecorr import __version__

    parser.add_argument("--version", action="version", version=f"cyclecorr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (FileNotFoundError, ValueError, KeyError) as err:  # user errors: one clear line, no traceback
        print(f"cyclecorr {args.command}: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
