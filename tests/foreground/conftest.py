"""Synthetic fixed-camera and moving-camera sets built from real photos (scikit-image)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage import data as skdata

from cyclecorr.foreground.synthetic import moving_camera_sequence, pasted_object_sequence


def _photo(name: str, size=(320, 240)) -> np.ndarray:
    return cv2.resize(getattr(skdata, name)(), size, interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="session")
def static_photo() -> np.ndarray:
    return _photo("coffee")


@pytest.fixture(scope="session")
def fixed_sequence(static_photo):
    """20 frames: a static photo with two moving, rotating cat crops, sensor noise and exposure jitter.

    Returns (frames F,H,W,3 uint8, true masks F,H,W bool, clean background H,W,3 uint8).
    """
    cat = skdata.chelsea()
    objects = [cv2.resize(cat[40:260, 90:360], (64, 52)), cv2.resize(cat[0:200, 150:451], (48, 32))]
    frames, masks, _ = pasted_object_sequence(static_photo, objects, num_frames=20, seed=3)
    rng = np.random.default_rng(0)
    gain = rng.uniform(0.97, 1.03, (len(frames), 1, 1, 1))
    noisy = frames.astype(np.float32) * gain + rng.normal(0.0, 2.0, frames.shape)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8), masks, static_photo


@pytest.fixture(scope="session")
def moving_sequence():
    """The same kind of photo seen by a camera that translates, rotates and zooms."""
    frames, _ = moving_camera_sequence(_photo("astronaut", (400, 400)), num_frames=20, seed=1)
    return frames
