"""Background randomisation: foreground exact, background changed, independent per image."""

from __future__ import annotations

import pytest
import torch

from cyclecorr.foreground.randomize import random_textures, randomize_background, shifted_replacements
from cyclecorr.ops.correspondence import sample_descriptors


def _batch(b=6, h=48, w=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(b, 3, h, w, generator=g)
    masks = torch.zeros(b, 1, h, w)
    for i in range(b):  # a different box per image
        masks[i, :, 5 + i: 25 + i, 10 + 2 * i: 40 + 2 * i] = 1.0
    return images, masks


@pytest.mark.parametrize("use_replacements", [False, True])
def test_foreground_exact_background_changed(device, use_replacements):
    images, masks = _batch()
    images, masks = images.to(device), masks.to(device)
    g = torch.Generator().manual_seed(1)
    repl = shifted_replacements(images, g) if use_replacements else None
    out = randomize_background(images, masks, repl, probability=1.0, generator=g)
    fg = masks.bool().expand_as(images)
    assert torch.equal(out[fg], images[fg])
    changed = (out - images).abs().amax(1, keepdim=True) > 1e-3
    assert changed[~masks.bool()].float().mean() > 0.9
    if use_replacements:
        assert torch.equal(out[~fg], repl[~fg])
    assert out.min() >= 0 and out.max() <= 1


def test_keypoints_on_foreground_see_the_same_values():
    images, masks = _batch()
    # sub-pixel points inside every image's box, one pixel away from its edge (bilinear support)
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(images.shape[0], 50, 2, generator=g) * torch.tensor([17.0, 12.0]) + torch.tensor([21.0, 11.0])
    before = pts.clone()
    out = randomize_background(images, masks, probability=1.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(pts, before)
    assert torch.equal(sample_descriptors(out, pts, normalize=False), sample_descriptors(images, pts, normalize=False))
    assert not torch.equal(out, images)


def test_probability_is_per_image_and_reproducible():
    images, masks = _batch(b=64, h=16, w=16)
    out, applied = randomize_background(images, masks, probability=0.5,
                                        generator=torch.Generator().manual_seed(3), return_applied=True)
    assert 16 < int(applied.sum()) < 48
    same = (out == images).flatten(1).all(1)
    assert torch.equal(same, ~applied)
    again = randomize_background(images, masks, probability=0.5, generator=torch.Generator().manual_seed(3))
    assert torch.equal(out, again)
    untouched = randomize_background(images, masks, probability=0.0)
    assert torch.equal(untouched, images) and untouched is not images


def test_soft_mask_blends():
    images, _ = _batch(b=2)
    masks = torch.full((2, 1, 48, 64), 0.25)
    repl = torch.zeros_like(images)
    out = randomize_background(images, masks, repl, probability=1.0)
    assert torch.allclose(out, 0.25 * images)


def test_shifted_replacements_take_another_image():
    b = 5
    images = torch.arange(b, dtype=torch.float32).view(b, 1, 1, 1).expand(b, 3, 20, 30) / b
    out = shifted_replacements(images, torch.Generator().manual_seed(0))
    for i in range(b):  # constant images stay constant under a reflected warp: the source is visible
        value = out[i, 0, 0, 0]
        assert torch.allclose(out[i], value.expand_as(out[i]), atol=1e-6)
        assert any(torch.isclose(value, images[j, 0, 0, 0]) for j in range(b) if j != i)


def test_textures_and_input_checks():
    g = torch.Generator().manual_seed(0)
    for kind in ("noise", "stripes", "blobs"):
        t = random_textures(3, 40, 50, g, kinds=(kind,))
        assert t.shape == (3, 3, 40, 50) and t.min() >= 0 and t.max() <= 1
        assert (t.flatten(1).std(1) > 0.02).all(), kind  # textured, not flat
    with pytest.raises(ValueError, match="kinds"):
        random_textures(1, 8, 8, kinds=("plaid",))
    images, masks = _batch(b=2)
    with pytest.raises(ValueError, match="masks"):
        randomize_background(images, masks[:, :, :10])
    with pytest.raises(ValueError, match="probability"):
        randomize_background(images, masks, probability=1.5)
