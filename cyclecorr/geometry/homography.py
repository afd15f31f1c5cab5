"""3x3 homogeneous maps on pixel coordinates (conventions in ``docs/conventions.md``).

A map ``M`` sends a point ``(x, y)`` of one image to ``M @ [x, y, 1]^T`` (divided by its third
coordinate) in another; ``(0, 0)`` is the centre of the top-left pixel in both images.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from kornia.geometry.linalg import transform_points as _kornia_transform_points

from cyclecorr.utils import check_shape


def transform_points(matrix: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply homogeneous ``3 x 3`` maps to 2D points.

    Args:
        matrix: ``(B, 3, 3)`` (or ``(3, 3)``, applied to every batch element).
        points: ``(B, N, 2)`` points ``(x, y)`` in pixels.

    Returns:
        ``(B, N, 2)`` mapped points, in the dtype of ``points``. A point whose homogeneous
        coordinate is ~0 (``|w| <= 1e-8``, it maps to infinity) is returned undivided instead of as
        ``inf`` / ``nan`` (kornia's convention, as OpenCV); such points are far outside any image,
        so :func:`inside_image` rejects them in practice.
    """
    check_shape("points", points, (None, None, 2))
    if matrix.ndim == 2:
        matrix = matrix.unsqueeze(0)
    check_shape("matrix", matrix, (None, 3, 3))
    if matrix.shape[0] == 1 and points.shape[0] > 1:
        matrix = matrix.expand(points.shape[0], 3, 3)
    if matrix.shape[0] != points.shape[0]:
        raise ValueError(f"matrix batch {matrix.shape[0]} does not match points batch {points.shape[0]}")
    # kornia computes in the matrix dtype; keep the points' dtype for the result.
    return _kornia_transform_points(matrix.to(points.dtype), points)


def inside_image(points: torch.Tensor, size: Sequence[int], margin: float = 0.0) -> torch.Tensor:
    """Whether points lie inside an image of ``size = (H, W)``.

    The image covers ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` (pixel centres at integers). A point is
    inside when it is at least ``margin`` pixels away from that border, so ``margin=0.5`` keeps
    points between the outermost pixel centres (where bilinear sampling needs no padding).

    Args:
        points: ``(B, N, 2)`` (or ``(N, 2)``) points ``(x, y)``.
        size: ``(H, W)``.
        margin: distance to keep from the border, in pixels (may be negative to allow slack).

    Returns:
        ``(B, N)`` (or ``(N,)``) bool; ``False`` for non-finite points.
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


def scale_matrix(
    sx: float | torch.Tensor,
    sy: float | torch.Tensor,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """The map of a resize by factors ``sx, sy`` (``W' / W``, ``H' / H``), pixel-centre aware.

    Resizing keeps pixel *edges* aligned: ``x -> (x + 0.5) * sx - 0.5`` (and the same for ``y``).
    This is what ``cv2.resize``, ``F.interpolate(align_corners=False)`` and PIL do.

    Args:
        sx, sy: floats (returns ``(3, 3)``) or ``(B,)`` tensors (returns ``(B, 3, 3)``).

    Returns:
        The ``3 x 3`` map(s) from the original to the resized image's pixels.
    """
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
