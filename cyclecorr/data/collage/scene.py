"""One collage scene: crops pasted over a background (:func:`compose`) and the record of an item
(:class:`Collage`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cyclecorr.data.collage.sources import ObjectCrop
from cyclecorr.geometry.homography import transform_points_np
from cyclecorr.geometry.warp import warp_crop


def compose(
    background: np.ndarray, layers: Sequence[tuple[ObjectCrop, np.ndarray]]
) -> tuple[np.ndarray, np.ndarray]:
    """Paste crops over a background, first layer at the bottom.

    Each crop is warped with premultiplied alpha (only mask pixels contribute colour, so nothing
    of the crop's surroundings bleeds into the edges): ``out = warp(c * m) + (1 - warp(m)) * out``.

    Args:
        background: ``(H, W, 3)`` float32 in ``[0, 1]``.
        layers: ``(crop, 3 x 3 matrix)`` from bottom to top.

    Returns:
        ``image (H, W, 3)`` float32 and ``visibility (L, H, W)`` float32: the weight of layer ``l``
        in each output pixel (its warped mask times one minus the masks of all later layers).
    """
    H, W = background.shape[:2]
    out = np.array(background, dtype=np.float32, copy=True)
    vis = np.zeros((len(layers), H, W), np.float32)
    for j, (crop, matrix) in enumerate(layers):
        h, w = crop.mask.shape
        # warp only into the window the crop can reach (its corners, plus a pixel for bilinear support)
        corners = transform_points_np(matrix, np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]]))
        x0, y0 = (max(int(math.floor(v)) - 1, 0) for v in corners.min(0))
        x1, y1 = min(int(math.ceil(corners[:, 0].max())) + 2, W), min(int(math.ceil(corners[:, 1].max())) + 2, H)
        if x0 >= x1 or y0 >= y1:
            continue  # entirely outside the image
        shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        m = crop.mask.astype(np.float32)
        rgba = np.concatenate([crop.image.astype(np.float32) * (m / 255.0)[..., None], m[..., None]], axis=2)
        warped = warp_crop(rgba, shift @ np.asarray(matrix, np.float64), (y1 - y0, x1 - x0))
        alpha = np.clip(warped[..., 3], 0.0, 1.0)
        window = out[y0:y1, x0:x1]
        out[y0:y1, x0:x1] = warped[..., :3] + (1.0 - alpha)[..., None] * window
        vis[:j, y0:y1, x0:x1] *= 1.0 - alpha
        vis[j, y0:y1, x0:x1] = alpha
    return np.clip(out, 0.0, 1.0), vis


@dataclass
class Collage:
    """Everything about one collage pair (for tests, figures and debugging).

    Attributes:
        image_a, image_b: ``(H, W, 3)`` float32.
        visibility_a, visibility_b: ``(L, H, W)`` weight of each layer (see :func:`compose`).
        layers_a, layers_b: ``(crop index, matrix, is_object)`` per layer, bottom first.
        objects: the ``K`` crop indices; ``matrices_a``, ``matrices_b``: ``(K, 3, 3)`` their maps.
        source_points: ``(M, 2)`` candidate points in crop pixels, ``source_object``: ``(M,)``
            index into ``objects``; ``points_a``, ``points_b``: ``(M, 2)`` their images;
            ``visible_a``, ``visible_b``: ``(M,)`` bool.
        objects_b: the crops scene B pastes (``objects``, or other views of them with
            ``cross_view``); ``crop_points_b``: ``(M, 2)`` the source points in those crops.
    """

    image_a: np.ndarray
    image_b: np.ndarray
    visibility_a: np.ndarray
    visibility_b: np.ndarray
    layers_a: list[tuple[int, np.ndarray, bool]]
    layers_b: list[tuple[int, np.ndarray, bool]]
    objects: list[int]
    matrices_a: np.ndarray
    matrices_b: np.ndarray
    source_points: np.ndarray
    source_object: np.ndarray
    points_a: np.ndarray
    points_b: np.ndarray
    visible_a: np.ndarray
    visible_b: np.ndarray
    objects_b: list[int] = field(default_factory=list)
    crop_points_b: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        return self.visible_a & self.visible_b

    def foreground(self, scene: str) -> np.ndarray:
        """``(H, W)`` union of everything pasted in scene ``"a"`` or ``"b"``."""
        vis = self.visibility_a if scene == "a" else self.visibility_b
        return np.clip(vis.sum(0), 0.0, 1.0) if len(vis) else np.zeros(vis.shape[1:], np.float32)
