"""Early checks of arguments, before any work: numbers in a range, tensor shapes, output paths.

No imports of other cyclecorr modules (layer 0, docs/architecture.md).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any


def in_range(value: Any, low: float | None = None, high: float | None = None, low_open: bool = False,
             high_open: bool = False) -> bool:
    """Whether ``value`` is a finite number (not a bool, not NaN or infinite) in the interval from
    ``low`` to ``high`` (``None``: unbounded; ``*_open``: the bound itself excluded)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    if isinstance(value, float) and not math.isfinite(value):  # ints are finite (and may not fit a float)
        return False
    return not ((low is not None and (value <= low if low_open else value < low))
                or (high is not None and (value >= high if high_open else value > high)))


def range_text(low: float | None = None, high: float | None = None, low_open: bool = False,
               high_open: bool = False) -> str:
    """The interval of :func:`in_range` in words: ``">= 1"``, ``"in (0, 1]"``."""
    if high is None and low is None:
        return ""
    if high is None:
        return f"{'>' if low_open else '>='} {low}"
    if low is None:
        return f"{'<' if high_open else '<='} {high}"
    return f"in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"


def check_range(value: Any, name: str = "", low: float | None = None, high: float | None = None,
                low_open: bool = False, high_open: bool = False) -> Any:
    """``value`` when it is a finite number in the interval (:func:`in_range`); else ``ValueError``
    naming ``name`` (when given), the value and the range. The range check of the commands' options
    (``cyclecorr.commands.number``); the configs' ``RANGE_RULES`` test with :func:`in_range` too."""
    if not in_range(value, low, high, low_open, high_open):
        text = range_text(low, high, low_open, high_open)
        prefix = f"{name}: " if name else ""
        raise ValueError(f"{prefix}{value!r} is out of range; must be a finite number{' ' + text if text else ''}")
    return value

def check_shape(name: str, tensor: Any, shape: tuple) -> None:
    """Check ``tensor.shape`` against ``shape``, where ``None`` entries match any size.

    Raises ``ValueError`` naming the argument, the expected and the actual shape.
    """
    actual = tuple(getattr(tensor, "shape", ()))
    ok = len(actual) == len(shape) and all(e is None or e == a for e, a in zip(shape, actual))
    if not ok:
        expected = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ")"
        raise ValueError(f"{name}: expected shape {expected}, got {tuple(actual)}")


def check_output_dir(path: str | os.PathLike, what: str = "output folder") -> Path:
    """Make sure ``path`` can be (or is) a writable folder, before any work is done.

    Creates it (and its parents) when needed and writes a probe file. Raises ``ValueError`` when
    ``path`` is an existing file, lies below a file, or cannot be written, naming ``what``.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"the {what} {path} is an existing file, not a folder: choose another path")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"the {what} {path} cannot be created: {parent} is a file, not a folder")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".cyclecorr-write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"cannot write the {what} {path}: {err.strerror or err}") from None
    return path


def check_output_file(path: str | os.PathLike, what: str = "output file") -> Path:
    """Like :func:`check_output_dir` for a file: ``path`` must not be a folder, its folder must be
    writable (created when needed)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"the {what} {path} is an existing folder, not a file: choose a file name")
    check_output_dir(path.parent if str(path.parent) else Path("."), f"folder of the {what}")
    return path
