"""3x3 homogeneous maps on pixel coordinates (conventions in ``docs/conventions.md``).

A map ``M`` sends a point ``(x, y)`` of one image to ``M @ [x, y, 1]^T`` (divided by its third
coordinate) in another; ``(0, 0)`` is the centre of the top-left pixel in both images.

The one place for applying such maps and for the "inside the image" rule: each function has a
torch and a numpy twin side by side (``transform_points`` / ``transform_points_np``,
``inside_image`` / ``inside_image_np``) with the same behaviour, and :func:`scale_matrix` returns
numpy with ``dtype=np.float64``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from cyclecorr.checks import check_shape

W_EPS = 1e-8
"""``|w| <= W_EPS``: the point maps to infinity (the line at infinity of the target image)."""


def transform_points(
    matrix: torch.Tensor, points: torch.Tensor, *, drop_negative_w: bool = False
) -> torch.Tensor:
    """Apply homogeneous ``3 x 3`` maps to 2D points (torch twin of :func:`transform_points_np`).

    Args:
        matrix: ``(B, 3, 3)`` (or ``(3, 3)``, applied to every batch element).
        points: ``(B, N, 2)`` points ``(x, y)`` in pixels.
        drop_negative_w: also return NaN where ``w < 0`` (a camera-plane homography: the point is
            behind the camera). A pure 2-D warp keeps them (they are real correspondences there).

    Returns:
        ``(B, N, 2)`` mapped points, in the dtype of ``points``. A point whose homogeneous
        coordinate is ~0 (``|w| <= W_EPS``, it maps to infinity) comes back as ``NaN`` (never
        as a huge finite number or a division error), so :func:`inside_image` rejects it.
        Gradients stay finite for the other points.
    """
    check_shape("points", points, (None, None, 2))
    if matrix.ndim == 2:
        matrix = matrix.unsqueeze(0)
    check_shape("matrix", matrix, (None, 3, 3))
    if matrix.shape[0] == 1 and points.shape[0] > 1:
        matrix = matrix.expand(points.shape[0], 3, 3)
    if matrix.shape[0] != points.shape[0]:
        raise ValueError(f"matrix batch {matrix.shape[0]} does not match points batch {points.shape[0]}")
    matrix = matrix.to(points.dtype)
    xy = points @ matrix[:, :2, :2].transpose(1, 2) + matrix[:, None, :2, 2]
    w = (points @ matrix[:, 2:3, :2].transpose(1, 2)).squeeze(-1) + matrix[:, None, 2, 2]
    ok = w.abs() > W_EPS
    if drop_negative_w:
        ok = ok & (w > 0)
    safe = torch.where(ok, w, torch.ones_like(w))
    return torch.where(ok[..., None], xy / safe[..., None], torch.full_like(xy, float("nan")))


def transform_points_np(matrix: np.ndarray, points: np.ndarray, *, drop_negative_w: bool = False) -> np.ndarray:
    """Apply one ``3 x 3`` map to ``(N, 2)`` points (numpy twin of :func:`transform_points`).

    Same rule: ``|w| <= W_EPS`` gives ``NaN``, and so does ``w < 0`` with ``drop_negative_w``.
    Returns ``(N, 2)`` float64.
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if matrix.shape != (3, 3):
        raise ValueError(f"matrix: expected shape (3, 3), got {matrix.shape}")
    xy = points @ matrix[:2, :2].T + matrix[:2, 2]
    w = points @ matrix[2, :2] + matrix[2, 2]
    ok = np.abs(w) > W_EPS
    if drop_negative_w:
        ok &= w > 0
    out = np.full_like(xy, np.nan)
    out[ok] = xy[ok] / w[ok, None]
    return out


def inside_image(points: torch.Tensor, size: Sequence[int], margin: float = 0.0) -> torch.Tensor:
    """Whether points lie inside an image of ``size = (H, W)`` (torch twin of :func:`inside_image_np`).

    The one rule (``docs/conventions.md``): pixel centres are at integers, so the image covers the
    **closed** rectangle ``-0.5 <= x <= W - 0.5``, ``-0.5 <= y <= H - 0.5``. A point is inside when
    it is at least ``margin`` pixels away from that border (both bounds inclusive), so
    ``margin=0.5`` keeps points between the outermost pixel centres (where bilinear sampling needs
    no padding) and a negative margin allows slack.

    Args:
        points: ``(..., 2)`` points ``(x, y)``, e.g. ``(B, N, 2)`` or ``(N, 2)``.
        size: ``(H, W)``.
        margin: distance to keep from the border, in pixels.

    Returns:
        ``(...)`` bool (``(B, N)`` or ``(N,)``); ``False`` for non-finite points.
    """
    if points.shape[-1] != 2:
        raise ValueError(f"points: expected last axis of size 2 (x, y), got shape {tuple(points.shape)}")
    height, width = int(size[0]), int(size[1])
    x, y = points[..., 0], points[..., 1]
    lo = -0.5 + margin
    return (
        torch.isfinite(points).all(-1)
        & (x >= lo)
        & (y >= lo)
        & (x <= width - 0.5 - margin)
        & (y <= height - 0.5 - margin)
    )


