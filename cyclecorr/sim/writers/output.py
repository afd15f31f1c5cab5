"""What every simulator writer shares: the progress bar, the object assets, PNG and 16-bit mask
files, contact sheets."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
from PIL import Image

from cyclecorr.data.images import tile_images
from cyclecorr.sim.assets import ObjectAsset, builtin_assets


def progress_bar(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), disable=not enabled
    )


def object_assets(assets: list[ObjectAsset] | None) -> list[ObjectAsset]:
    assets = builtin_assets() if assets is None else assets
    if not assets:
        raise ValueError("no object assets: install pybullet (pybullet_data) or pass --objects DIR")
    return assets


def save_png(path: Path, image: np.ndarray) -> None:
    Image.fromarray(image).save(path, compress_level=6)


def save_mask(path: Path, instance: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), instance.astype(np.uint16)):
        raise OSError(f"{path}: cannot write mask image")


def contact_sheet(images: Iterable[np.ndarray], path: str | Path, cols: int = 4, max_images: int = 16) -> Path:
    """Tile up to ``max_images`` RGB images ``(H, W, 3)`` uint8 (same size) into one PNG."""
    sheet = tile_images(list(images)[:max_images], cols, gap=2)
    path = Path(path)
    save_png(path, sheet)
    return path
