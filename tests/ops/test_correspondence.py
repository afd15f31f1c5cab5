import math

import pytest
import torch
import torch.nn.functional as F

from cyclecorr.ops import correspondence as C


def unique_descriptors(h, w, d=64, dtype=torch.float32):
    """Random unit descriptors (distinct per cell with overwhelming probability)."""
    g = torch.Generator().manual_seed(0)
    return F.normalize(torch.randn(1, d, h, w, generator=g, dtype=dtype), dim=1)


@pytest.mark.parametrize("stride", [1, 8])
def test_cell_pixel_roundtrip(stride):
    cells = torch.tensor([[0.0, 0.0], [3.0, 2.5]])
    px = C.cell_to_pixel(cells, stride)
    assert torch.allclose(C.pixel_to_cell(px, stride), cells)
    assert px[0, 0] == (stride - 1) / 2


def test_one_hot_expectation_and_zero_variance(device, dtype):
    prob = torch.zeros(2, 3, 5, 7, device=device, dtype=dtype)
    locs = [(1, 4), (0, 0), (4, 6)]  # (row, col)
    for b in range(2):
        for n, (r, c) in enumerate(locs):
            prob[b, n, r, c] = 1
    mean, var = C.spatial_expectation(prob, stride=8)
    expected = torch.tensor([[8 * c + 3.5, 8 * r + 3.5] for r, c in locs], dtype=dtype, device=device)
    assert torch.allclose(mean, expected.expand(2, -1, -1))
    assert var.abs().max() < 1e-9


def test_uniform_heatmap_centre_and_variance(dtype):
    h, w, s = 6, 10, 8
    prob = torch.full((1, 1, h, w), 1.0 / (h * w), dtype=dtype)
    mean, var = C.spatial_expectation(prob, stride=s)
    # Centre of the image in input pixels: (W - 1) / 2 with W = s * w.
    assert torch.allclose(mean[0, 0], torch.tensor([(s * w - 1) / 2, (s * h - 1) / 2], dtype=dtype))
    # Discrete uniform over n cells spaced s apart: s^2 (n^2 - 1) / 12.
    assert torch.allclose(var[0, 0], torch.tensor([s**2 * (w**2 - 1) / 12, s**2 * (h**2 - 1) / 12], dtype=dtype))


def test_expected_descriptor_of_one_hot_is_that_descriptor():
    desc = unique_descriptors(4, 5)
    prob = torch.zeros(1, 2, 4, 5)
    prob[0, 0, 2, 3] = 1
    prob[0, 1, 0, 1] = 1
    out = C.expected_descriptor(prob, desc)
    assert torch.allclose(out[0, 0], desc[0, :, 2, 3], atol=1e-6)
    assert torch.allclose(out[0, 1], desc[0, :, 0, 1], atol=1e-6)
    assert torch.allclose(out.norm(dim=-1), torch.ones(1, 2))


