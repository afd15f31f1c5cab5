"""The augmentation's matrix must describe the pixels it produced (analytic checks on a real photo)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from cyclecorr.geometry.augment import AugmentedView, PairAugmentation, sample_keypoints

H, W = 96, 128  # synthetic images
PH, PW = 192, 256  # photos: at 96 x 128 bilinear resampling alone blurs their texture by ~0.02
WARPS = ["once", "sequential"]
NO_COLOR = {"color": {"enabled": False}}
STRONG = {"affine": {"degrees": 45.0, "translate": 0.2}, "perspective": {"distortion": 0.3, "p": 1.0}}


def _sample(image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Bilinear ``(B, N, C)`` values of ``image (B, C, H, W)`` at pixel points ``(B, N, 2)``."""
    h, w = image.shape[-2:]
    scale = points.new_tensor([2.0 / (w - 1), 2.0 / (h - 1)])
    grid = (points * scale - 1.0).unsqueeze(2)
    return F.grid_sample(image, grid, mode="bilinear", align_corners=True).squeeze(3).transpose(1, 2)


@pytest.fixture(scope="module")
def photos() -> torch.Tensor:
    """``(2, 3, PH, PW)``: astronaut and chelsea, float in [0, 1]."""
    from skimage import data as skdata

    out = []
    for name in ("astronaut", "chelsea"):
        img = torch.from_numpy(getattr(skdata, name)()).permute(2, 0, 1).float()[None] / 255.0
        out.append(F.interpolate(img, size=(PH, PW), mode="area"))
    return torch.cat(out)


