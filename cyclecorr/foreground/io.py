"""Reading images as ``uint8`` RGB arrays for the foreground tools.

Reads through the project's one image reader (``cyclecorr.data.images``: EXIF orientation, 16 bit,
clear errors, ``ImageReadError``); ``foreground`` sits above ``data`` in the layer order
(``docs/architecture.md``). Nothing here decodes a file itself.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from cyclecorr.data.images import (
    IMAGE_EXTENSIONS,
    find_images,
    image_to_uint8,
    load_image,
    read_image_size,
    to_rgb_channels,
)

IMAGE_SUFFIXES = IMAGE_EXTENSIONS


def to_uint8_rgb(image: np.ndarray, name: str = "image") -> np.ndarray:
    """An ``H, W`` / ``H, W, 1`` / ``H, W, 3`` / ``H, W, 4`` array (or a ``C, H, W`` tensor) as
    ``H, W, 3`` uint8, by the one value rule (``data.images.image_to_uint8``: uint8 as is, uint16
    / 257, bool 0 / 255, float in [0, 1] times 255); grey is repeated, alpha dropped."""
    arr = image
    if hasattr(image, "detach"):  # a torch tensor C,H,W in [0, 1]
        arr = image.detach().cpu().numpy()
        if arr.ndim == 3 and arr.shape[0] in (1, 3):
            arr = np.moveaxis(arr, 0, -1)
    return np.ascontiguousarray(image_to_uint8(to_rgb_channels(arr, name), name))


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an image file as ``H, W, 3`` uint8 RGB (``data.images.load_image``); ``ImageReadError``
    (a ``ValueError``) naming the file when unreadable."""
    path = Path(path)
    return to_uint8_rgb(load_image(path), str(path))


def list_images(folder: str | Path) -> list[Path]:
    """Image files in ``folder`` (recursively), sorted; ``FileNotFoundError`` when none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a folder")
    paths = [Path(p) for p in find_images(folder)]
    if not paths:
        raise FileNotFoundError(f"{folder}: no images found")
    return paths


def iter_rgb(images: Iterable[str | Path | np.ndarray]) -> Iterable[np.ndarray]:
    """Yield ``H, W, 3`` uint8 arrays from paths or arrays."""
    for i, item in enumerate(images):
        if isinstance(item, (str, Path)):
            yield read_rgb(item)
        else:
            yield to_uint8_rgb(item, f"image {i}")


def image_size(item: str | Path | np.ndarray) -> tuple[int, int]:
    """``(height, width)`` of an image file from its header (no decoding; EXIF rotation applied,
    as :func:`read_rgb` applies it), or of an array."""
    if not isinstance(item, (str, Path)):
        arr = np.asarray(item)
        if hasattr(item, "detach") and arr.ndim == 3 and arr.shape[0] in (1, 3):  # C, H, W tensor
            return int(arr.shape[1]), int(arr.shape[2])
        return int(arr.shape[0]), int(arr.shape[1])
    return read_image_size(item)


def size_label(hw: tuple[int, int]) -> str:
    """``(height, width)`` -> ``"WxH"``."""
    return f"{int(hw[1])}x{int(hw[0])}"


def _area(label: str) -> int:
    try:
        w, h = label.split("x")
        return int(w) * int(h)
    except ValueError:
        return 0


def format_sizes(counts: dict[str, int]) -> str:
    """``"240x180 (12 frames), 120x90 (5 frames)"`` from ``{"WxH": count}``, most common first."""
    ordered = sorted(counts.items(), key=lambda kv: (-kv[1], -_area(kv[0])))
    return ", ".join(f"{label} ({n} frame{'s' if n != 1 else ''})" for label, n in ordered)


def main_size(counts: dict[str, int]) -> str:
    """The most common size label; ties go to the larger image."""
    return max(counts, key=lambda s: (counts[s], _area(s)))
