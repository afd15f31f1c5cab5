"""Correspondence operations on dense descriptor maps.

Pure tensor functions, batched over images ``B`` and query points ``N``; they know no model.
Coordinate conventions are in ``docs/conventions.md``: points are ``(x, y)`` input-image pixels,
``(0, 0)`` the centre of the top-left pixel; a stride-``s`` map's cell ``i`` is centred at input
pixel ``s * i + (s - 1) / 2``.

The matching distribution of a query descriptor ``d`` over a descriptor map ``D_B`` is
``P(x, y) = softmax_xy(<d, D_B[x, y]> / tau)`` (cosine similarity of unit vectors); its spatial
expectation is the predicted location and its variance the (un)certainty.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from cyclecorr.checks import check_shape

VARIANCE_UNITS = ("cells", "pixels", "normalized")

# The softmax temperature ``tau`` of the paper: the training default (``loss.temperature``) and the
# matching temperature of a model file that stores none (files written before models carried it).
DEFAULT_TEMPERATURE = 0.03


class MatchDistribution(NamedTuple):
    """Result of matching ``N`` query descriptors against a descriptor map.

    prob: ``(B, N, h, w)`` probabilities (sum to 1 over ``h, w``).
    mean: ``(B, N, 2)`` spatial expectation ``(x, y)`` in input pixels.
    var: ``(B, N, 2)`` variances ``(sigma_x^2, sigma_y^2)`` in input pixels squared.
    """

    prob: torch.Tensor
    mean: torch.Tensor
    var: torch.Tensor


def _at_least_float32(dtype: torch.dtype) -> torch.dtype:
    """float32 for half precision and float32, float64 for float64: what the softmax and the
    re-normalisation of the expected descriptor compute in."""
    return torch.promote_types(dtype, torch.float32)


def cell_to_pixel(cells: torch.Tensor, stride: int) -> torch.Tensor:
    """Map coordinates in units of a stride-``stride`` map's cells to input pixels."""
    return cells * stride + (stride - 1) / 2.0


def pixel_to_cell(points: torch.Tensor, stride: int) -> torch.Tensor:
    """Map input-pixel coordinates to (fractional) cell coordinates of a stride-``stride`` map."""
    return (points - (stride - 1) / 2.0) / stride


def cell_centers(h: int, w: int, stride: int, device=None, dtype=torch.float32):
    """Input-pixel centres of a ``h x w`` stride-``stride`` map: ``xs (w,)`` and ``ys (h,)``."""
    xs = cell_to_pixel(torch.arange(w, device=device, dtype=dtype), stride)
    ys = cell_to_pixel(torch.arange(h, device=device, dtype=dtype), stride)
    return xs, ys


def sample_descriptors(
    desc: torch.Tensor, points: torch.Tensor, stride: int = 1, normalize: bool = True
) -> torch.Tensor:
    """Bilinearly sample descriptors at sub-pixel points.

    Args:
        desc: ``(B, D, h, w)`` descriptor map of stride ``stride``.
        points: ``(B, N, 2)`` points ``(x, y)`` in input pixels. Points beyond the outermost cell
            centres take the border value.
        stride: the map's output stride relative to the input image.
        normalize: re-normalise the interpolated vectors to unit length.

    Returns:
        ``(B, N, D)`` descriptors.
    """
    check_shape("desc", desc, (None, None, None, None))
    check_shape("points", points, (desc.shape[0], None, 2))
    _, _, h, w = desc.shape
    cells = pixel_to_cell(points.to(desc.dtype), stride)
    # grid_sample with align_corners=True puts -1 / +1 on the first / last cell centre.
    scale = cells.new_tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)])
    grid = (cells * scale - 1.0).unsqueeze(2)  # B, N, 1, 2
    out = F.grid_sample(desc, grid, mode="bilinear", padding_mode="border", align_corners=True)
    out = out.squeeze(3).transpose(1, 2)  # B, N, D
    return F.normalize(out, dim=-1) if normalize else out


