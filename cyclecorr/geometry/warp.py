"""Numpy 2-D maps on images: an affine map from a similarity (plus shear, aspect and mirror), an
image warped by an affine map, bilinear samples of a map at points.

Pixel convention of ``homography.py`` (``(0, 0)`` the centre of the top-left pixel), which is also
OpenCV's: an image warped with ``M`` puts its pixel ``p`` at ``M p``
(``tests/data/test_collage.py`` checks this against kornia).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np


def similarity_matrix(
    center_src: Sequence[float],
    center_dst: Sequence[float],
    angle: float = 0.0,
    scale: float = 1.0,
    shear: float = 0.0,
    aspect: float = 1.0,
    flip: bool = False,
) -> np.ndarray:
    """``3 x 3`` map that puts crop point ``center_src`` at ``center_dst``.

    Around the source centre it mirrors (``flip``: x -> -x), scales by ``scale * aspect`` in x and
    ``scale / aspect`` in y, shears by ``shear`` degrees and rotates by ``angle`` degrees
    (counter-clockwise on screen, as ``cv2.getRotationMatrix2D``).
    """
    a, s = math.radians(angle), math.radians(shear)
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    sh = np.array([[1.0, math.tan(s)], [0.0, 1.0]])
    st = np.diag([scale * aspect * (-1.0 if flip else 1.0), scale / aspect])
    A = rot @ sh @ st
    M = np.eye(3)
    M[:2, :2] = A
    M[:2, 2] = np.asarray(center_dst, np.float64) - A @ np.asarray(center_src, np.float64)
    return M


def warp_crop(image: np.ndarray, matrix: np.ndarray, size: Sequence[int], prescale_below: float = 0.75) -> np.ndarray:
    """Warp ``image (h, w[, C])`` with the affine ``matrix`` into an ``(H, W[, C])`` canvas.

    Output pixel ``q`` takes the bilinear sample of the image at ``M^-1 q``, zero outside (OpenCV
    ``warpAffine``, pixel centres at integer coordinates). When the map shrinks by more than
    ``prescale_below``, the image is first reduced with area averaging (anti-aliasing) and the
    matrix corrected for that resize, so the geometry is unchanged.
    """
    H, W = int(size[0]), int(size[1])
    matrix = np.asarray(matrix, np.float64)
    if not np.allclose(matrix[2], [0, 0, 1]):
        raise ValueError(f"warp_crop needs an affine matrix (last row 0 0 1), got {matrix[2].tolist()}")
    image = np.ascontiguousarray(image, dtype=np.float32)
    s = math.sqrt(abs(np.linalg.det(matrix[:2, :2])))
    if s < prescale_below:
        h, w = image.shape[:2]
        nw, nh = max(1, round(w * s)), max(1, round(h * s))
        fx, fy = nw / w, nh / h
        # pixel-centre-aware resize map: x' = (x + 0.5) * fx - 0.5
        R = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5], [0.0, 0.0, 1.0]])
        shrunk = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        image = shrunk.reshape(nh, nw, *image.shape[2:])
        matrix = matrix @ np.linalg.inv(R)
    out = cv2.warpAffine(image, matrix[:2], (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(H, W, *image.shape[2:])


def sample_map(values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``values (H, W)`` at ``(N, 2)`` points, 0 outside the image."""
    if len(points) == 0:
        return np.zeros(0, np.float32)
    mx = points[:, 0].astype(np.float32)[None]
    my = points[:, 1].astype(np.float32)[None]
    return cv2.remap(values.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)[0]
