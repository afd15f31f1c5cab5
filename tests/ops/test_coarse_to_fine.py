"""The coarse-to-fine search gives the exhaustive search's matches over normalize(upsample(desc))."""

import pytest
import torch
import torch.nn.functional as F

from cyclecorr.ops import correspondence as C
from cyclecorr.ops.coarse_to_fine import argmax_match_coarse_to_fine, cell_bounds


def descriptor_map(b, d, h, w, smooth, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, d, h, w, generator=g, dtype=dtype)
    if smooth:  # neighbouring cells alike, as in real descriptor maps
        x = F.avg_pool2d(F.pad(x, (2, 2, 2, 2), mode="replicate"), 5, 1)
    return F.normalize(x, dim=1)


def explicit_argmax(queries, desc, size, stride):
    full = F.normalize(C.upsample_bilinear(desc, size, stride), dim=1)
    return C.argmax_match(queries, full, stride=1)


def assert_same_matches(points, score, queries, desc, size, stride):
    ref_points, ref_score = explicit_argmax(queries, desc, size, stride)
    assert torch.allclose(score.double(), ref_score.double(), atol=2e-6), (score - ref_score).abs().max()
    # where the best pixel is unique (second best clearly lower), the pixel is the same
    full = F.normalize(C.upsample_bilinear(desc, size, stride), dim=1)
    sim = torch.einsum("bnd,bdhw->bnhw", queries.to(full.dtype), full).flatten(2)
    top2 = sim.topk(2, dim=-1).values
    unique = (top2[..., 0] - top2[..., 1]) > 1e-6
    assert (points == ref_points).all(-1)[unique].all()
    # and everywhere, the chosen pixel's similarity in the explicit map is the maximum
    width = full.shape[-1]
    chosen = sim.gather(-1, (points[..., 1] * width + points[..., 0]).long()[..., None])[..., 0]
    assert torch.allclose(chosen.double(), top2[..., 0].double(), atol=2e-6)


@pytest.mark.parametrize(
    "h, w, size, stride",
    [(5, 7, (40, 56), 8), (5, 7, (37, 50), 8), (6, 9, (23, 34), 4), (4, 4, (4, 4), 1), (3, 5, (24, 40), 8)],
)
@pytest.mark.parametrize("smooth", [False, True])
def test_equals_exhaustive_search(h, w, size, stride, smooth, dtype):
    desc = descriptor_map(2, 16, h, w, smooth, dtype)
    queries = F.normalize(torch.randn(2, 150, 16, generator=torch.Generator().manual_seed(1), dtype=dtype), dim=-1)
    stats = {}
    points, score = argmax_match_coarse_to_fine(queries, desc, size, stride, stats=stats)
    assert points.shape == (2, 150, 2) and score.shape == (2, 150)
    assert_same_matches(points, score, queries, desc, size, stride)
    assert stats["queries"] == 300
    implicit_points, implicit_score = C.argmax_match_upsampled(queries, desc, size, stride)
    assert torch.allclose(score.double(), implicit_score.double(), atol=2e-6)


def test_queries_sampled_from_the_map_find_themselves():
    """A query taken at a pixel of the target map itself is matched to that pixel (similarity 1)."""
    desc = descriptor_map(1, 32, 12, 16, smooth=True)
    pixels = torch.tensor([[[5.0, 9.0], [100.0, 70.0], [64.0, 31.0], [20.0, 85.0]]])  # not in the clamped borders (ties)
    queries = C.sample_descriptors(desc, pixels, stride=8)
    points, score = argmax_match_coarse_to_fine(queries, desc, (96, 128), 8)
    assert torch.allclose(score, torch.ones_like(score), atol=1e-5)
    assert torch.equal(points, pixels)


def test_only_a_few_cells_are_evaluated_on_smooth_maps():
    desc = descriptor_map(1, 16, 30, 40, smooth=True)
    queries = C.sample_descriptors(desc, torch.rand(1, 200, 2) * torch.tensor([319.0, 239.0]), stride=8)
    stats = {}
    argmax_match_coarse_to_fine(queries, desc, (240, 320), 8, stats=stats)
    cells = 31 * 41
    assert stats["cells"] < 0.05 * 200 * cells
    assert stats["exhaustive"] < 10


def test_hard_queries_go_to_the_exhaustive_search_with_the_same_result():
    desc = descriptor_map(1, 16, 6, 8, smooth=False)
    queries = F.normalize(torch.randn(1, 40, 16, generator=torch.Generator().manual_seed(2)), dim=-1)
    queries[0, :5] = -C.sample_descriptors(desc, torch.tensor([[[10.0, 10.0]]]), 8)[0]  # no positive match nearby
    stats = {}
    points, score = argmax_match_coarse_to_fine(queries, desc, (48, 64), 8, max_cells=0, stats=stats)
    assert stats["exhaustive"] == 40  # none certified with zero cells allowed
    assert_same_matches(points, score, queries, desc, (48, 64), 8)


def test_tables_are_reused_and_checked():
    desc = descriptor_map(1, 8, 5, 6, smooth=True)
    tables = cell_bounds(desc, (40, 48), 8)
    queries = C.sample_descriptors(desc, torch.tensor([[[3.0, 4.0]]]), 8)
    a = argmax_match_coarse_to_fine(queries, desc, (40, 48), 8, tables=tables)
    b = argmax_match_coarse_to_fine(queries, desc, (40, 48), 8)
    assert torch.equal(a[0], b[0])
    with pytest.raises(ValueError, match="tables are for size"):
        argmax_match_coarse_to_fine(queries, desc, (39, 48), 8, tables=tables)
    with pytest.raises(ValueError, match="larger than the 5x6 map"):
        cell_bounds(desc, (41, 48), 8)


def test_chunked_pairs_give_the_same_result():
    desc = descriptor_map(1, 16, 8, 10, smooth=False)
    queries = F.normalize(torch.randn(1, 60, 16, generator=torch.Generator().manual_seed(4)), dim=-1)
    big = argmax_match_coarse_to_fine(queries, desc, (64, 80), 8)
    small = argmax_match_coarse_to_fine(queries, desc, (64, 80), 8, max_elements=4000)
    assert torch.equal(big[0], small[0]) and torch.allclose(big[1], small[1])


@pytest.mark.parametrize("h, w, size, stride", [(5, 7, (40, 56), 8), (5, 7, (37, 50), 8), (6, 9, (23, 34), 4), (3, 3, (3, 3), 1)])
def test_upsampled_inverse_norm_equals_the_explicit_norm(h, w, size, stride):
    desc = descriptor_map(2, 24, h, w, smooth=False)
    fast = C.upsampled_inverse_norm(desc, size, stride)
    explicit = C.upsample_bilinear(desc, size, stride).norm(dim=1, keepdim=True).reciprocal()
    assert fast.shape == (2, 1, *size)
    assert torch.allclose(fast, explicit, rtol=1e-5)
    assert (fast >= 1 - 1e-6).all()  # convex combinations of unit vectors are at most unit length
