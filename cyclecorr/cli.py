"""The ``cyclecorr`` command line: wires sub-commands to library modules; holds no logic.

Each sub-command lives in ``cyclecorr/commands/<name>.py`` and defines ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only when their command
runs, so ``cyclecorr --help`` is fast and one broken optional dependency breaks one command only.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

# name -> module; the order is the order in ``cyclecorr --help``.
COMMANDS = {
    "train": "cyclecorr.commands.train",
    "prepare": "cyclecorr.commands.prepare",
    "viz": "cyclecorr.commands.viz",
    "grasp": "cyclecorr.commands.grasp",
    "view": "cyclecorr.commands.view",
    "annotate": "cyclecorr.commands.annotate",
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


def user_error_classes() -> tuple[type[BaseException], ...]:
    """The exception classes a user's input, files or machine can cause: one line, no traceback.

    Bad values and missing or unreadable files (``ValueError``, ``KeyError``, ``OSError``: a full
    disk, a folder without write permission), PIL's refusal of an image too large to decode,
    Lightning's configuration errors (``--accelerator gpu`` without a GPU) and torch running out of
    device memory. Classes of libraries a command has not imported cannot have been raised, so they
    are looked up only when loaded (``cyclecorr --help`` imports none of them). Anything else is a
    bug and keeps its traceback.
    """
    classes: list[type[BaseException]] = [ValueError, KeyError, OSError]
    pil = sys.modules.get("PIL.Image")
    if pil is not None:
        classes.append(pil.DecompressionBombError)
    lightning = sys.modules.get("lightning.fabric.utilities.exceptions")
    if lightning is not None:
        classes.append(lightning.MisconfigurationException)
    torch = sys.modules.get("torch")
    if torch is not None and hasattr(torch, "OutOfMemoryError"):
        classes.append(torch.OutOfMemoryError)  # a batch or images too large for the device
    return tuple(classes)


def error_line(err: BaseException) -> str:
    """``err`` as one line: an ``OSError`` of the system names its file and the reason."""
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        name = f"{err.filename} -> {err.filename2}" if err.filename2 is not None else str(err.filename)
        text = f"{name}: {err.strerror}"
        if isinstance(err, PermissionError):
            text += " (check its permissions, or choose another path)"
        elif err.errno == errno.ENOSPC:
            text += " (free some space, or choose another path)"
    elif type(err).__name__ == "DecompressionBombError":
        text = f"an image is too large to decode safely ({err})"
    elif type(err).__name__ == "OutOfMemoryError":
        first = (str(err).splitlines() or [""])[0]
        text = (f"out of device memory ({first[:200]}); use a smaller batch (--batch-size), smaller images "
                "(--size) or fewer points, or the CPU")
    else:
        text = str(err) or type(err).__name__
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def _quiet_stdout() -> None:
    """Point stdout at the null device: the reader of a pipe left (``cyclecorr list | head -1``),
    and the interpreter's last flush must not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout without a file descriptor (tests)
        pass


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    try:
        code = int(args._run(args) or 0)
        sys.stdout.flush()  # a closed pipe fails here, inside the handlers below
        return code
    except BrokenPipeError:  # the reader stopped reading: nothing left to say
        _quiet_stdout()
        return 0
    except user_error_classes() as err:  # user errors: one clear line, no traceback
        print(f"cyclecorr {args.command}: error: {error_line(err)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