def inside_image_np(points: np.ndarray, size: Sequence[int], margin: float = 0.0) -> np.ndarray:
    """Numpy twin of :func:`inside_image` (same rule): ``(..., 2)`` points -> ``(...)`` bool."""
    points = np.asarray(points)
    if points.shape[-1] != 2:
        raise ValueError(f"points: expected last axis of size 2 (x, y), got shape {points.shape}")
    height, width = int(size[0]), int(size[1])
    x, y = points[..., 0], points[..., 1]
    lo = -0.5 + margin
    with np.errstate(invalid="ignore"):
        return (
            np.isfinite(points).all(-1)
            & (x >= lo)
            & (y >= lo)
            & (x <= width - 0.5 - margin)
            & (y <= height - 0.5 - margin)
        )


def scale_matrix(
    sx: float | torch.Tensor,
    sy: float | torch.Tensor,
    device: torch.device | str | None = None,
    dtype: torch.dtype | type | np.dtype = torch.float32,
) -> torch.Tensor | np.ndarray:
    """The map of a resize by factors ``sx, sy`` (``W' / W``, ``H' / H``), pixel-centre aware.

    Resizing keeps pixel *edges* aligned: ``x -> (x + 0.5) * sx - 0.5`` (and the same for ``y``).
    This is what ``cv2.resize``, ``F.interpolate(align_corners=False)`` and PIL do.

    Args:
        sx, sy: floats (returns ``(3, 3)``) or ``(B,)`` tensors (returns ``(B, 3, 3)``).
        dtype: a torch dtype (returns a tensor) or a numpy dtype such as ``np.float64`` (returns
            a numpy array: the one scale map for numpy code too).

    Returns:
        The ``3 x 3`` map(s) from the original to the resized image's pixels.
    """
    if not isinstance(dtype, torch.dtype):
        return scale_matrix(sx, sy, device="cpu", dtype=torch.float64).numpy().astype(dtype)
    batched = isinstance(sx, torch.Tensor) and sx.ndim > 0 or isinstance(sy, torch.Tensor) and sy.ndim > 0
    ref = sx if isinstance(sx, torch.Tensor) else sy if isinstance(sy, torch.Tensor) else None
    if ref is not None:
        device = ref.device if device is None else device
        dtype = ref.dtype if ref.is_floating_point() else dtype
    sx = torch.as_tensor(sx, device=device, dtype=dtype).reshape(-1)
    sy = torch.as_tensor(sy, device=device, dtype=dtype).reshape(-1)
    sx, sy = torch.broadcast_tensors(sx, sy)
    out = torch.zeros(sx.shape[0], 3, 3, device=device, dtype=dtype)
    out[:, 0, 0] = sx
    out[:, 1, 1] = sy
    out[:, 0, 2] = 0.5 * sx - 0.5
    out[:, 1, 2] = 0.5 * sy - 0.5
    out[:, 2, 2] = 1.0
    return out if batched else out[0]


def resize_scale_matrix(size_from: Sequence[int], size_to: Sequence[int], **kwargs) -> torch.Tensor:
    """``scale_matrix`` for resizing an image of ``size_from = (H, W)`` to ``size_to = (H', W')``."""
    return scale_matrix(size_to[1] / size_from[1], size_to[0] / size_from[0], **kwargs)


def resize_homography(
    homography: torch.Tensor,
    size_from_1: Sequence[int],
    size_to_1: Sequence[int],
    size_from_k: Sequence[int],
    size_to_k: Sequence[int],
) -> torch.Tensor:
    """Re-express a map between two images after both are resized.

    ``homography`` maps pixels of image 1 (size ``size_from_1 = (H, W)``) to pixels of image k
    (size ``size_from_k``). After resizing image 1 to ``size_to_1`` and image k to ``size_to_k``
    the map becomes ``H' = S_k @ H @ S_1^-1``, with ``S`` the pixel-centre aware resize maps of
    :func:`scale_matrix`.

    Args:
        homography: ``(3, 3)`` or ``(B, 3, 3)``.

    Returns:
        The map between the resized images, same shape and dtype as ``homography``.
    """
    if homography.shape[-2:] != (3, 3):
        raise ValueError(f"homography: expected (..., 3, 3), got {tuple(homography.shape)}")
    kw = dict(device=homography.device, dtype=homography.dtype)
    s1 = resize_scale_matrix(size_from_1, size_to_1, **kw)
    sk = resize_scale_matrix(size_from_k, size_to_k, **kw)
    return sk @ homography @ torch.linalg.inv(s1)
