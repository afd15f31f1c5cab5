"""Exact nearest neighbours in an upsampled descriptor map, found coarse-to-fine.

The full-resolution descriptor image of a strided model is ``normalize(upsample(desc))``: the
bilinear upsampling (``cyclecorr.ops.correspondence.upsample_bilinear``) of a stride-``s`` unit map
``(D, h, w)``, re-normalised per pixel. Searching it exhaustively costs ``N H W`` similarities per
query set, which on a CPU is many times the network's forward for ``N`` in the thousands.

Bilinear upsampling is linear, so the similarity of a query ``q`` at pixel ``p`` is

    sim(p) = inv(p) * sum_i w_i(p) <q, d_i>,    inv(p) = 1 / ||sum_i w_i(p) d_i||,

a convex combination (weights ``w_i >= 0`` summing to 1) of the coarse similarities of the (up to)
four cells around ``p``, times the inverse norm. Group the pixels by the pair of coarse columns and
rows they interpolate between (a *bilinear cell*; ``(h + 1) x (w + 1)`` of them, the border ones
interpolating an edge cell with itself, see ``bilinear_cell_keys``); inside cell
``c`` the numerator is at most ``m_c``, the largest of its four corner similarities, hence

    sim(p) <= m_c * max_c inv   if m_c > 0,   else  m_c * min_c inv.

(``inv >= 1`` everywhere, as the upsampled vector is a convex combination of unit vectors.)

The search computes the coarse similarities (``N D h w``) and these bounds (``N h w``), evaluates
``sim`` exactly at every pixel of the cell with the largest bound (a lower bound ``s0`` on the
answer), then at every pixel of every cell whose bound exceeds ``s0``. No other cell can hold a
better pixel, so the answer is the exhaustive search's, up to floating-point ties (similarities
equal within ~1e-6). Queries with more than ``max_cells`` such cells (descriptor maps that are
flat around them) go to the exhaustive implicit search (``argmax_match_upsampled``).

Coordinates follow ``docs/conventions.md`` (``x`` right, ``y`` down, pixel centres at integers).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import torch
import torch.nn.functional as F

from cyclecorr.checks import check_shape
from cyclecorr.ops.correspondence import argmax_match_upsampled, bilinear_cell_keys, upsampled_inverse_norm

#: slack on the certificate: bounds and exact values are computed with float32 rounding.
CERTIFY_TOLERANCE = 1e-5


@dataclass(frozen=True)
class _Axis:
    """Bilinear cells along one axis (``n + 1`` keys, see ``bilinear_cell_keys``): ``index (n + 1, S)``
    the output positions of each key (padded with 0), ``weight (n + 1, S)`` their weight of the
    upper neighbour, ``valid (n + 1, S)``."""

    index: torch.Tensor
    weight: torch.Tensor
    valid: torch.Tensor


def _axis(n: int, size: int, stride: int) -> _Axis:
    key, weight = bilinear_cell_keys(n, size, stride)
    counts = torch.bincount(key, minlength=n + 1)
    slots = max(int(counts.max()), 1) if size else 1
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(size) - start[key]  # keys are sorted along the axis
    index = torch.zeros(n + 1, slots, dtype=torch.long)
    w = torch.zeros(n + 1, slots)
    valid = torch.zeros(n + 1, slots, dtype=torch.bool)
    index[key, slot] = torch.arange(size)
    w[key, slot] = weight
    valid[key, slot] = True
    return _Axis(index, w, valid)


@lru_cache(maxsize=32)
def _axes(h: int, w: int, size: tuple[int, int], stride: int, device: str) -> tuple[_Axis, _Axis]:
    rows, cols = _axis(h, size[0], stride), _axis(w, size[1], stride)
    move = lambda a: _Axis(*(t.to(device) for t in (a.index, a.weight, a.valid)))  # noqa: E731
    return move(rows), move(cols)


@dataclass
class CellBounds:
    """Per-image tables of the coarse-to-fine search for a ``(B, D, h, w)`` map upsampled to ``size``.

    ``inverse_norm (B, 1, H, W)``; ``cell_inverse_norm (B, C, Sy, Sx)`` the inverse norm of the
    pixels of each of the ``C = (h + 1) (w + 1)`` cells (0 on padding); ``pad (C, Sy, Sx)`` 0 on
    pixels, ``-inf`` on padding; ``inv_max (B, C)`` per cell (0 for cells without pixels).
    """

    size: tuple[int, int]
    stride: int
    inverse_norm: torch.Tensor
    cell_inverse_norm: torch.Tensor
    pad: torch.Tensor
    inv_max: torch.Tensor
    rows: _Axis
    cols: _Axis


def cell_bounds(
    desc: torch.Tensor, size: tuple[int, int], stride: int, inverse_norm: torch.Tensor | None = None
) -> CellBounds:
    """The tables ``argmax_match_coarse_to_fine`` needs for one descriptor map (compute once per
    image and reuse for every query set matched against it).

    Args:
        desc: ``(B, D, h, w)`` unit descriptor map of stride ``stride``.
        size: ``(H, W)`` of the full-resolution image (at most ``(h * stride, w * stride)``).
        inverse_norm: ``upsampled_inverse_norm(desc, size, stride)`` when already computed.
    """
    check_shape("desc", desc, (None, None, None, None))
    b, _, h, w = desc.shape
    big_h, big_w = size
    if big_h > h * stride or big_w > w * stride:
        raise ValueError(f"size {tuple(size)} is larger than the {h}x{w} map times stride {stride}")
    inv = upsampled_inverse_norm(desc, size, stride) if inverse_norm is None else inverse_norm
    check_shape("inverse_norm", inv, (b, 1, big_h, big_w))
    rows, cols = _axes(h, w, (big_h, big_w), stride, str(desc.device))
    sy, sx = rows.index.shape[1], cols.index.shape[1]
    # (B, h+1, Sy, w+1, Sx) -> (B, C, Sy, Sx): every cell's pixels as a small padded grid
    grid = inv[:, 0][:, rows.index][:, :, :, cols.index]
    valid = rows.valid[:, :, None, None] & cols.valid[None, None]
    grid = grid.permute(0, 1, 3, 2, 4).reshape(b, -1, sy, sx)
    valid = valid.permute(0, 2, 1, 3).reshape(-1, sy, sx)
    grid = grid * valid
    pad = torch.zeros(valid.shape, device=desc.device).masked_fill(~valid, float("-inf"))
    inv_max = grid.flatten(2).amax(2)  # 0 for cells without pixels
    return CellBounds((big_h, big_w), stride, inv, grid, pad, inv_max, rows, cols)


def _refine(padded: torch.Tensor, query: torch.Tensor, cells: torch.Tensor, tables: CellBounds, image: int, w: int):
    """Exact similarities at every pixel of the given cells: best value and its pixel per row.

    ``padded (M, (h + 2) (w + 2))`` replicate-padded coarse similarities of M queries; row ``r``
    evaluates cell ``cells[r]`` for query ``query[r]``. Returns ``best (R,)`` and ``(x, y) (R, 2)``.
    """
    rows, cols = tables.rows, tables.cols
    cy, cx = cells // (w + 1), cells % (w + 1)
    wp = w + 2
    corner = torch.stack([cy * wp + cx, cy * wp + cx + 1, (cy + 1) * wp + cx, (cy + 1) * wp + cx + 1], -1)
    s = padded[query[:, None], corner]  # (R, 4): corners 00, 01, 10, 11
    lx, ly = cols.weight[cx], rows.weight[cy]  # (R, Sx), (R, Sy)
    top = s[:, 0:1] * (1 - lx) + s[:, 1:2] * lx
    bottom = s[:, 2:3] * (1 - lx) + s[:, 3:4] * lx
    num = top[:, None, :] * (1 - ly)[:, :, None] + bottom[:, None, :] * ly[:, :, None]  # (R, Sy, Sx)
    value = num * tables.cell_inverse_norm[image, cells] + tables.pad[cells]
    sx = value.shape[-1]
    best, flat = value.flatten(1).max(1)
    y = rows.index[cy, flat // sx]
    x = cols.index[cx, flat % sx]
    return best, torch.stack([x, y], -1)


def argmax_match_coarse_to_fine(
    queries: torch.Tensor,
    desc: torch.Tensor,
    size: tuple[int, int],
    stride: int,
    tables: CellBounds | None = None,
    max_cells: int = 256,
    max_elements: int = 2**25,
    stats: dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest neighbour of each query in ``normalize(upsample(desc))`` at ``size``: the result of
    ``argmax_match_upsampled`` (and of ``argmax_match`` on the explicit map), found by evaluating
    only the cells whose bound could hold the best pixel (see the module docstring).

    Args:
        queries: ``(B, N, D)`` unit descriptors.
        desc: ``(B, D, h, w)`` unit descriptor map of stride ``stride``.
        size: ``(H, W)`` of the full-resolution image.
        tables: ``cell_bounds(desc, size, stride)`` when already computed (one per image).
        max_cells: queries with more candidate cells go to the exhaustive search.
        max_elements: bounds the temporary tensors (as in ``argmax_match``).
        stats: if given, filled with counts: ``queries``, ``cells`` (candidate cells evaluated),
            ``exhaustive`` (queries searched exhaustively).

    Returns:
        points ``(B, N, 2)`` ``(x, y)`` in full-resolution pixels, cosine similarity ``(B, N)``.
    """
    check_shape("queries", queries, (None, None, None))
    check_shape("desc", desc, (queries.shape[0], queries.shape[2], None, None))
    b, n = queries.shape[:2]
    h, w = desc.shape[-2:]
    tables = cell_bounds(desc, size, stride) if tables is None else tables
    if tuple(tables.size) != tuple(size) or tables.stride != stride:
        raise ValueError(f"tables are for size {tables.size} stride {tables.stride}, not {tuple(size)} stride {stride}")
    dev = desc.device
    points = torch.zeros(b, n, 2, dtype=torch.float32, device=dev)
    score = torch.full((b, n), float("-inf"), device=dev)
    counts = {"queries": b * n, "cells": 0, "exhaustive": 0}
    slots = tables.pad[0].numel()
    chunk = max(1, max_elements // max(4 * (h + 2) * (w + 2), 1))
    left: list[tuple[int, torch.Tensor]] = []
    for i in range(b):  # per image of the batch, then chunks of queries: never a loop per keypoint
        for start in range(0, n, chunk):
            idx = torch.arange(start, min(start + chunk, n), device=dev)
            m = len(idx)
            sim = (queries[i, idx].to(desc.dtype) @ desc[i].flatten(1)).float()  # (M, h*w)
            padded = F.pad(sim.view(m, 1, h, w), (1, 1, 1, 1), mode="replicate")[:, 0]  # (M, h+2, w+2)
            across = torch.maximum(padded[:, :, :-1], padded[:, :, 1:])  # (M, h+2, w+1)
            peak = torch.maximum(across[:, :-1], across[:, 1:]).reshape(m, -1)  # largest corner per cell (M, C)
            # For positive peaks the bound is peak * max inv; cells with peak <= 0 (bound <= 0) and
            # cells without pixels (inv_max 0) can only matter when the answer is <= 0: such
            # queries go to the exhaustive search below.
            bound = peak * tables.inv_max[i]
            padded = padded.reshape(m, -1)
            rows = torch.arange(m, device=dev)
            seed, _ = _refine(padded, rows, bound.argmax(1), tables, i, w)  # a lower bound on the answer
            query, cell = (bound > (seed - CERTIFY_TOLERANCE)[:, None]).nonzero(as_tuple=True)
            many = (torch.bincount(query, minlength=m) > max_cells) | (seed <= CERTIFY_TOLERANCE)
            if many.any():
                left.append((i, idx[many]))
                keep_pair = ~many[query]
                query, cell = query[keep_pair], cell[keep_pair]
            counts["cells"] += len(cell)
            best = torch.full((m,), float("-inf"), device=dev)
            winner = torch.zeros(m, 2, dtype=torch.long, device=dev)
            step = max(1, max_elements // (8 * slots))
            for c0 in range(0, len(cell), step):  # chunks of (query, cell) pairs
                q, c = query[c0 : c0 + step], cell[c0 : c0 + step]
                value, pixel = _refine(padded, q, c, tables, i, w)
                best_so_far = best.scatter_reduce(0, q, value, reduce="amax")
                # the pair holding each query's maximum (the first of equal values)
                order = torch.arange(len(q), device=dev)
                mine = value >= best_so_far[q]
                first = torch.full((m,), len(q), dtype=torch.long, device=dev)
                first = first.scatter_reduce(0, q[mine], order[mine], reduce="amin")
                improved = first < len(q)
                winner[improved] = pixel[first[improved]]
                best = best_so_far
            keep = idx[~many]
            points[i, keep] = winner[~many].float()
            score[i, keep] = best[~many]
    for i, mine in left:  # flat neighbourhoods: the exhaustive implicit search
        counts["exhaustive"] += len(mine)
        for s0 in range(0, len(mine), 4096):
            part = mine[s0 : s0 + 4096]
            pts, sc = argmax_match_upsampled(
                queries[i, part][None], desc[i : i + 1], size, stride, tables.inverse_norm[i : i + 1],
                max_elements=max_elements,
            )
            points[i, part] = pts[0]
            score[i, part] = sc[0]
    if stats is not None:
        stats.update(counts)
    return points, score
