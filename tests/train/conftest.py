"""Fixtures of the training tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image


@pytest.fixture(scope="session")
def photo_set(photo_folder, tmp_path_factory) -> Path:
    """Twelve different images: four crops of each of three photos."""
    out = tmp_path_factory.mktemp("photo_set")
    for name in ("astronaut", "coffee", "chelsea"):
        image = np.asarray(Image.open(photo_folder / f"{name}.png").convert("RGB"))
        h, w = image.shape[:2]
        for k, (y, x) in enumerate([(0, 0), (0, w // 4), (h // 4, 0), (h // 4, w // 4)]):
            Image.fromarray(image[y : y + 3 * h // 4, x : x + 3 * w // 4]).save(out / f"{name}-{k}.png")
    return out


