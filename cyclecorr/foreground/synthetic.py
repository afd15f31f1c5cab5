"""Synthetic image sets with known foreground, built from real photos.

* :func:`pasted_object_sequence`: the fixed-camera regime (docs/method.md, Pitfalls), one static background photo
  with object crops pasted at random positions, rotations and scales; returns the true masks and
  the ``3 x 3`` maps from object-crop pixels to frame pixels (so object keypoints are known).
* :func:`moving_camera_sequence`: one photo seen by a moving camera (random similarity warps),
  the negative case for fixed-camera detection.

Maps follow docs/conventions.md: pixel centres at integer coordinates, ``[x', y', 1]^T = M [x, y, 1]^T``.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from cyclecorr.foreground.io import to_uint8_rgb


def _similarity(angle_deg: float, scale: float, centre_from: tuple[float, float],
                centre_to: tuple[float, float]) -> np.ndarray:
    """3x3 map rotating by ``angle_deg`` and scaling by ``scale`` about ``centre_from``, moved to ``centre_to``."""
    a = np.deg2rad(angle_deg)
    c, s = scale * np.cos(a), scale * np.sin(a)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t_from = np.array([[1.0, 0.0, -centre_from[0]], [0.0, 1.0, -centre_from[1]], [0.0, 0.0, 1.0]])
    t_to = np.array([[1.0, 0.0, centre_to[0]], [0.0, 1.0, centre_to[1]], [0.0, 0.0, 1.0]])
    return t_to @ rot @ t_from


def pasted_object_sequence(background: np.ndarray, objects: Sequence[np.ndarray], num_frames: int = 20,
                           object_masks: Sequence[np.ndarray] | None = None,
                           scale_range: tuple[float, float] = (0.8, 1.2), seed: int = 0,
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A fixed camera over a static photo with object crops re-arranged in every frame.

    Args:
        background: ``H, W, 3`` photo (the static scene).
        objects: ``K`` object crops ``h_k, w_k, 3``.
        num_frames: number of frames ``F``.
        object_masks: optional ``h_k, w_k`` bool masks of the crops; default an ellipse filling each crop.
        scale_range: random scale of each pasted object.
        seed: random seed.

    Returns:
        frames ``F, H, W, 3`` uint8, masks ``F, H, W`` bool (union over objects, later objects on
        top), maps ``F, K, 3, 3`` float64 from object-crop pixels to frame pixels.
    """
    rng = np.random.default_rng(seed)
    bg = to_uint8_rgb(background, "background")
    H, W = bg.shape[:2]
    objs = [to_uint8_rgb(o, f"object {k}") for k, o in enumerate(objects)]
    if object_masks is None:
        object_masks = []
        for o in objs:
            m = np.zeros(o.shape[:2], np.uint8)
            h, w = o.shape[:2]
            cv2.ellipse(m, (w // 2, h // 2), (w // 2 - 1, h // 2 - 1), 0, 0, 360, 1, -1)
            object_masks.append(m > 0)
    frames = np.empty((num_frames, H, W, 3), np.uint8)
    masks = np.zeros((num_frames, H, W), bool)
    maps = np.empty((num_frames, len(objs), 3, 3))
    for f in range(num_frames):
        frame = bg.copy()
        for k, (obj, om) in enumerate(zip(objs, object_masks)):
            h, w = obj.shape[:2]
            scale = rng.uniform(*scale_range)
            radius = 0.5 * scale * np.hypot(h, w)  # keep the whole object inside the frame
            cx = rng.uniform(radius, W - 1 - radius) if W - 1 > 2 * radius else (W - 1) / 2
            cy = rng.uniform(radius, H - 1 - radius) if H - 1 > 2 * radius else (H - 1) / 2
            M = _similarity(rng.uniform(0.0, 360.0), scale, ((w - 1) / 2, (h - 1) / 2), (cx, cy))
            warped = cv2.warpAffine(obj, M[:2], (W, H), flags=cv2.INTER_LINEAR)
            wmask = cv2.warpAffine(om.astype(np.float32), M[:2], (W, H), flags=cv2.INTER_LINEAR) > 0.5
            frame[wmask] = warped[wmask]
            masks[f] |= wmask
            maps[f, k] = M
        frames[f] = frame
    return frames, masks, maps


def moving_camera_sequence(image: np.ndarray, num_frames: int = 20, out_fraction: float = 0.7,
                           max_shift: float = 0.1, max_angle: float = 10.0,
                           zoom_range: tuple[float, float] = (0.9, 1.15), seed: int = 0,
                           ) -> tuple[np.ndarray, np.ndarray]:
    """One photo seen by a camera that translates, rotates and zooms between frames.

    Each frame is a central window (``out_fraction`` of the photo's size) of the photo under a
    random similarity: shift up to ``max_shift`` of the window size, rotation up to ``max_angle``
    degrees, zoom in ``zoom_range``; the window stays inside the photo for the defaults.

    Returns:
        frames ``F, h, w, 3`` uint8 and maps ``F, 3, 3`` from photo pixels to frame pixels.
    """
    rng = np.random.default_rng(seed)
    img = to_uint8_rgb(image, "image")
    H, W = img.shape[:2]
    h, w = int(round(H * out_fraction)), int(round(W * out_fraction))
    frames = np.empty((num_frames, h, w, 3), np.uint8)
    maps = np.empty((num_frames, 3, 3))
    for f in range(num_frames):
        shift = rng.uniform(-max_shift, max_shift, 2) * (w, h)
        M = _similarity(rng.uniform(-max_angle, max_angle), rng.uniform(*zoom_range),
                        ((W - 1) / 2 + shift[0], (H - 1) / 2 + shift[1]), ((w - 1) / 2, (h - 1) / 2))
        frames[f] = cv2.warpAffine(img, M[:2], (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        maps[f] = M
    return frames, maps
