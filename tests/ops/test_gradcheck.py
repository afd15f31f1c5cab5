"""``torch.autograd.gradcheck`` (float64, small shapes) on the differentiable correspondence ops:
the analytic gradients the losses train with equal finite differences.

``cyclecorr.ops.coarse_to_fine`` has no op here: it is an argmax search (pixel indices, and the
scores of the winners, computed in float32 for inference), never on a gradient path.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch.autograd import gradcheck

from cyclecorr.ops import correspondence as C

S = 8  # stride of the maps


def generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def unit_map(b=2, d=5, h=3, w=4, seed=0) -> torch.Tensor:
    return F.normalize(torch.randn(b, d, h, w, generator=generator(seed), dtype=torch.float64), dim=1)


def unit_queries(b=2, n=3, d=5, seed=1) -> torch.Tensor:
    return F.normalize(torch.randn(b, n, d, generator=generator(seed), dtype=torch.float64), dim=-1)


def probabilities(b=2, n=3, h=3, w=4, seed=2) -> torch.Tensor:
    logits = torch.randn(b, n, h * w, generator=generator(seed), dtype=torch.float64)
    return torch.softmax(logits, -1).reshape(b, n, h, w)


def leaf(t: torch.Tensor) -> torch.Tensor:
    return t.detach().clone().requires_grad_(True)


def test_similarity_heatmap():
    assert gradcheck(C.similarity_heatmap, (leaf(unit_queries()), leaf(unit_map())))


@pytest.mark.parametrize("temperature", [0.03, 0.5])
def test_heatmap_softmax(temperature):
    similarity = leaf(torch.rand(2, 3, 3, 4, generator=generator(3), dtype=torch.float64) * 2 - 1)
    assert gradcheck(lambda s: C.heatmap_softmax(s, temperature), (similarity,))


def test_heatmap_softmax_restricted_to_allowed_cells():
    similarity = leaf(torch.rand(2, 3, 3, 4, generator=generator(4), dtype=torch.float64) * 2 - 1)
    allowed = torch.rand(2, 3, 3, 4, generator=generator(5)) > 0.4
    allowed[0, 0] = False  # a row without an allowed cell uses every cell
    assert gradcheck(lambda s: C.heatmap_softmax(s, 0.2, allowed), (similarity,))


@pytest.mark.parametrize("stride", [1, S])
def test_spatial_expectation_and_variance(stride):
    assert gradcheck(lambda p: C.spatial_expectation(p, stride), (leaf(probabilities()),))


@pytest.mark.parametrize("normalize", [True, False])
def test_expected_descriptor(normalize):
    assert gradcheck(lambda p, d: C.expected_descriptor(p, d, normalize), (leaf(probabilities()), leaf(unit_map())))


@pytest.mark.parametrize("temperature", [0.1, 0.5])
def test_match_distribution(temperature):
    """Probabilities, spatial expectation and variance of the matching distribution, with respect
    to the queries and to the map (the cycle's two matching steps are this op)."""

    def f(queries, desc):
        return tuple(C.match_distribution(queries, desc, S, temperature))

    assert gradcheck(f, (leaf(unit_queries()), leaf(unit_map())))


@pytest.mark.parametrize("normalize", [True, False])
def test_sample_descriptors(normalize):
    """With respect to the map and to the points (inside the map, off the cell centres, where the
    bilinear weights have kinks)."""
    cells = torch.tensor([[[0.3, 0.6], [1.7, 1.2], [2.45, 0.35]], [[0.55, 1.8], [2.2, 0.1], [1.35, 1.65]]],
                         dtype=torch.float64)
    points = C.cell_to_pixel(cells, S)
    assert gradcheck(lambda d, p: C.sample_descriptors(d, p, S, normalize), (leaf(unit_map()), leaf(points)))


@pytest.mark.parametrize("unit", C.VARIANCE_UNITS)
def test_variance_in_unit(unit):
    var = leaf(torch.rand(2, 3, 2, generator=generator(6), dtype=torch.float64) * 50)
    assert gradcheck(lambda v: C.variance_in_unit(v, unit, S, (24, 32)), (var,))


@pytest.mark.parametrize("size", [(24, 32), (21, 30)])
def test_upsample_bilinear(size):
    assert gradcheck(lambda m: C.upsample_bilinear(m, size, S), (leaf(unit_map(b=1, d=2)),))


def test_the_ops_keep_float64():
    """gradcheck needs float64 all the way through: the softmax and the re-normalisation of the
    expected descriptor compute in float32 for float32 and half-precision inputs, float64 for float64."""
    desc, queries = unit_map(), unit_queries()
    dist = C.match_distribution(queries, desc, S, 0.1)
    assert dist.prob.dtype == dist.mean.dtype == dist.var.dtype == torch.float64
    assert C.expected_descriptor(dist.prob, desc).dtype == torch.float64
    for half in (torch.float16, torch.bfloat16):
        assert C.heatmap_softmax(torch.zeros(1, 1, 2, 2, dtype=half)).dtype == torch.float32