def test_expected_descriptor_of_a_spread_distribution_is_the_normalised_mean():
    """Spread probabilities give a mean descriptor shorter than 1: the re-normalisation is needed."""
    desc = unique_descriptors(4, 5)
    g = torch.Generator().manual_seed(1)
    prob = torch.softmax(torch.randn(1, 3, 20, generator=g), dim=-1).view(1, 3, 4, 5)
    mean = torch.einsum("bnhw,bdhw->bnd", prob, desc)
    assert (mean.norm(dim=-1) < 0.9).all()  # not unit: deleting the normalisation fails below
    out = C.expected_descriptor(prob, desc)
    torch.testing.assert_close(out.norm(dim=-1), torch.ones(1, 3))
    torch.testing.assert_close(out, mean / mean.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(C.expected_descriptor(prob, desc, normalize=False), mean)


@pytest.mark.parametrize("stride", [1, 8])
def test_sample_at_cell_centres_is_exact(stride, dtype):
    desc = unique_descriptors(4, 6, dtype=dtype)
    cells = torch.tensor([[[0, 0], [5, 3], [2, 1]]], dtype=dtype)
    out = C.sample_descriptors(desc, C.cell_to_pixel(cells, stride), stride)
    for n, (x, y) in enumerate(cells[0].long().tolist()):
        assert torch.allclose(out[0, n], desc[0, :, y, x], atol=1e-6)


def test_sample_between_cells_is_bilinear():
    desc = torch.zeros(1, 2, 1, 2)
    desc[0, 0, 0, 0] = 1.0
    desc[0, 1, 0, 1] = 1.0
    out = C.sample_descriptors(desc, torch.tensor([[[0.5, 0.0]]]), stride=1, normalize=False)
    assert torch.allclose(out, torch.tensor([[[0.5, 0.5]]]))


def test_self_matching_recovers_points():
    """Unique descriptors matched against their own map: expectation and argmax at the point."""
    desc = unique_descriptors(12, 16)
    cells = torch.tensor([[[3, 4], [15, 11], [0, 0]]], dtype=torch.float32)
    pts = C.cell_to_pixel(cells, 8)
    q = C.sample_descriptors(desc, pts, 8)
    dist = C.match_distribution(q, desc, stride=8, temperature=0.03)
    assert torch.allclose(dist.mean, pts, atol=0.5)
    assert torch.allclose(dist.prob.sum((-1, -2)), torch.ones(1, 3))
    best, score = C.argmax_match(q, desc, stride=8)
    assert torch.equal(best, pts)
    assert torch.allclose(score, torch.ones(1, 3), atol=1e-5)


def test_argmax_chunking_matches_unchunked():
    desc = unique_descriptors(9, 11)
    q = F.normalize(torch.randn(1, 37, 64), dim=-1)
    a, sa = C.argmax_match(q, desc, max_elements=99 * 5)
    b, sb = C.argmax_match(q, desc)
    assert torch.equal(a, b) and torch.allclose(sa, sb)


def test_variance_units():
    var = torch.tensor([[64.0, 128.0]])
    assert torch.allclose(C.variance_in_unit(var, "cells", 8, (240, 320)), torch.tensor([[1.0, 2.0]]))
    assert torch.equal(C.variance_in_unit(var, "pixels", 8, (240, 320)), var)
    norm = C.variance_in_unit(var, "normalized", 8, (241, 321))
    assert torch.allclose(norm, torch.tensor([[64.0 / 160**2, 128.0 / 120**2]]))
    with pytest.raises(ValueError, match="unknown variance unit"):
        C.variance_in_unit(var, "metres", 8, (1, 1))


def test_shape_errors_are_clear():
    with pytest.raises(ValueError, match="points: expected shape"):
        C.sample_descriptors(torch.zeros(1, 4, 3, 3), torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="temperature"):
        C.heatmap_softmax(torch.zeros(1, 1, 2, 2), 0.0)


def test_gradient_of_the_expectation_equals_a_finite_difference():
    """The analytic gradient of the predicted location w.r.t. the descriptors (query and map)."""
    desc = unique_descriptors(3, 4, d=8).double()
    point = torch.tensor([[[10.0, 12.0]]], dtype=torch.float64)

    def f(d):
        dist = C.match_distribution(C.sample_descriptors(d, point, 8), d, 8, temperature=0.3)
        return (dist.mean * torch.tensor([1.0, 0.5], dtype=torch.float64)).sum()

    leaf = desc.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(f(leaf), leaf)
    assert math.isfinite(float(grad.abs().sum())) and grad.abs().max() > 1.0
    g = torch.Generator().manual_seed(3)
    for idx in torch.randint(0, desc.numel(), (12,), generator=g).tolist() + [int(grad.abs().argmax())]:
        step = torch.zeros_like(desc).flatten()
        step[idx] = 1e-3
        step = step.view_as(desc)
        numeric = (f(desc + step) - f(desc - step)) / 2e-3
        assert abs(float(numeric) - float(grad.flatten()[idx])) < 0.02 + 0.02 * abs(float(numeric)), idx


@pytest.mark.parametrize("size", [(48, 64), (45, 61)])
def test_upsampled_argmax_equals_full_resolution_argmax(size):
    """Matching over the implicit full-resolution map gives the same matches and scores as
    building normalize(upsample(desc)) and running argmax_match on it."""
    h, w = (size[0] + 7) // 8, (size[1] + 7) // 8
    desc = unique_descriptors(h, w, d=16)
    full = F.normalize(C.upsample_bilinear(desc, size, 8), dim=1)
    q = F.normalize(torch.randn(1, 40, 16, generator=torch.Generator().manual_seed(3)), dim=-1)
    ref_pts, ref_score = C.argmax_match(q, full, stride=1)
    pts, score = C.argmax_match_upsampled(q, desc, size, 8, max_elements=5000)
    assert torch.allclose(score, ref_score, atol=1e-5)
    assert (pts == ref_pts).all(-1).float().mean() > 0.97  # rare float ties may pick a neighbour
    # Queries sampled at pixels equal the full map's values there.
    px = torch.tensor([[[0.0, 0.0], [13.0, 7.0], [size[1] - 1.0, size[0] - 1.0]]])
    a = C.sample_descriptors(desc, px, stride=8)
    b = C.sample_descriptors(full, px, stride=1)
    assert torch.allclose(a, b, atol=1e-5)


def test_heatmap_softmax_restricted_to_allowed_cells():
    """Cells outside ``allowed`` get probability 0; a row with no allowed cell keeps every cell."""
    g = torch.Generator().manual_seed(0)
    sim = torch.rand(2, 3, 4, 5, generator=g) * 2 - 1
    allowed = torch.zeros(2, 3, 4, 5, dtype=torch.bool)
    allowed[:, 0, 1:3, 2:4] = True  # row 0: a 2x2 window
    allowed[:, 1] = True  # row 1: everything
    # row 2: nothing allowed -> falls back to all cells
    prob = C.heatmap_softmax(sim, 0.03, allowed)
    full = C.heatmap_softmax(sim, 0.03)
    assert torch.allclose(prob.sum((-2, -1)), torch.ones(2, 3))
    assert prob[:, 0][~allowed[:, 0]].abs().max() == 0
    window = torch.softmax(sim[:, 0, 1:3, 2:4].reshape(2, -1) / 0.03, -1)
    assert torch.allclose(prob[:, 0, 1:3, 2:4].reshape(2, -1), window, atol=1e-6)
    assert torch.allclose(prob[:, 1:], full[:, 1:])
    # A (B, 1, h, w) mask broadcasts over the queries.
    expanded = allowed[:, :1].expand(-1, 3, -1, -1).contiguous()
    assert torch.equal(C.heatmap_softmax(sim, 0.03, allowed[:, :1]), C.heatmap_softmax(sim, 0.03, expanded))
    with pytest.raises(TypeError, match="bool"):
        C.heatmap_softmax(sim, 0.03, allowed.float())
