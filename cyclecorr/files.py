"""Atomic file writes, with the one temporary-name rule of the package.

No imports of other cyclecorr modules (layer 0, docs/architecture.md).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

# -- atomic writes ------------------------------------------------------------------------------
# The one temporary-name rule: a hidden ``.NAME.tmp`` beside the file. A kill between writing and
# renaming leaves at most that file; ``train`` deletes every ``PARTIAL_GLOB`` in its run folders
# on the next start (``cyclecorr.train.resume.remove_partial_files``).
PARTIAL_GLOB = ".*.tmp"


def partial_path(path: str | os.PathLike) -> Path:
    """The temporary file an atomic write of ``path`` goes through: ``.NAME.tmp`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp")


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Write a file atomically: yields :func:`partial_path` ``(path)`` to write, then renames it
    onto ``path`` (readers see the old file or the whole new one, never half). An exception
    removes the temporary file; a kill leaves it for the next start's cleanup."""
    path = Path(path)
    tmp = partial_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
