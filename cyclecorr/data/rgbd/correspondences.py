"""Ground-truth correspondences of an RGB-D frame pair by depth reprojection (occlusion test against
the target depth, optional photometric test), and the map of points to a resized image."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from cyclecorr.data.rgbd.folder import RGBDFolder
from cyclecorr.geometry.reproject import reproject_points


def photometric_error(
    color_a: np.ndarray, color_b: np.ndarray, points_a: np.ndarray, points_b: np.ndarray, blur_sigma: float = 1.0
) -> np.ndarray:
    """Colour disagreement of correspondences: mean absolute RGB difference in ``[0, 1]``.

    Both images are smoothed with a Gaussian of ``blur_sigma`` pixels first so a one-pixel
    misalignment on texture does not count as a mismatch, then sampled bilinearly.

    Args:
        color_a, color_b: ``(H, W, 3)`` float32 images in ``[0, 1]``.
        points_a, points_b: ``(N, 2)`` pixel coordinates.

    Returns:
        ``(N,)`` float32 errors.
    """
    if len(points_a) == 0:
        return np.zeros(0, np.float32)

    def sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
        if blur_sigma > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_sigma)
        map_x = points[:, 0].astype(np.float32)[None]
        map_y = points[:, 1].astype(np.float32)[None]
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]

    return np.abs(sample(color_a, points_a) - sample(color_b, points_b)).mean(-1)


def pair_correspondences(
    folder: RGBDFolder,
    source: int,
    target: int,
    num_points: int,
    rng: np.random.Generator,
    depth_source: np.ndarray | None = None,
    depth_target: np.ndarray | None = None,
    occlusion_tolerance: float = 0.02,
    occlusion_relative: float = 0.02,
    photometric_threshold: float | None = None,
    colors: tuple[np.ndarray, np.ndarray] | None = None,
    oversample: int = 4,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Ground-truth correspondences from frame ``source`` to frame ``target``.

    Query points are pixel centres drawn at random (``rng``) among the source pixels with a valid
    depth; ``oversample * num_points`` candidates are reprojected and the first ``num_points``
    that pass every test are kept (fewer when not enough pass).

    Args:
        folder: the frame folder.
        source, target: frame numbers.
        num_points: wanted number of correspondences.
        rng: random generator for the query points.
        depth_source, depth_target: depth maps when the caller has them already (else read).
        occlusion_tolerance, occlusion_relative: see ``reproject_points``.
        photometric_threshold: drop correspondences whose ``photometric_error`` is above this
            (``None``: no photometric test).
        colors: ``(color_source, color_target)`` when the caller has them (else read when needed).
        oversample: candidates per wanted point.

    Returns:
        ``points_source (n, 2)``, ``points_target (n, 2)`` float64 (``n <= num_points``) and counts
        ``{"candidates", "geometric", "photometric"}``: candidates drawn, those passing the
        geometric tests, those passing the photometric test as well.

    Raises:
        RGBDFrameError: a depth or colour file of the pair is unusable.
    """
    depth_a = folder.depth(source) if depth_source is None else depth_source
    depth_b = folder.depth(target) if depth_target is None else depth_target
    valid_pixels = np.flatnonzero(depth_a > 0)
    count = min(len(valid_pixels), max(1, oversample) * num_points)
    picked = rng.choice(valid_pixels, size=count, replace=False) if count else valid_pixels[:0]
    H, W = depth_a.shape
    points_a = np.stack([picked % W, picked // W], -1).astype(np.float64)

    def batch(array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float64))[None]

    points_b, valid = reproject_points(
        batch(points_a),
        batch(depth_a),
        batch(folder.K),
        batch(folder.pose(source)),
        batch(folder.K),
        batch(folder.pose(target)),
        depth_b=batch(depth_b),
        occlusion_tolerance=occlusion_tolerance,
        occlusion_relative=occlusion_relative,
    )
    keep = valid[0].numpy()
    points_a, points_b = points_a[keep], points_b[0].numpy()[keep]
    stats = {"candidates": int(count), "geometric": int(keep.sum())}
    if photometric_threshold is not None and len(points_a):
        color_a, color_b = colors if colors is not None else (folder.color(source), folder.color(target))
        ok = photometric_error(color_a, color_b, points_a, points_b) <= photometric_threshold
        points_a, points_b = points_a[ok], points_b[ok]
    stats["photometric"] = len(points_a)
    return points_a[:num_points], points_b[:num_points], stats


def scale_points(points: torch.Tensor | np.ndarray, size_from: tuple[int, int], size_to: tuple[int, int]):
    """Map ``(x, y)`` pixels of an ``(H, W)`` image to a resized ``(H', W')`` one.

    Pixel centres sit at integer coordinates, so the image spans ``[-0.5, W - 0.5]`` and the map is
    ``x' = (x + 0.5) * W' / W - 0.5`` (same for ``y``), not ``x * W' / W``.
    """
    (h0, w0), (h1, w1) = size_from, size_to
    scale = points.new_tensor([w1 / w0, h1 / h0]) if isinstance(points, torch.Tensor) else np.array([w1 / w0, h1 / h0])
    return (points + 0.5) * scale - 0.5
