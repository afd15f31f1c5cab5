"""Analytic checks of the pixel-coordinate maps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cyclecorr.geometry.homography import (
    inside_image,
    inside_image_np,
    resize_homography,
    scale_matrix,
    transform_points,
    transform_points_np,
)


def _coordinate_image(h: int, w: int, dtype=torch.float64) -> torch.Tensor:
    """``(1, 2, H, W)`` image whose pixels hold their own ``(x, y)``."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    return torch.stack([xs, ys])[None]


def test_transform_points_matches_manual_projection(device, dtype):
    gen = torch.Generator().manual_seed(0)
    m = torch.eye(3, dtype=dtype) + 0.1 * torch.randn(4, 3, 3, generator=gen, dtype=dtype)
    pts = 50 * torch.rand(4, 7, 2, generator=gen, dtype=dtype)
    homog = torch.cat([pts, torch.ones_like(pts[..., :1])], -1) @ m.transpose(1, 2)
    expected = homog[..., :2] / homog[..., 2:]
    out = transform_points(m.to(device), pts.to(device))
    assert out.dtype == dtype and out.shape == (4, 7, 2)
    torch.testing.assert_close(out.cpu(), expected)


def test_transform_points_single_matrix_and_safe_division():
    m = torch.tensor([[1.0, 0, 0], [0, 1, 0], [1, 0, 0]])  # w = x: x = 0 maps to infinity
    pts = torch.tensor([[[0.0, 3.0], [2.0, 4.0]], [[1.0, 1.0], [4.0, 4.0]]])
    out = transform_points(m, pts)
    assert torch.isnan(out[0, 0]).all() and torch.isfinite(out.reshape(-1, 2)[1:]).all()  # infinity -> NaN
    torch.testing.assert_close(out[0, 1], torch.tensor([1.0, 2.0]))
    with pytest.raises(ValueError, match="points"):
        transform_points(m, torch.zeros(2, 3, 3))


def test_inside_image_borders():
    pts = torch.tensor([[[-0.5, 0.0], [-0.51, 0.0], [9.5, 4.5], [9.5, 4.6], [float("nan"), 1.0], [4.0, 2.0]]])
    assert inside_image(pts, (5, 10)).tolist() == [[True, False, True, False, False, True]]
    assert inside_image(pts, (5, 10), margin=0.5).tolist() == [[False, False, False, False, False, True]]


@pytest.mark.parametrize("size_from,size_to", [((30, 40), (15, 20)), ((30, 40), (45, 100)), ((7, 9), (3, 4))])
def test_scale_matrix_matches_interpolate(size_from, size_to):
    """Resizing a coordinate image (half-pixel convention) must agree with the matrix."""
    coords = _coordinate_image(*size_from)
    resized = F.interpolate(coords, size=size_to, mode="bilinear", align_corners=False)
    s = scale_matrix(size_to[1] / size_from[1], size_to[0] / size_from[0], dtype=torch.float64)
    # where no clamping at the border happens, resized pixel (u, v) holds S^-1 (u, v)
    grid = _coordinate_image(*size_to).flatten(2).transpose(1, 2)  # 1, P, 2
    back = transform_points(torch.linalg.inv(s)[None], grid)
    held = resized.flatten(2).transpose(1, 2)
    inner = inside_image(back, size_from, margin=0.5)
    assert inner.sum() > 0
    torch.testing.assert_close(held[inner], back[inner])


def test_scale_matrix_batched():
    s = scale_matrix(torch.tensor([0.5, 2.0]), 1.0)
    assert s.shape == (2, 3, 3)
    assert s[1, 0, 2] == pytest.approx(0.5) and s[0, 0, 2] == pytest.approx(-0.25)


def test_resize_homography_commutes_with_resizing():
    """Map points through (resize 1)^-1, H, resize k and compare with the resized homography."""
    angle = math.radians(10)
    h = torch.tensor(
        [[math.cos(angle), -math.sin(angle), 12.0], [math.sin(angle), math.cos(angle), -3.0], [1e-4, 2e-4, 1.0]],
        dtype=torch.float64,
    )
    size_1, size_1r, size_k, size_kr = (480, 640), (240, 320), (600, 800), (120, 200)
    h2 = resize_homography(h, size_1, size_1r, size_k, size_kr)
    pts_r = torch.tensor([[[0.0, 0.0], [319.0, 239.0], [100.3, 50.7]]], dtype=torch.float64)
    # resized -> original of image 1: x = (x' + 0.5) * W / W' - 0.5
    orig = (pts_r + 0.5) * torch.tensor([640 / 320, 480 / 240], dtype=torch.float64) - 0.5
    mapped = transform_points(h[None], orig)
    expected = (mapped + 0.5) * torch.tensor([200 / 800, 120 / 600], dtype=torch.float64) - 0.5
    torch.testing.assert_close(transform_points(h2[None], pts_r), expected)
    assert h2.shape == (3, 3)
    np.testing.assert_allclose(resize_homography(h[None], size_1, size_1r, size_k, size_kr)[0].numpy(), h2.numpy())


