"""Foreground of fixed-camera image sets: background model, masks, background randomisation.

See docs/foreground.md. The numpy/OpenCV parts (``background``, ``masks``) work on ``H, W, 3``
uint8 arrays; ``randomize`` works on ``B, 3, H, W`` torch tensors in [0, 1].
"""

from cyclecorr.foreground.background import camera_report, camera_stability, estimate_background, is_fixed_camera
from cyclecorr.foreground.masks import (
    compute_masks,
    find_user_masks,
    foreground_mask,
    load_user_masks,
    read_mask,
)
from cyclecorr.foreground.randomize import random_textures, randomize_background, shifted_replacements

__all__ = [
    "camera_report",
    "camera_stability",
    "compute_masks",
    "estimate_background",
    "find_user_masks",
    "foreground_mask",
    "is_fixed_camera",
    "load_user_masks",
    "random_textures",
    "randomize_background",
    "read_mask",
    "shifted_replacements",
]
