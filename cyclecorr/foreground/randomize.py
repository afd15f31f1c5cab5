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

from cyclecorr.checks import check_shape
from cyclecorr.data.textures import _rand, random_textures

# background.replacement: random textures, or shifted copies of other images of the batch
BACKGROUND_REPLACEMENTS = ("textures", "shifted")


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
