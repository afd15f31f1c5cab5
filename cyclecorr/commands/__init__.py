"""Sub-commands of the ``cyclecorr`` CLI: argument parsing and the glue to the library (arguments
turned into configurations and calls, early checks of paths and options, what is printed); the
computing is done by the library modules they call."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable

# Help text of every argument that takes a model (cyclecorr.models.load_any resolves them). Kept
# here, not imported from cyclecorr.models, so that ``cyclecorr --help`` does not import torch.
MODEL_HELP = "model.safetensors, a training run folder (holding model.safetensors), or a training .ckpt"


def registered(names: Callable[[], Iterable[str]], what: str) -> Callable[[str], str]:
    """An argparse ``type`` that accepts the names ``names()`` returns when the value is parsed.

    Not ``choices``: argparse reads those whenever it formats the help, which would import the
    registry (and torch) for every ``--help``, while ``names`` is called only when the option is
    given. A name registered after the command was written is accepted; an unknown one is one
    error line that lists the registered names.
    """

    def check(value: str) -> str:
        known = tuple(names())
        if value not in known:
            raise argparse.ArgumentTypeError(f"unknown {what} {value!r}; registered: {', '.join(known)}")
        return value

    check.__name__ = what  # argparse names the type in its own messages
    return check


def number(kind: type = float, low: float | None = None, high: float | None = None, low_open: bool = False,
           high_open: bool = False) -> Callable[[str], float]:
    """An argparse ``type``: a finite number of ``kind`` (``int`` or ``float``) in the interval
    (``cyclecorr.checks.in_range``, the range check of the configs too). NaN, infinities and values
    outside are one error line naming the option, the value and the range."""

    def parse(text: str) -> float:
        from cyclecorr.checks import check_range

        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'a whole number' if kind is int else 'a number'}, got {text!r}") from None
        try:
            return check_range(value, "", low, high, low_open, high_open)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    parse.__name__ = kind.__name__
    return parse


def check_device(name: str, option: str = "--device") -> str:
    """``name`` when torch knows the device and this machine has it; else ``ValueError`` naming
    ``option`` and what to use (``--device bogus``, ``--device cuda`` without CUDA)."""
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, ValueError, TypeError):
        raise ValueError(f"{option} {name}: not a device; use cpu, cuda, cuda:N or mps") from None
    available = {"cpu": lambda: True, "cuda": torch.cuda.is_available,
                 "mps": lambda: getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()}
    if device.type not in available or not available[device.type]():
        raise ValueError(f"{option} {name}: this machine has no {device.type} device that torch can use; "
                         "use --device cpu")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"{option} {name}: this machine has {torch.cuda.device_count()} CUDA device(s) "
                         f"(cuda:0 to cuda:{torch.cuda.device_count() - 1})")
    return name
