"""Random procedural textures (noise, stripes, blobs) as image tensors.

Used by the collage scenes (``cyclecorr.data.collage``) and by background randomisation
(``cyclecorr.foreground.randomize``, which re-exports :func:`random_textures`); they live here, in
``data``, so that ``data`` never imports ``foreground`` (``docs/architecture.md``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

TEXTURE_KINDS = ("noise", "stripes", "blobs")


def _rand(*shape: int, generator: torch.Generator | None) -> torch.Tensor:
    device = generator.device if generator is not None else torch.device("cpu")
    return torch.rand(*shape, generator=generator, device=device)


def _grid(height: int, width: int, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    y = torch.arange(height, device=device, dtype=dtype).view(1, height, 1)
    x = torch.arange(width, device=device, dtype=dtype).view(1, 1, width)
    return x, y


def _noise(n: int, height: int, width: int, generator, device, dtype) -> torch.Tensor:
    """Multi-octave value noise in colour: random grids upsampled bilinearly and summed."""
    out = torch.zeros(n, 3, height, width, device=device, dtype=dtype)
    first = 2 + int(_rand(1, generator=generator).item() * 3)  # coarsest grid 2..4 cells
    for octave in range(4):
        cells = first * 2 ** octave
        grid = _rand(n, 3, cells, max(1, round(cells * width / height)), generator=generator)
        out += F.interpolate(grid.to(device, dtype), size=(height, width), mode="bilinear",
                             align_corners=False) / 2 ** octave
    lo = out.amin(dim=(1, 2, 3), keepdim=True)
    hi = out.amax(dim=(1, 2, 3), keepdim=True)
    return (out - lo) / (hi - lo).clamp_min(1e-6)


def _stripes(n: int, height: int, width: int, generator, device, dtype) -> torch.Tensor:
    """Sine or square gratings of random angle, frequency and phase between two random colours."""
    p = _rand(n, 5, generator=generator).to(device, dtype)
    colours = _rand(n, 2, 3, generator=generator).to(device, dtype)
    angle = p[:, 0] * math.pi
    freq = 2.0 + p[:, 1] * 18.0  # periods per long side
    phase = p[:, 2] * 2 * math.pi
    x, y = _grid(height, width, device, dtype)
    u = x * torch.cos(angle).view(-1, 1, 1) + y * torch.sin(angle).view(-1, 1, 1)
    s = 0.5 + 0.5 * torch.sin(2 * math.pi * freq.view(-1, 1, 1) * u / max(height, width) + phase.view(-1, 1, 1))
    square = (p[:, 3] < 0.5).view(-1, 1, 1)
    s = torch.where(square, (s > 0.5).to(dtype), s).unsqueeze(1)  # n,1,H,W
    return colours[:, 0, :, None, None] + (colours[:, 1, :, None, None] - colours[:, 0, :, None, None]) * s


def _blobs(n: int, height: int, width: int, generator, device, dtype, k: int = 12) -> torch.Tensor:
    """Soft-edged colour discs of random position, size and colour, painted over a random base colour."""
    p = _rand(n, k, 3, generator=generator).to(device, dtype)
    colours = _rand(n, k + 1, 3, generator=generator).to(device, dtype)
    long_side = max(height, width)
    cx, cy = p[..., 0] * (width - 1), p[..., 1] * (height - 1)
    radius = (0.03 + 0.2 * p[..., 2]) * long_side
    x, y = _grid(height, width, device, dtype)
    out = colours[:, 0, :, None, None].expand(n, 3, height, width)
    for j in range(k):  # painter's order: later discs cover earlier ones
        d = torch.sqrt((x - cx[:, j, None, None]) ** 2 + (y - cy[:, j, None, None]) ** 2)
        r = radius[:, j, None, None]
        alpha = torch.sigmoid((r - d) / (0.15 * r + 1.0)).unsqueeze(1)
        out = out + alpha * (colours[:, j + 1, :, None, None] - out)
    return out


def random_textures(batch: int, height: int, width: int, generator: torch.Generator | None = None,
                    device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                    kinds: tuple[str, ...] = TEXTURE_KINDS) -> torch.Tensor:
    """``B, 3, H, W`` random textures in [0, 1], each of a kind drawn uniformly from ``kinds``.

    Kinds: ``"noise"`` (multi-octave colour value noise), ``"stripes"`` (sine or square gratings),
    ``"blobs"`` (soft colour blobs).
    """
    unknown = set(kinds) - set(TEXTURE_KINDS)
    if not kinds or unknown:
        raise ValueError(f"kinds must be a non-empty subset of {TEXTURE_KINDS}, got {kinds}")
    device = torch.device(device) if device is not None else torch.device("cpu")
    makers = {"noise": _noise, "stripes": _stripes, "blobs": _blobs}
    choice = (_rand(batch, generator=generator) * len(kinds)).long().clamp_max(len(kinds) - 1).cpu()
    out = torch.empty(batch, 3, height, width, device=device, dtype=dtype)
    for i, kind in enumerate(kinds):
        idx = (choice == i).nonzero().flatten()
        if len(idx):
            out[idx.to(device)] = makers[kind](len(idx), height, width, generator, device, dtype)
    return out.clamp_(0.0, 1.0)
