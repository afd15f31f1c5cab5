"""Correspondences between two RGB-D views by depth reprojection, with an occlusion test.

A pixel of view ``a`` with a measured depth is lifted to a 3D point in camera ``a``, moved into
camera ``b`` with the two camera-to-world poses and projected with ``b``'s intrinsics. The result
is a correspondence when the point lies in front of camera ``b``, lands inside image ``b`` and -
when ``b``'s depth map is given - agrees with the depth ``b`` measured there (otherwise something
closer hides it in ``b``: the occlusion test).

Conventions (see ``docs/conventions.md`` and ``docs/rgbd.md``):

* points are ``(x, y)`` pixels, ``(0, 0)`` the centre of the top-left pixel, so pixel ``(u, v)``
  covers ``[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5)``. The intrinsics ``K = [[fx, 0, cx],
  [0, fy, cy], [0, 0, 1]]`` are taken in the same convention (a point on the optical axis
  projects to ``(cx, cy)``). For 7-Scenes we use the published ``cx = 320, cy = 240`` as is; the
  half-pixel question is far below the data's own misregistration (several pixels).
* depth maps ``(B, H, W)`` hold the camera ``z`` in metres; ``<= 0`` or non-finite means invalid.
* poses ``T`` are ``(B, 4, 4)`` camera-to-world: ``X_world = T @ X_cam``.
* depth is read at sub-pixel points by **nearest** pixel, never interpolated: bilinear
  interpolation across a depth edge would invent a surface half way between foreground and
  background, which is exactly where the occlusion test must be sharp.
"""

from __future__ import annotations

import torch
from kornia.geometry.camera import project_points, unproject_points
from kornia.geometry.linalg import transform_points

from cyclecorr.checks import check_shape
from cyclecorr.geometry.homography import inside_image

__all__ = [
    "sample_depth_nearest",
    "backproject",
    "project",
    "relative_pose",
    "reproject_points",
    "depth_tolerance",
]


def _check_batch(name: str, tensor: torch.Tensor, batch: int) -> None:
    if tensor.shape[0] != batch:
        raise ValueError(f"{name}: batch size {tensor.shape[0]} does not match the points' batch size {batch}")