def _coordinate_images(b: int, device) -> torch.Tensor:
    """``(B, 3, H, W)`` images holding ``x / (W-1), y / (H-1), 0.5`` (inside [0, 1], no clamping)."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    img = torch.stack([xs / (W - 1), ys / (H - 1), torch.full_like(xs, 0.5)])
    return img[None].repeat(b, 1, 1, 1).to(device)


@pytest.mark.parametrize("warp", WARPS)
def test_colours_agree_at_corresponding_points(photos, device, warp):
    images = photos.to(device)
    aug = PairAugmentation({**NO_COLOR, **STRONG, "warp": warp})
    view = aug(images, seed=3)
    kp = sample_keypoints(view, 500, generator=torch.Generator(device).manual_seed(0))
    assert kp.valid.all()
    colour_a = _sample(images, kp.points_a)
    colour_b = _sample(view.image, kp.points_b)
    diff = (colour_a - colour_b).abs().mean().item()
    assert diff < 0.02, diff
    # the check can fail: the same points against an unrelated view do not agree
    other = aug(images, seed=4)
    assert (colour_a - _sample(other.image, kp.points_b)).abs().mean().item() > 0.05


@pytest.mark.parametrize("warp", WARPS)
def test_coordinate_image_returns_its_own_coordinates(device, warp):
    """Pixels of the warped coordinate image at points_b hold points_a (mean < 0.1 px, max < 1 px)."""
    b = 8
    aug = PairAugmentation({**NO_COLOR, **STRONG, "warp": warp})
    view = aug(_coordinate_images(b, device), seed=11)
    scale = torch.tensor([W - 1, H - 1], device=device)
    # Near the fill, a pixel with validity v holds v * coords + (1 - v) * 0: dividing by the warped
    # constant channel (0.5 * v) undoes the blend, so this tests the matrix alone ...
    kp = sample_keypoints(view, 1000, generator=torch.Generator(device).manual_seed(1))
    held = _sample(view.image, kp.points_b)
    err = (held[..., :2] / (2.0 * held[..., 2:]) * scale - kp.points_a).norm(dim=-1)[kp.valid]
    assert kp.valid.all()
    assert err.mean().item() < 0.1, err.mean().item()
    assert err.max().item() < 1.0, err.max().item()
    # ... and with a strict validity threshold the raw pixels agree as well.
    kp = sample_keypoints(view, 1000, generator=torch.Generator(device).manual_seed(1), min_valid=0.999)
    err = (_sample(view.image, kp.points_b)[..., :2] * scale - kp.points_a).norm(dim=-1)[kp.valid]
    assert err.mean().item() < 0.1, err.mean().item()
    assert err.max().item() < 1.0, err.max().item()
    # the matrix is not the identity: points really moved
    assert (kp.points_b - kp.points_a).norm(dim=-1).mean() > 3.0


@pytest.mark.parametrize("warp", WARPS)
def test_points_avoid_black_fill(device, warp):
    """A white image warps to white content on black fill: every valid point must land on white."""
    b = 8
    aug = PairAugmentation({**NO_COLOR, **STRONG, "warp": warp})
    white = torch.ones(b, 3, H, W, device=device)
    view = aug(white, seed=5)
    assert (view.valid < 0.5).float().mean() > 0.05  # there is fill to avoid
    kp = sample_keypoints(view, 2000, generator=torch.Generator(device).manual_seed(2))
    assert kp.valid.all()
    assert _sample(view.image, kp.points_b).min().item() > 0.98
    assert (_sample(view.valid, kp.points_b) >= 0.99).all()
    assert ((kp.points_b >= -0.5) & (kp.points_b <= torch.tensor([W - 0.5, H - 0.5], device=device))).all()


def test_identity_config_gives_identity():
    conf = {"affine": {"enabled": False}, "perspective": {"enabled": False}, "color": {"enabled": False}}
    images = torch.rand(3, 3, 20, 30)
    view = PairAugmentation(conf)(images, torch.ones(3, 1, 20, 30))
    torch.testing.assert_close(view.transform, torch.eye(3).expand(3, 3, 3))
    torch.testing.assert_close(view.image, images)
    assert view.valid.min() == 1.0 and view.mask.min() == 1.0
    kp = sample_keypoints(view, 50)
    torch.testing.assert_close(kp.points_a, kp.points_b)
    # an affine step with all ranges collapsed is the identity too (kornia's matrix path)
    zero = {"affine": {"degrees": 0.0, "translate": 0.0, "scale": (1.0, 1.0)}, "perspective": {"enabled": False}}
    view = PairAugmentation({**zero, **NO_COLOR})(images, seed=0)
    torch.testing.assert_close(view.transform, torch.eye(3).expand(3, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(view.image, images, atol=1e-4, rtol=0)


def test_user_mask_follows_the_geometry(photos):
    mask = (photos[:, :1] > 0.5).float()  # a mask derived from the image: must stay aligned with it
    view = PairAugmentation({**NO_COLOR, **STRONG})(photos, mask, seed=7)
    assert view.mask.shape == (2, 1, PH, PW) and set(view.mask.unique().tolist()) <= {0.0, 1.0}
    inner = view.valid > 0.99
    agree = ((view.image[:, :1] > 0.5).float() == view.mask)[inner].float().mean().item()
    assert agree > 0.97, agree
    soft = PairAugmentation({**NO_COLOR, **STRONG, "mask_threshold": None})(photos, mask, seed=7)
    assert ((soft.mask > 0) & (soft.mask < 1)).any()
    booled = PairAugmentation({**NO_COLOR, **STRONG})(photos, mask > 0.5, seed=7)
    assert booled.mask.dtype == torch.bool and torch.equal(booled.mask, view.mask > 0.5)


def test_foreground_fraction_honoured():
    b, n = 4, 400
    view = PairAugmentation({"perspective": {"enabled": False}, **NO_COLOR})(torch.rand(b, 3, H, W), seed=0)
    fg = torch.zeros(b, 1, H, W)
    fg[:, :, 24:72, 32:96] = 1.0  # 3072 pixels (25 %), near the centre so they stay in view
    gen = torch.Generator().manual_seed(0)
    kp = sample_keypoints(view, n, generator=gen, foreground=fg, foreground_fraction=0.5)
    assert kp.valid.all()
    # 200 quota points, plus the other 200 drawn uniformly from all usable pixels (~25-30 % foreground)
    extra = kp.on_foreground.sum(1) - 200
    assert (extra >= 25).all() and (extra <= 90).all(), extra
    expect = fg[0, 0, kp.points_a[..., 1].long(), kp.points_a[..., 0].long()]  # on_foreground is truthful
    assert torch.equal(expect[0] > 0.5, kp.on_foreground[0])
    base = sample_keypoints(view, n, generator=gen, foreground=fg, foreground_fraction=0.0)
    share = base.on_foreground.float().mean()
    assert 0.15 < share < 0.45, share
    # fewer foreground pixels than the quota: all of them, the rest from anywhere valid
    small = torch.zeros(b, 1, H, W)
    small[:, :, 45:50, 60:70] = 1.0  # 50 pixels
    kp = sample_keypoints(view, n, generator=gen, foreground=small, foreground_fraction=0.5)
    assert kp.valid.all() and (kp.on_foreground.sum(1) == 50).all()
    # points are distinct (drawn without replacement)
    flat = kp.points_a[..., 1] * W + kp.points_a[..., 0]
    assert all(len(torch.unique(row)) == n for row in flat)


def test_determinism_with_seed_and_generator(photos):
    photos = F.interpolate(photos, size=(48, 64), mode="area")  # small: this test runs many draws
    aug = PairAugmentation()
    a, b = aug(photos, seed=123), aug(photos, seed=123)
    assert torch.equal(a.image, b.image) and torch.equal(a.transform, b.transform)
    c = aug(photos, seed=124)
    assert not torch.allclose(a.transform, c.transform)
    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    assert torch.equal(aug(photos, generator=g1).image, aug(photos, generator=g2).image)
    state = torch.random.get_rng_state()
    aug(photos, seed=1)
    assert torch.equal(state, torch.random.get_rng_state())  # the global RNG is left alone
    k1 = sample_keypoints(a, 100, generator=torch.Generator().manual_seed(5))
    k2 = sample_keypoints(a, 100, generator=torch.Generator().manual_seed(5))
    assert torch.equal(k1.points_a, k2.points_a)


def test_too_few_valid_pixels_pads_and_flags():
    valid = torch.zeros(2, 1, 10, 12)
    valid[0, :, 2:4, 3:6] = 1.0  # 6 usable pixels in image 0, none in image 1
    view = AugmentedView(torch.rand(2, 3, 10, 12), torch.eye(3).expand(2, 3, 3), valid, None)
    kp = sample_keypoints(view, 20)
    assert kp.points_a.shape == (2, 20, 2) and kp.valid.shape == (2, 20)
    assert kp.valid[0].sum() == 6 and not kp.valid[1].any()
    # padding repeats the valid points, so it never points at garbage
    assert ((kp.points_a[0, :, 0] >= 3) & (kp.points_a[0, :, 0] <= 5)).all()
    assert ((kp.points_a[0, :, 1] >= 2) & (kp.points_a[0, :, 1] <= 3)).all()
    kp = sample_keypoints(view, 500)  # more points than pixels
    assert kp.valid[0].sum() == 6 and kp.points_a.shape == (2, 500, 2)


def test_input_checks():
    aug = PairAugmentation()
    with pytest.raises(ValueError, match="images"):
        aug(torch.rand(2, 1, 8, 8))
    with pytest.raises(ValueError, match="masks"):
        aug(torch.rand(2, 3, 8, 8), torch.ones(2, 1, 4, 4))
    with pytest.raises(TypeError, match="float"):
        aug(torch.zeros(2, 3, 8, 8, dtype=torch.uint8))
    with pytest.raises(KeyError, match="unknown configuration key"):
        PairAugmentation({"rotation": 10})
    with pytest.raises(ValueError, match="warp"):
        PairAugmentation({"warp": "twice"})
    view = PairAugmentation()(torch.rand(2, 3, 8, 8), seed=0)
    with pytest.raises(ValueError, match="needs a foreground mask"):
        sample_keypoints(view, 10, foreground_fraction=0.5)
    with pytest.raises(ValueError, match="foreground"):
        sample_keypoints(view, 10, foreground=torch.ones(2, 1, 4, 4), foreground_fraction=0.5)


def test_single_resampling_keeps_more_content_than_sequential_warps():
    """Same draw, same matrix; warping once loses no content between steps (docs/method.md, Pitfalls)."""
    images = torch.ones(4, 3, H, W)
    once = PairAugmentation({**NO_COLOR, **STRONG, "warp": "once"})(images, seed=2)
    seq = PairAugmentation({**NO_COLOR, **STRONG, "warp": "sequential"})(images, seed=2)
    torch.testing.assert_close(once.transform, seq.transform)
    full_once, full_seq = once.valid > 0.99, seq.valid > 0.99
    assert (full_seq & ~full_once).float().mean() < 1e-3  # (border pixels blur differently)
    assert full_once.float().mean() > full_seq.float().mean() + 0.01
    # with sequential warps, some pixels map inside the output and still land on fill
    kp = sample_keypoints(seq, H * W, min_valid=-1.0)  # every in-frame pixel, validity ignored
    inside = kp.valid
    fill = _sample(seq.valid, kp.points_b)[..., 0] < 0.5
    assert (inside & fill).sum() > 100


def test_colour_jitter_changes_colours_only(photos):
    photos = F.interpolate(photos, size=(48, 64), mode="area")
    conf = {"affine": {"enabled": False}, "perspective": {"enabled": False}, "color": {"saturation": 0.2, "hue": 0.05}}
    view = PairAugmentation(conf)(photos, seed=0)
    torch.testing.assert_close(view.transform, torch.eye(3).expand(2, 3, 3))
    assert (view.image - photos).abs().mean() > 0.01
    assert view.image.min() >= 0.0 and view.image.max() <= 1.0
