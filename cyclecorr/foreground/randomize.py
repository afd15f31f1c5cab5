"""Background randomisation: replace the background of images by random textures or other images.

With a fixed camera, the static background tells a descriptor *where in the scene* a pixel is, and
the cycle loss can be solved with that shortcut. Replacing the background of the cycle's images
(each image independently, with a probability) by a random texture or by another image of the set
moved to a random place removes the shortcut. Only pixels change, never their positions, so
keypoints and the ``3 x 3`` maps of the augmentation stay valid, and foreground pixels (mask == 1)
keep their exact values.

Random numbers are drawn (small parameter tensors only) from ``generator`` on its own device, then
moved to the images' device, so a CPU generator gives the same result on any device.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from cyclecorr.utils import check_shape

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


def shifted_replacements(images: torch.Tensor, generator: torch.Generator | None = None,
                         max_angle: float = 180.0, scale_range: tuple[float, float] = (0.8, 1.25),
                         max_shift: float = 0.5, flip: bool = True) -> torch.Tensor:
    """Replacement backgrounds from the batch itself: another image, moved to a random place.

    Image ``i`` gets image ``j != i`` of the batch (itself when ``B == 1``), randomly flipped,
    rotated by up to ``max_angle`` degrees, scaled in ``scale_range`` and shifted by up to
    ``max_shift`` of its size, with reflected borders (no black fill). In a fixed-camera set this
    puts the static scene at a random place, so it no longer encodes position.

    Args:
        images: ``B, 3, H, W``.

    Returns:
        ``B, 3, H, W``.
    """
    from kornia.geometry.transform import get_rotation_matrix2d, warp_affine

    check_shape("images", images, (None, 3, None, None))
    b, _, h, w = images.shape
    device, dtype = images.device, images.dtype
    p = _rand(b, 6, generator=generator)
    if b > 1:  # a random other image: offset 1..B-1
        src = (torch.arange(b) + 1 + (p[:, 0].cpu() * (b - 1)).long().clamp_max(b - 2)) % b
    else:
        src = torch.zeros(1, dtype=torch.long)
    out = images[src.to(device)]
    if flip:
        flipped = (p[:, 1] < 0.5).to(device).view(-1, 1, 1, 1)
        out = torch.where(flipped, out.flip(-1), out)
    p = p.to(device, dtype)
    angle = (2 * p[:, 2] - 1) * max_angle
    lo, hi = math.log(scale_range[0]), math.log(scale_range[1])
    scale = torch.exp(lo + (hi - lo) * p[:, 3]).view(-1, 1).expand(b, 2)
    centre = torch.tensor([(w - 1) / 2, (h - 1) / 2], device=device, dtype=dtype).expand(b, 2)
    M = get_rotation_matrix2d(centre, angle, scale)
    M[:, 0, 2] += (2 * p[:, 4] - 1) * max_shift * w
    M[:, 1, 2] += (2 * p[:, 5] - 1) * max_shift * h
    return warp_affine(out, M, (h, w), mode="bilinear", padding_mode="reflection", align_corners=True)


def randomize_background(images: torch.Tensor, masks: torch.Tensor, replacements: torch.Tensor | None = None,
                         probability: float = 0.5, generator: torch.Generator | None = None,
                         return_applied: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Replace the background of each image, independently with ``probability``.

    Output = ``mask * image + (1 - mask) * replacement`` for the chosen images, the input for the
    others; foreground pixels (mask == 1) keep their exact values, soft mask edges blend. Pixels
    never move, so keypoint coordinates are unaffected.

    Args:
        images: ``B, 3, H, W`` float in [0, 1].
        masks: ``B, 1, H, W`` foreground masks, float in [0, 1] or bool (1 = foreground).
        replacements: ``B, 3, H, W`` backgrounds to paste (for example :func:`shifted_replacements`);
            ``None``: :func:`random_textures`.
        probability: chance that an image gets a new background.
        generator: random generator (its device may differ from the images').
        return_applied: also return the ``B`` bool tensor of the images that changed.

    Returns:
        ``B, 3, H, W`` new tensor (the input is not modified), and ``applied`` when asked.
    """
    check_shape("images", images, (None, 3, None, None))
    b, _, h, w = images.shape
    check_shape("masks", masks, (b, 1, h, w))
    if replacements is not None:
        check_shape("replacements", replacements, (b, 3, h, w))
    if not 0.0 <= probability <= 1.0:
        raise ValueError(f"probability must be in [0, 1], got {probability}")
    applied = (_rand(b, generator=generator) < probability).to(images.device)
    if not bool(applied.any()):
        out = images.clone()
        return (out, applied) if return_applied else out
    if replacements is None:
        replacements = random_textures(b, h, w, generator, images.device, images.dtype)
    m = masks.to(images.dtype).clamp(0.0, 1.0)
    # image * 1 + replacement * 0 == image exactly, so the foreground is untouched
    blended = images * m + replacements.to(images.dtype) * (1.0 - m)
    out = torch.where(applied.view(b, 1, 1, 1), blended, images)
    return (out, applied) if return_applied else out