def sample_depth_nearest(depth: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Read a depth map at sub-pixel points by nearest pixel.

    Args:
        depth: ``(B, H, W)`` depth in metres.
        points: ``(B, N, 2)`` pixel coordinates ``(x, y)``.

    Returns:
        ``values (B, N)``: the depth of the pixel containing each point, 0 for points outside the
        image; ``inside (B, N)`` bool: the point lies on a pixel of the image, i.e.
        ``-0.5 <= x < W - 0.5`` and ``-0.5 <= y < H - 0.5``.
    """
    check_shape("depth", depth, (None, None, None))
    check_shape("points", points, (depth.shape[0], None, 2))
    B, H, W = depth.shape
    # floor(x + 0.5) rather than round(): round() goes to even at .5, floor is the pixel extent.
    idx = torch.floor(points + 0.5)
    ix, iy = idx[..., 0], idx[..., 1]
    inside = (ix >= 0) & (ix <= W - 1) & (iy >= 0) & (iy <= H - 1)  # also False for NaN points
    flat = (iy.clamp(0, H - 1) * W + ix.clamp(0, W - 1)).nan_to_num(0).long()
    values = torch.gather(depth.reshape(B, H * W), 1, flat)
    return torch.where(inside, values, torch.zeros_like(values)), inside


def backproject(depth: torch.Tensor, K: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Lift pixels to 3D camera coordinates using a depth map.

    Args:
        depth: ``(B, H, W)`` camera ``z`` in metres (``<= 0`` or non-finite: invalid).
        K: ``(B, 3, 3)`` intrinsics.
        points: ``(B, N, 2)`` pixel coordinates; the depth is read at the nearest pixel.

    Returns:
        ``(B, N, 3)`` points ``(x, y, z)`` in camera coordinates. A point without a valid depth
        (outside the image, zero, negative or non-finite depth) comes back as ``(0, 0, 0)``, so
        ``result[..., 2] > 0`` tells the valid ones.
    """
    check_shape("points", points, (None, None, 2))
    check_shape("depth", depth, (points.shape[0], None, None))
    check_shape("K", K, (points.shape[0], 3, 3))
    z, inside = sample_depth_nearest(depth.to(points.dtype), points)
    ok = inside & torch.isfinite(z) & (z > 0)
    z = torch.where(ok, z, torch.zeros_like(z))
    xyz = unproject_points(points, z[..., None], K.to(points.dtype))
    return torch.where(ok[..., None], xyz, torch.zeros_like(xyz))


def project(points_cam: torch.Tensor, K: torch.Tensor, eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points to pixels.

    Args:
        points_cam: ``(B, N, 3)`` points in camera coordinates.
        K: ``(B, 3, 3)`` intrinsics.
        eps: points with ``z <= eps`` (on or behind the camera plane) get pixel ``(0, 0)``.

    Returns:
        ``pixels (B, N, 2)`` and ``depth (B, N)`` (the camera ``z``; test ``depth > 0`` before
        trusting a pixel).
    """
    check_shape("points_cam", points_cam, (None, None, 3))
    check_shape("K", K, (points_cam.shape[0], 3, 3))
    z = points_cam[..., 2]
    front = z > eps
    # Put points behind the camera at z = 1 before dividing, so no inf/NaN leaks into gradients.
    safe = torch.where(front[..., None], points_cam, torch.ones_like(points_cam))
    uv = project_points(safe, K.to(points_cam.dtype))
    return torch.where(front[..., None], uv, torch.zeros_like(uv)), z


def relative_pose(T_a: torch.Tensor, T_b: torch.Tensor) -> torch.Tensor:
    """Transform from camera ``a`` to camera ``b`` coordinates: ``T_b^-1 @ T_a``, ``(B, 4, 4)``.

    Uses a general matrix inverse (not the rigid-motion shortcut), so slightly non-orthonormal
    rotations from a tracker are handled exactly.
    """
    check_shape("T_a", T_a, (None, 4, 4))
    check_shape("T_b", T_b, (T_a.shape[0], 4, 4))
    return torch.linalg.solve(T_b, T_a)


def depth_tolerance(depth: torch.Tensor, absolute: float = 0.02, relative: float = 0.02) -> torch.Tensor:
    """Allowed depth disagreement of the occlusion test: ``max(absolute, relative * depth)`` metres."""
    return torch.clamp(relative * depth, min=absolute)


def reproject_points(
    points_a: torch.Tensor,
    depth_a: torch.Tensor,
    K_a: torch.Tensor,
    T_a: torch.Tensor,
    K_b: torch.Tensor,
    T_b: torch.Tensor,
    depth_b: torch.Tensor | None = None,
    occlusion_tolerance: float = 0.02,
    occlusion_relative: float = 0.02,
    image_size_b: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Find where pixels of view ``a`` appear in view ``b``.

    Args:
        points_a: ``(B, N, 2)`` pixels of image ``a``.
        depth_a: ``(B, H_a, W_a)`` depth of view ``a`` in metres (read at the nearest pixel).
        K_a, K_b: ``(B, 3, 3)`` intrinsics of the two views.
        T_a, T_b: ``(B, 4, 4)`` camera-to-world poses.
        depth_b: optional ``(B, H_b, W_b)`` depth of view ``b``; enables the occlusion test.
        occlusion_tolerance: absolute part of the occlusion tolerance in metres.
        occlusion_relative: relative part; a point passes when
            ``|depth_b(p_b) - z_b| < max(occlusion_tolerance, occlusion_relative * z_b)``.
        image_size_b: ``(H_b, W_b)``; defaults to ``depth_b``'s size, else ``depth_a``'s.

    Returns:
        ``points_b (B, N, 2)``: the projections in image ``b`` (meaningful only where valid;
        non-finite values are replaced by 0) and ``valid (B, N)`` bool, True where all hold:
        the source depth is valid, both poses are finite (and ``T_b`` invertible), the point is
        in front of camera ``b``,
        lands inside image ``b`` (``inside_image``: ``-0.5 <= x <= W_b - 0.5``, same for ``y``) and, with
        ``depth_b``, ``b``'s depth there is valid and agrees within the tolerance.
    """
    check_shape("points_a", points_a, (None, None, 2))
    B = points_a.shape[0]
    for name, tensor, shape in (
        ("depth_a", depth_a, (B, None, None)),
        ("K_a", K_a, (B, 3, 3)),
        ("T_a", T_a, (B, 4, 4)),
        ("K_b", K_b, (B, 3, 3)),
        ("T_b", T_b, (B, 4, 4)),
    ):
        check_shape(name, tensor, shape)
    if depth_b is not None:
        check_shape("depth_b", depth_b, (B, None, None))
        image_size_b = tuple(depth_b.shape[-2:])
    elif image_size_b is None:
        image_size_b = tuple(depth_a.shape[-2:])
    dtype = points_a.dtype
    T_a, T_b = T_a.to(dtype), T_b.to(dtype)

    poses_ok = torch.isfinite(T_a).flatten(1).all(1) & torch.isfinite(T_b).flatten(1).all(1)  # (B,)
    poses_ok = poses_ok & (torch.linalg.det(T_b.nan_to_num(0.0, 0.0, 0.0)).abs() > 1e-12)  # T_b is inverted
    eye = torch.eye(4, dtype=dtype, device=T_a.device).expand(B, 4, 4)
    T_a = torch.where(poses_ok[:, None, None], T_a, eye)  # keep the solve finite; masked below
    T_b = torch.where(poses_ok[:, None, None], T_b, eye)

    xyz_a = backproject(depth_a, K_a, points_a)
    valid = (xyz_a[..., 2] > 0) & poses_ok[:, None]
    xyz_b = transform_points(relative_pose(T_a, T_b), xyz_a)
    points_b, z_b = project(xyz_b, K_b)
    H_b, W_b = image_size_b
    inside = inside_image(points_b, (H_b, W_b))
    valid = valid & (z_b > 0) & inside
    if depth_b is not None:
        measured, _ = sample_depth_nearest(depth_b.to(dtype), points_b)
        measured_ok = torch.isfinite(measured) & (measured > 0)
        agree = (measured - z_b).abs() < depth_tolerance(z_b, occlusion_tolerance, occlusion_relative)
        valid = valid & measured_ok & agree
    return points_b.nan_to_num(0.0, 0.0, 0.0), valid
