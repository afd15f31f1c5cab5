"""Sub-commands of the ``cyclecorr`` CLI (argument parsing only)."""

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
