"""Depth reprojection checked against the exact plane-induced homography, and each validity test."""

from __future__ import annotations

import math

import pytest
import torch

from cyclecorr.geometry.reproject import (
    backproject,
    depth_tolerance,
    project,
    relative_pose,
    reproject_points,
    sample_depth_nearest,
)

H, W = 120, 160


def intrinsics(f=200.0, cx=80.0, cy=60.0, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]], dtype=dtype)


def pose(yaw_deg=0.0, pitch_deg=0.0, t=(0.0, 0.0, 0.0), dtype=torch.float64) -> torch.Tensor:
    """Camera-to-world: rotation about y (yaw) then x (pitch), camera centre ``t``."""
    a, b = math.radians(yaw_deg), math.radians(pitch_deg)
    Ry = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=dtype)
    Rx = torch.tensor([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]], dtype=dtype)
    T = torch.eye(4, dtype=dtype)
    T[:3, :3] = Ry @ Rx
    T[:3, 3] = torch.tensor(t, dtype=dtype)
    return T


def plane_depth(K, T, n_w, d_w, size=(H, W)) -> torch.Tensor:
    """Depth map ``(H, W)`` of the world plane ``n_w . X = d_w`` seen by camera ``(K, T)``."""
    R, t = T[:3, :3], T[:3, 3]
    n_c, d_c = R.T @ n_w, d_w - n_w @ t  # the plane in camera coordinates
    v, u = torch.meshgrid(torch.arange(size[0], dtype=K.dtype), torch.arange(size[1], dtype=K.dtype), indexing="ij")
    rays = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(K).T  # z = 1 rays
    return d_c / (rays @ n_c)


def plane_homography(K_a, T_a, K_b, T_b, n_w, d_w) -> torch.Tensor:
    """Exact map of image-a pixels on the plane to image-b pixels: ``K_b (R + t n_a^T / d_a) K_a^-1``.

    With ``[R | t] = T_b^-1 T_a`` (camera a to camera b) and the plane ``n_a . X = d_a`` in camera-a
    coordinates, a plane point satisfies ``n_a . X / d_a = 1``, so ``R X + t = (R + t n_a^T / d_a) X``.
    """
    rel = torch.linalg.inv(T_b) @ T_a
    R, t = rel[:3, :3], rel[:3, 3]
    n_a, d_a = T_a[:3, :3].T @ n_w, d_w - n_w @ T_a[:3, 3]
    return K_b @ (R + torch.outer(t, n_a) / d_a) @ torch.linalg.inv(K_a)


def apply_h(Hm, points):
    p = torch.cat([points, torch.ones_like(points[..., :1])], -1) @ Hm.T
    return p[..., :2] / p[..., 2:]


def grid_points(step=7, dtype=torch.float64):
    v, u = torch.meshgrid(torch.arange(0, H, step, dtype=dtype), torch.arange(0, W, step, dtype=dtype), indexing="ij")
    return torch.stack([u.flatten(), v.flatten()], -1)


@pytest.fixture
def scene():
    """Two cameras looking at a tilted plane about 2 m away, batched with a second, different pair."""
    K = intrinsics()
    n_w = torch.tensor([0.1, -0.2, -1.0], dtype=torch.float64)
    n_w = n_w / n_w.norm()
    d_w = -2.0  # plane through (0, 0, ~2)
    T_a = [pose(0, 0, (0, 0, 0)), pose(-3, 2, (0.05, 0.02, -0.1))]
    T_b = [pose(6, -3, (-0.12, 0.05, 0.08)), pose(4, 1, (0.15, -0.03, 0.1))]
    return K, n_w, d_w, T_a, T_b


def batch(scene, depth_fn=None):
    K, n_w, d_w, T_a, T_b = scene
    depth_a = torch.stack([plane_depth(K, T, n_w, d_w) for T in T_a])
    depth_b = torch.stack([plane_depth(K, T, n_w, d_w) for T in T_b])
    if depth_fn is not None:
        depth_a, depth_b = depth_fn(depth_a), depth_fn(depth_b)
    Ks = K.expand(2, 3, 3)
    return depth_a, Ks, torch.stack(T_a), Ks, torch.stack(T_b), depth_b


def expected(scene, points):
    K, n_w, d_w, T_a, T_b = scene
    maps = [plane_homography(K, ta, K, tb, n_w, d_w) for ta, tb in zip(T_a, T_b)]
    return torch.stack([apply_h(Hm, points[i]) for i, Hm in enumerate(maps)])


