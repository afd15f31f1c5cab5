"""Shared test fixtures: devices and dtypes to parametrise over, and small real photos."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

torch.set_num_threads(min(2, os.cpu_count() or 1))

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64])
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture(scope="session")
def photo_folder(tmp_path_factory) -> Path:
    """A folder of real photos (those scikit-image ships), resized to 320 pixels wide."""
    from PIL import Image
    from skimage import data as skdata

    out = tmp_path_factory.mktemp("photos")
    names = ["astronaut", "coffee", "chelsea", "rocket", "motorcycle_left", "motorcycle_right", "hubble_deep_field"]
    for name in names:
        try:
            img = getattr(skdata, name)()
        except Exception:  # some images need optional downloads; skip those
            continue
        if img.ndim == 2:
            img = np.stack([img] * 3, -1)
        pil = Image.fromarray(img[..., :3])
        pil = pil.resize((320, round(320 * pil.height / pil.width)))
        pil.save(out / f"{name}.png")
    return out


def shared_data(*parts: str) -> Path:
    """Path inside ``../shared/data``; skips the calling test when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} not available")
    return path