@pytest.mark.slow
def test_resize_homography_on_hpatches():
    """Warping resized image 1 with the resized H must reproduce resized image k (photometrically)."""
    from kornia.geometry.transform import warp_perspective

    from cyclecorr.data.images import load_image, stretch_to, to_tensor
    from tests.conftest import shared_data

    seq = shared_data("hpatches", "v_churchill")
    h_1k = torch.from_numpy(np.loadtxt(seq / "H_1_2")).double()
    im1, imk = load_image(seq / "1.ppm"), load_image(seq / "2.ppm")
    size = (240, 320)
    r1, rk = (to_tensor(stretch_to(im, size))[None] for im in (im1, imk))
    h = resize_homography(h_1k, im1.shape[:2], size, imk.shape[:2], size).float()
    warped = warp_perspective(r1, h[None], size, align_corners=True)
    valid = warp_perspective(torch.ones_like(r1[:, :1]), h[None], size, align_corners=True) > 0.999
    err = (warped - rk).abs().mean(1, keepdim=True)[valid].mean().item()
    wrong = resize_homography(h_1k, im1.shape[:2], size, imk.shape[:2], (480, 640)).float()  # a wrong scale
    warped_wrong = warp_perspective(r1, wrong[None], size, align_corners=True)
    err_wrong = (warped_wrong - rk).abs().mean(1, keepdim=True)[valid].mean().item()
    assert err < 0.06 and err_wrong > 1.5 * err, (err, err_wrong)


def test_transform_points_twins_agree_and_nan_at_infinity():
    rng = np.random.default_rng(0)
    m = np.eye(3) + rng.normal(0, 0.01, (3, 3))
    m[2] = [0.01, -0.02, 1.0]
    pts = rng.uniform([-10, -10], [200, 40], (50, 2))  # w > 0 here
    pts[0] = [0.0, 50.0]  # w = 0.01 * 0 - 0.02 * 50 + 1 = 0: maps to infinity
    pts[1] = [0.0, 100.0]  # w < 0
    out_np = transform_points_np(m, pts)
    out_t = transform_points(torch.from_numpy(m), torch.from_numpy(pts)[None])[0].numpy()
    np.testing.assert_allclose(out_np, out_t, rtol=1e-12, atol=1e-9, equal_nan=True)
    assert np.isnan(out_np[0]).all() and np.isfinite(out_np[1:]).all()
    assert np.isnan(transform_points_np(m, pts, drop_negative_w=True)[1]).all()
    dropped = transform_points(torch.from_numpy(m), torch.from_numpy(pts)[None], drop_negative_w=True)[0]
    assert torch.isnan(dropped[:2]).all() and torch.isfinite(dropped[2:]).all()
    # gradients stay finite for the other points
    p = torch.from_numpy(pts)[None].clone().requires_grad_(True)
    out = transform_points(torch.from_numpy(m), p)
    out[:, 1:].sum().backward()
    assert torch.isfinite(p.grad).all()


def test_inside_image_twins_agree():
    pts = np.array([[-0.5, 0.0], [-0.51, 0.0], [9.5, 4.5], [9.5, 4.6], [np.nan, 1.0], [4.0, 2.0], [0.0, -0.5]])
    for margin in (-1.0, 0.0, 0.5, 2.0):
        a = inside_image_np(pts, (5, 10), margin=margin)
        b = inside_image(torch.from_numpy(pts), (5, 10), margin=margin).numpy()
        assert a.tolist() == b.tolist()
    assert inside_image_np(pts, (5, 10)).tolist() == [True, False, True, False, False, True, True]
    assert inside_image_np(pts[None], (5, 10)).shape == (1, len(pts))


def test_scale_matrix_numpy():
    s = scale_matrix(0.5, 0.5, dtype=np.float64)
    assert isinstance(s, np.ndarray) and s.dtype == np.float64
    np.testing.assert_allclose(transform_points_np(s, [[-0.5, -0.5], [79.5, 59.5]]), [[-0.5, -0.5], [39.5, 29.5]])
    np.testing.assert_allclose(s, scale_matrix(0.5, 0.5, dtype=torch.float64).numpy())