def test_backproject_project_roundtrip(dtype):
    torch.manual_seed(0)
    K = intrinsics(dtype=dtype).expand(3, 3, 3).clone()
    K[1, 0, 0] = 150.0
    points = torch.stack([torch.randint(0, W, (3, 50)), torch.randint(0, H, (3, 50))], -1).to(dtype)
    depth = torch.rand(3, H, W, dtype=dtype) * 4 + 0.5
    xyz = backproject(depth, K, points)
    z, _ = sample_depth_nearest(depth, points)
    assert torch.allclose(xyz[..., 2], z)
    uv, zz = project(xyz, K)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    assert torch.allclose(uv, points, atol=tol) and torch.allclose(zz, z)


def test_plane_reprojection_is_exact(scene):
    """Float depth of a plane: reprojection equals the plane-induced homography to < 1e-6 px."""
    depth_a, K_a, T_a, K_b, T_b, depth_b = batch(scene)
    points = grid_points().expand(2, -1, 2)
    points_b, valid = reproject_points(points, depth_a, K_a, T_a, K_b, T_b, depth_b=depth_b)
    truth = expected(scene, points)
    inside = (truth[..., 0] >= -0.5) & (truth[..., 0] < W - 0.5) & (truth[..., 1] >= -0.5) & (truth[..., 1] < H - 0.5)
    assert valid.float().mean() > 0.6  # the views overlap substantially
    # Every point landing inside passes (no self-occlusion on a plane), except where the nearest
    # target depth pixel is off the image edge; nothing outside passes.
    assert not (valid & ~inside).any()
    assert (valid == inside).float().mean() > 0.98
    error = (points_b - truth).norm(dim=-1)[valid]
    assert error.max() < 1e-6, error.max()


def test_plane_reprojection_with_millimetre_depth(scene):
    """16-bit millimetre depth: the error stays below the analytic bound and far below 0.5 px.

    Moving the source point along its ray by dz moves its image in b by at most
    ``f |q| |t| dz / z_b^2`` (derivative of the projection along the ray; ``q = R K^-1 [u, v, 1]``,
    ``t`` the translation from a to b). With ``|dz| <= 0.5 mm`` that is ~0.005 px here.
    """
    depth_a, K_a, T_a, K_b, T_b, depth_b = batch(scene, lambda d: torch.round(d * 1000) / 1000)
    points = grid_points().expand(2, -1, 2)
    points_b, valid = reproject_points(points, depth_a, K_a, T_a, K_b, T_b, depth_b=depth_b)
    truth = expected(scene, points)
    rel = relative_pose(T_a, T_b)
    rays = torch.cat([points, torch.ones_like(points[..., :1])], -1) @ torch.linalg.inv(K_a).transpose(1, 2)
    q = rays @ rel[:, :3, :3].transpose(1, 2)
    z_b = (torch.cat([rays * depth_a.flatten(1).gather(1, (points[..., 1] * W + points[..., 0]).long())[..., None],
                      torch.ones_like(rays[..., :1])], -1) @ rel.transpose(1, 2))[..., 2]
    f = K_b[:, 0, 0, None]
    bound = f * q.norm(dim=-1) * rel[:, :3, 3].norm(dim=-1, keepdim=True) * 0.0005 / z_b**2 + 1e-9
    error = (points_b - truth).norm(dim=-1)
    assert valid.float().mean() > 0.6
    assert (error[valid] <= bound[valid]).all(), (error - bound)[valid].max()
    assert error[valid].max() < 0.5
    assert error[valid].max() > 1e-6  # quantisation did change something: the test is not vacuous


def test_occluding_box_is_rejected(scene):
    """A box 0.8 m in front of the plane in the target depth hides the plane points behind it."""
    depth_a, K_a, T_a, K_b, T_b, depth_b = batch(scene)
    box = torch.zeros(H, W, dtype=torch.bool)
    box[30:70, 50:100] = True
    depth_b_occ = torch.where(box, depth_b - 0.8, depth_b)
    points = grid_points(step=3).expand(2, -1, 2)
    _, visible = reproject_points(points, depth_a, K_a, T_a, K_b, T_b, depth_b=depth_b)
    points_b, valid = reproject_points(points, depth_a, K_a, T_a, K_b, T_b, depth_b=depth_b_occ)
    ix, iy = torch.floor(points_b + 0.5).long().unbind(-1)
    behind = visible & box[iy.clamp(0, H - 1), ix.clamp(0, W - 1)]
    assert behind.sum() > 50
    assert not valid[behind].any()
    assert torch.equal(valid, visible & ~behind)  # everything else is untouched
    # Without the target depth there is no occlusion test: the hidden points pass.
    _, no_check = reproject_points(points, depth_a, K_a, T_a, K_b, T_b)
    assert no_check[behind].all()