def similarity_heatmap(queries: torch.Tensor, desc: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of ``N`` unit query descriptors with every cell of a map.

    Args:
        queries: ``(B, N, D)`` unit descriptors.
        desc: ``(B, D, h, w)`` unit descriptor map.

    Returns:
        ``(B, N, h, w)`` similarities in ``[-1, 1]``.
    """
    check_shape("queries", queries, (None, None, None))
    check_shape("desc", desc, (queries.shape[0], queries.shape[2], None, None))
    b, d, h, w = desc.shape
    sim = torch.bmm(queries, desc.reshape(b, d, h * w))
    return sim.reshape(b, queries.shape[1], h, w)


def heatmap_softmax(
    similarity: torch.Tensor, temperature: float = DEFAULT_TEMPERATURE, allowed: torch.Tensor | None = None
) -> torch.Tensor:
    """Temperature softmax over the cells: ``(B, N, h, w) -> (B, N, h, w)``, computed in float32
    (half-precision similarities included), or in float64 for float64 similarities.

    Args:
        similarity: ``(B, N, h, w)`` similarities.
        temperature: softmax temperature ``tau``.
        allowed: optional bool mask broadcastable to ``(B, N, h, w)``: cells outside it get
            probability 0. A row with no allowed cell uses every cell (it is never all zero).
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    b, n, h, w = similarity.shape
    logits = similarity.to(_at_least_float32(similarity.dtype)).reshape(b, n, h * w) / temperature
    if allowed is not None:
        if allowed.dtype != torch.bool:
            raise TypeError(f"allowed must be a bool tensor, got {allowed.dtype}")
        allowed = allowed.expand(b, n, h, w).reshape(b, n, h * w)
        allowed = allowed | ~allowed.any(dim=-1, keepdim=True)
        logits = logits.masked_fill(~allowed, -math.inf)
    return torch.softmax(logits, dim=-1).reshape(b, n, h, w)


def spatial_expectation(prob: torch.Tensor, stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Spatial expectation and variance of distributions over a stride-``stride`` map.

    Args:
        prob: ``(B, N, h, w)`` probabilities.
        stride: output stride of the map (cell centres as in ``cell_to_pixel``).

    Returns:
        mean ``(B, N, 2)`` ``(x, y)`` in input pixels, and var ``(B, N, 2)``
        ``(sigma_x^2, sigma_y^2)`` in input pixels squared.
    """
    check_shape("prob", prob, (None, None, None, None))
    h, w = prob.shape[-2:]
    xs, ys = cell_centers(h, w, stride, device=prob.device, dtype=prob.dtype)
    px = prob.sum(dim=-2)  # B, N, w: marginal over columns
    py = prob.sum(dim=-1)  # B, N, h
    mx = (px * xs).sum(-1)
    my = (py * ys).sum(-1)
    # Central second moments: no E[x^2] - E[x]^2 cancellation.
    vx = (px * (xs - mx.unsqueeze(-1)) ** 2).sum(-1)
    vy = (py * (ys - my.unsqueeze(-1)) ** 2).sum(-1)
    return torch.stack([mx, my], dim=-1), torch.stack([vx, vy], dim=-1)


def expected_descriptor(prob: torch.Tensor, desc: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """Probability-weighted mean descriptor of a map, re-normalised to unit length (in float32, or
    float64 for a float64 map).

    Args:
        prob: ``(B, N, h, w)`` probabilities.
        desc: ``(B, D, h, w)`` descriptor map.

    Returns:
        ``(B, N, D)`` expected descriptors.
    """
    check_shape("prob", prob, (None, None, None, None))
    check_shape("desc", desc, (prob.shape[0], None, prob.shape[2], prob.shape[3]))
    b, d, h, w = desc.shape
    out = torch.bmm(prob.reshape(b, -1, h * w).to(desc.dtype), desc.reshape(b, d, h * w).transpose(1, 2))
    return F.normalize(out.to(_at_least_float32(out.dtype)), dim=-1) if normalize else out


def match_distribution(
    queries: torch.Tensor,
    desc: torch.Tensor,
    stride: int = 1,
    temperature: float = DEFAULT_TEMPERATURE,
    allowed: torch.Tensor | None = None,
) -> MatchDistribution:
    """Matching distribution of ``(B, N, D)`` queries over a ``(B, D, h, w)`` map, with its
    spatial expectation and variance (see ``MatchDistribution``); ``allowed`` restricts the cells
    as in :func:`heatmap_softmax`."""
    prob = heatmap_softmax(similarity_heatmap(queries, desc), temperature, allowed)
    mean, var = spatial_expectation(prob, stride)
    return MatchDistribution(prob, mean, var)


def check_variance_unit(unit: str) -> None:
    """``ValueError`` unless ``unit`` is one of ``VARIANCE_UNITS``."""
    if unit not in VARIANCE_UNITS:
        raise ValueError(f"unknown variance unit {unit!r}; choose one of {', '.join(VARIANCE_UNITS)}")


def variance_in_unit(var_px: torch.Tensor, unit: str, stride: int, image_size: tuple[int, int]) -> torch.Tensor:
    """Convert variances from input pixels squared to ``unit``.

    Args:
        var_px: ``(..., 2)`` variances ``(sigma_x^2, sigma_y^2)`` in input pixels squared.
        unit: ``"cells"`` (stride cells squared), ``"pixels"`` or ``"normalized"`` (coordinates
            scaled so the image spans ``[-1, 1]``).
        stride: the map's stride (for ``"cells"``).
        image_size: ``(H, W)`` of the input image (for ``"normalized"``).
    """
    if unit == "pixels":
        return var_px
    if unit == "cells":
        return var_px / float(stride) ** 2
    check_variance_unit(unit)  # the one unit left: normalized
    h, w = image_size
    scale = var_px.new_tensor([(2.0 / max(w - 1, 1)) ** 2, (2.0 / max(h - 1, 1)) ** 2])
    return var_px * scale


def argmax_match(
    queries: torch.Tensor, desc: torch.Tensor, stride: int = 1, max_elements: int = 2**25
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest neighbour (highest cosine similarity) of each query in a descriptor map.

    Processes the queries in chunks so that at most ``max_elements`` similarities exist at once,
    which keeps full-resolution maps (e.g. 1024 x 768 pixels) within memory.

    Args:
        queries: ``(B, N, D)`` unit descriptors.
        desc: ``(B, D, h, w)`` unit descriptor map of stride ``stride``.

    Returns:
        points ``(B, N, 2)`` ``(x, y)`` in input pixels of the best cells, and their similarity
        ``(B, N)``.
    """
    check_shape("queries", queries, (None, None, None))
    check_shape("desc", desc, (queries.shape[0], queries.shape[2], None, None))
    b, d, h, w = desc.shape
    n = queries.shape[1]
    flat = desc.reshape(b, d, h * w)
    chunk = max(1, max_elements // max(b * h * w, 1))
    scores, indices = [], []
    for start in range(0, n, chunk):  # chunks of queries, not a loop per keypoint
        sim = torch.bmm(queries[:, start : start + chunk].to(flat.dtype), flat)
        s, i = sim.max(dim=-1)
        scores.append(s)
        indices.append(i)
    score = torch.cat(scores, 1) if scores else queries.new_zeros(b, 0)
    index = torch.cat(indices, 1) if indices else torch.zeros(b, 0, dtype=torch.long, device=desc.device)
    cells = torch.stack([index % w, index // w], dim=-1).to(torch.float32)
    return cell_to_pixel(cells, stride), score.float()


def upsample_bilinear(maps: torch.Tensor, size: tuple[int, int], stride: int) -> torch.Tensor:
    """Bilinear upsampling of a stride-``stride`` map ``(B, C, h, w)`` to ``(B, C, H, W)`` that puts
    cell ``j`` at pixel ``stride * j + (stride - 1) / 2`` (exact integer factor, then crop)."""
    h, w = size
    up = F.interpolate(maps, scale_factor=float(stride), mode="bilinear", align_corners=False)
    return up[..., :h, :w]


def bilinear_cell_keys(n: int, size: int, stride: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Along one axis of ``upsample_bilinear``: which pair of coarse positions each output pixel
    interpolates between, and with which weight.

    With the coarse axis padded by one replicated position on each side (``n + 2`` positions),
    output pixel ``x`` is ``(1 - weight[x]) * padded[key[x]] + weight[x] * padded[key[x] + 1]``,
    ``key`` in ``[0, n]``: key 0 and key ``n`` are the borders, where both neighbours are the same
    edge cell (PyTorch clamps there). Returns ``key (size,)`` long and ``weight (size,)`` float32.
    """
    # PyTorch (align_corners=False, scale_factor=stride): source = (x + 0.5) / s - 0.5, clamped at 0.
    src = (torch.arange(size, dtype=torch.float64, device=device) + 0.5) / stride - 0.5
    key = (src.floor().long() + 1).clamp(0, n)
    weight = (src.clamp(0, n - 1) - (key - 1).clamp(0, n - 1)).clamp(0, 1)
    return key, weight.float()


def upsampled_inverse_norm(desc: torch.Tensor, size: tuple[int, int], stride: int) -> torch.Tensor:
    """``1 / ||upsample(desc)||`` per pixel, ``(B, 1, H, W)``: what re-normalising a bilinearly
    upsampled unit descriptor map divides by.

    Computed without the ``(B, D, H, W)`` upsampled map: the upsampled descriptor at a pixel is
    ``sum_i c_i d_i`` over the four coarse corners of its cell, so its squared norm is
    ``sum_ij c_i c_j <d_i, d_j>``, from ten dot-product maps of the ``(h + 1) x (w + 1)`` cells."""
    b, _, h, w = desc.shape
    big_h, big_w = size
    d = F.pad(desc.float(), (1, 1, 1, 1), mode="replicate")  # (B, D, h+2, w+2)
    corners = [d[..., :-1, :-1], d[..., :-1, 1:], d[..., 1:, :-1], d[..., 1:, 1:]]  # 00, 01, 10, 11
    pairs = [(i, j) for i in range(4) for j in range(i, 4)]
    gram = torch.stack([(corners[i] * corners[j]).sum(1) for i, j in pairs], 1)  # (B, 10, h+1, w+1)
    ky, wy = bilinear_cell_keys(h, big_h, stride, desc.device)
    kx, wx = bilinear_cell_keys(w, big_w, stride, desc.device)
    # c_i = a_y(i) a_x(i): corners 0, 1 are the upper row, 0, 2 the left column, so each product
    # c_i c_j separates into a row factor and a column factor; the column sum is one matmul.
    ay = torch.stack([1 - wy, 1 - wy, wy, wy])  # (4, H)
    ax = torch.stack([1 - wx, wx, 1 - wx, wx])  # (4, W)
    factor = torch.tensor([1.0 if i == j else 2.0 for i, j in pairs], device=desc.device)
    row = torch.stack([ay[i] * ay[j] for i, j in pairs]) * factor[:, None]  # (10, H)
    col = torch.stack([ax[i] * ax[j] for i, j in pairs])  # (10, W)
    t = gram[:, :, ky] * row[None, :, :, None]  # (B, 10, H, w+1)
    spread = torch.zeros(len(pairs), w + 1, big_w, device=desc.device)
    spread[:, kx, torch.arange(big_w, device=desc.device)] = col  # column factor at its cell
    sq = t.permute(0, 2, 1, 3).reshape(b, big_h, -1) @ spread.reshape(-1, big_w)  # (B, H, W)
    return sq.clamp(min=1e-24).rsqrt()[:, None]


def argmax_match_upsampled(
    queries: torch.Tensor,
    desc: torch.Tensor,
    size: tuple[int, int],
    stride: int,
    inverse_norm: torch.Tensor | None = None,
    max_elements: int = 2**25,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``argmax_match`` over the *full-resolution* map ``normalize(upsample(desc))`` without
    building it: upsampling is linear, so the similarity at every pixel is the upsampled
    coarse similarity divided by the norm of the upsampled descriptors. Costs ``N D h w + N H W``
    instead of ``N D H W`` and gives the same matches.

    Args:
        queries: ``(B, N, D)`` unit descriptors.
        desc: ``(B, D, h, w)`` unit descriptor map of stride ``stride``.
        size: ``(H, W)`` of the full-resolution image.
        inverse_norm: ``upsampled_inverse_norm(desc, size, stride)`` when already computed.

    Returns:
        points ``(B, N, 2)`` in input pixels and their cosine similarity ``(B, N)``.
    """
    check_shape("queries", queries, (None, None, None))
    check_shape("desc", desc, (queries.shape[0], queries.shape[2], None, None))
    b, _, h, w = desc.shape
    big_h, big_w = size
    inv = upsampled_inverse_norm(desc, size, stride) if inverse_norm is None else inverse_norm
    n = queries.shape[1]
    chunk = max(1, max_elements // max(b * big_h * big_w, 1))
    scores, indices = [], []
    for start in range(0, n, chunk):  # chunks of queries, not a loop per keypoint
        sim = similarity_heatmap(queries[:, start : start + chunk].to(desc.dtype), desc).float()
        full = upsample_bilinear(sim, size, stride) * inv
        s, i = full.flatten(2).max(dim=-1)
        scores.append(s)
        indices.append(i)
    score = torch.cat(scores, 1) if scores else queries.new_zeros(b, 0)
    index = torch.cat(indices, 1) if indices else torch.zeros(b, 0, dtype=torch.long, device=desc.device)
    points = torch.stack([index % big_w, index // big_w], dim=-1).to(torch.float32)
    return points, score.float()