def test_tolerance_absolute_and_relative():
    z = torch.tensor([0.5, 1.0, 3.0])
    assert torch.allclose(depth_tolerance(z, 0.02, 0.02), torch.tensor([0.02, 0.02, 0.06]))
    # Same camera twice, target depth off by 1.5 % (passes at 3 m thanks to the relative part) or 3 %.
    K, T = intrinsics().expand(1, 3, 3), torch.eye(4, dtype=torch.float64)[None]
    depth_a = torch.full((1, H, W), 3.0, dtype=torch.float64)
    points = torch.tensor([[[10.0, 10.0]]], dtype=torch.float64)
    for factor, ok in ((1.015, True), (1.03, False), (0.97, False)):
        _, valid = reproject_points(points, depth_a, K, T, K, T, depth_b=depth_a * factor)
        assert bool(valid) is ok, factor
    _, valid = reproject_points(points, depth_a, K, T, K, T, depth_b=depth_a * 1.015, occlusion_relative=0.0)
    assert not valid.any()  # 4.5 cm > 2 cm absolute


def test_invalid_inputs_are_flagged():
    K, T = intrinsics().expand(1, 3, 3), torch.eye(4, dtype=torch.float64)[None]
    depth = torch.full((1, H, W), 2.0, dtype=torch.float64)
    depth[0, 5, 5] = 0.0
    depth[0, 6, 6] = float("nan")
    depth[0, 7, 7] = -1.0
    points = [[5.0, 5.0], [6.0, 6.0], [7.0, 7.0], [8.0, 8.0], [-0.6, 3.0], [W - 0.5, 3.0], [W - 0.51, 3.0]]
    points = torch.tensor([points], dtype=torch.float64)
    _, valid = reproject_points(points, depth, K, T, K, T, depth_b=depth.clone())
    assert valid.tolist() == [[False, False, False, True, False, False, True]]
    assert torch.equal(backproject(depth, K, points)[0, :3], torch.zeros(3, 3, dtype=torch.float64))
    # Camera b turned around: every point is behind it.
    _, valid = reproject_points(points, depth, K, T, K, pose(180, 0)[None])
    assert not valid.any()
    # Camera b far to the side: points land outside image b.
    _, valid = reproject_points(points, depth, K, T, K, pose(0, 0, (5.0, 0, 0))[None])
    assert not valid.any()
    # Non-finite pose: nothing is valid and nothing is NaN.
    bad = T.clone()
    bad[0, 0, 3] = float("inf")
    points_b, valid = reproject_points(points, depth, K, bad, K, T)
    assert not valid.any() and torch.isfinite(points_b).all()
    # Singular target pose (cannot be inverted): likewise, instead of an exception.
    points_b, valid = reproject_points(points, depth, K, T, K, torch.zeros_like(T))
    assert not valid.any() and torch.isfinite(points_b).all()


def test_nearest_depth_sampling():
    depth = torch.arange(H * W, dtype=torch.float64).reshape(1, H, W)
    points = torch.tensor([[[10.4, 5.6], [10.5, 5.5], [9.5, 4.5], [-0.5, -0.5], [W - 0.5, 0.0], [float("nan"), 0.0]]],
                          dtype=torch.float64)
    values, inside = sample_depth_nearest(depth, points)
    assert values[0, :4].tolist() == [6 * W + 10, 6 * W + 11, 5 * W + 10, 0]
    assert inside.tolist() == [[True, True, True, True, False, False]]
    assert values[0, 4:].tolist() == [0, 0]


def test_shape_checks_and_device(device):
    K = intrinsics(dtype=torch.float32).to(device)[None]
    T = torch.eye(4, device=device)[None]
    depth = torch.ones(1, H, W, device=device)
    points = torch.tensor([[[3.0, 4.0]]], device=device)
    points_b, valid = reproject_points(points, depth, K, T, K, T, depth_b=depth)
    assert points_b.device.type == device.type and valid.all()
    assert torch.allclose(points_b, points)
    with pytest.raises(ValueError, match="K_a"):
        reproject_points(points, depth, K[0], T, K, T)
    with pytest.raises(ValueError, match="points_a"):
        reproject_points(points[0], depth, K, T, K, T)
    with pytest.raises(ValueError, match="depth_b"):
        reproject_points(points, depth, K, T, K, T, depth_b=depth[0])
