"""Paired augmentation with known geometry, and keypoints sampled through it.

``PairAugmentation`` warps a batch of images ``A`` into views ``A^`` with random affine and
perspective maps (kornia.augmentation) and jitters their colours, returning the ``3 x 3`` map from
``A``'s pixels to ``A^``'s (our convention, ``docs/conventions.md``) and the warped validity mask.

kornia applies its warps one after another and each step crops to the frame, so content pushed out
by one step is gone even if the next would bring its location back in: the composed matrix can map
a point inside ``A^`` onto black fill. The validity mask (an all-ones image warped with the same
steps, bilinearly) records exactly which output pixels hold image content; ``sample_keypoints``
only keeps points whose mapped location has validity ~1 (docs/method.md, Pitfalls).

Defaults follow the augmentation family of Adrian et al. (2022) that the paper uses; the paper gives
no numbers, so they are our choice: rotation +-30 deg, scale 0.8-1.2, translation up to 10 % of the
image size, perspective distortion 0.2 with probability 0.5, brightness and contrast jitter 0.3
(factors in [0.7, 1.3]); shear, saturation and hue jitter off.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from typing import Any, NamedTuple

import kornia.augmentation as KA
import torch
import torch.nn as nn
import torch.nn.functional as F
from kornia.constants import DataKey, Resample
from kornia.geometry.transform import warp_perspective

from cyclecorr.checks import check_shape
from cyclecorr.conf import merge_conf
from cyclecorr.geometry.homography import inside_image, transform_points


class AugmentedView(NamedTuple):
    """An augmented batch and the geometry that produced it.

    image: ``(B, 3, H, W)`` augmented images ``A^`` (float in [0, 1]).
    transform: ``(B, 3, 3)`` map from pixels of the input ``A`` to pixels of ``A^``.
    valid: ``(B, 1, H, W)`` float in [0, 1]: the warped all-ones mask; 1 where ``A^`` shows image
        content, 0 on fill, in between on the (bilinear) border.
    mask: ``(B, 1, H, W)`` the user mask warped with the same geometry, or ``None``.
    """

    image: torch.Tensor
    transform: torch.Tensor
    valid: torch.Tensor
    mask: torch.Tensor | None


class KeypointSample(NamedTuple):
    """``N`` corresponding points per image pair ``(A, A^)``.

    points_a: ``(B, N, 2)`` integer pixel centres ``(x, y)`` in the source image ``A``.
    points_b: ``(B, N, 2)`` the same points mapped into ``A^`` with ``view.transform`` (sub-pixel).
    valid: ``(B, N)`` bool; ``False`` marks padding (fewer usable pixels than ``N``). Padding points
        repeat valid ones when there are any, so they are safe to sample at, but must be masked out.
    on_foreground: ``(B, N)`` bool: the point lies on the given foreground mask (all ``False``
        without one).
    """

    points_a: torch.Tensor
    points_b: torch.Tensor
    valid: torch.Tensor
    on_foreground: torch.Tensor


class PairAugmentation(nn.Module):
    """Random affine + perspective warp and colour jitter, returning the map that was applied.

    Every step can be switched off (``enabled: False``) and tuned; see ``default_conf``. With all
    geometric steps off the transform is the identity.

    Example::

        aug = PairAugmentation({"perspective": {"p": 1.0}})
        view = aug(images, seed=0)           # view.image, view.transform, view.valid, view.mask
        kp = sample_keypoints(view, 500)
    """

    default_conf: dict[str, Any] = {
        "affine": {
            "enabled": True,
            "degrees": 30.0,  # rotation drawn from [-degrees, degrees]
            "translate": 0.1,  # shift up to this fraction of width / height
            "scale": (0.8, 1.2),  # isotropic zoom range
            "shear": 0.0,  # degrees; 0 = no shear
            "p": 1.0,
        },
        "perspective": {"enabled": True, "distortion": 0.2, "p": 0.5},
        "color": {
            "enabled": True,
            "brightness": 0.3,  # factor drawn from [1 - b, 1 + b]
            "contrast": 0.3,
            "saturation": 0.0,
            "hue": 0.0,  # in [0, 0.5]
            "p": 1.0,
        },
        # "once": kornia draws the parameters and composes the matrix, and the images are resampled a
        # single time with that matrix (no content lost between steps, one interpolation).
        # "sequential": kornia's own output, warped step by step.
        "warp": "once",
        # User masks are warped bilinearly; then thresholded at this value (None: keep soft values).
        "mask_threshold": 0.5,
    }

    def __init__(self, conf: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        self.conf = conf = merge_conf(self.default_conf, conf)
        if conf["warp"] not in ("once", "sequential"):
            raise ValueError(f"warp must be 'once' or 'sequential', got {conf['warp']!r}")
        geometric: list[nn.Module] = []
        a = conf["affine"]
        if a["enabled"]:
            scale = tuple(a["scale"]) if a["scale"] is not None else None
            translate = (float(a["translate"]),) * 2 if a["translate"] else None
            geometric.append(
                KA.RandomAffine(
                    degrees=float(a["degrees"]),
                    translate=translate,
                    scale=scale,
                    shear=float(a["shear"]) if a["shear"] else None,
                    padding_mode="zeros",
                    p=float(a["p"]),
                )
            )
        pc = conf["perspective"]
        if pc["enabled"] and pc["distortion"] > 0:
            geometric.append(KA.RandomPerspective(distortion_scale=float(pc["distortion"]), p=float(pc["p"])))
        # All masks (validity + user mask) resample bilinearly: a nearest-neighbour validity mask would
        # call border pixels valid whose colour is already blended with the black fill. With
        # warp="once" kornia only draws the parameters (on the 1-channel validity image).
        self.geometric = (
            KA.AugmentationSequential(
                *geometric,
                data_keys=["input", "mask"] if conf["warp"] == "sequential" else ["input"],
                extra_args={DataKey.MASK: {"resample": Resample.BILINEAR, "align_corners": None}},
            )
            if geometric
            else None
        )
        c = conf["color"]
        jitter = [float(c[k]) for k in ("brightness", "contrast", "saturation", "hue")]
        self.photometric = (
            KA.ColorJitter(*jitter, p=float(c["p"])) if c["enabled"] and any(v > 0 for v in jitter) else None
        )

    def forward(
        self,
        images: torch.Tensor,
        masks: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
    ) -> AugmentedView:
        """Augment a batch.

        Args:
            images: ``(B, 3, H, W)`` float RGB in [0, 1].
            masks: optional ``(B, 1, H, W)`` mask (float or bool) warped with the same geometry.
            generator: a ``torch.Generator`` (any device) the random parameters are derived from, or
            seed: an int seed (deterministic result); with neither, torch's global RNG is used.

        Returns:
            :class:`AugmentedView` with output size equal to the input size.
        """
        check_shape("images", images, (None, 3, None, None))
        if not images.is_floating_point():
            raise TypeError(f"images: expected a float tensor in [0, 1], got {images.dtype}")
        b, _, h, w = images.shape
        if masks is not None:
            check_shape("masks", masks, (b, 1, h, w))
        if generator is not None and seed is not None:
            raise ValueError("give either generator or seed, not both")
        if generator is not None:
            seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device).item())
        with _seeded(seed, images.device):
            return self._augment(images, masks)

    def _augment(self, images: torch.Tensor, masks: torch.Tensor | None) -> AugmentedView:
        b, _, h, w = images.shape
        ones = images.new_ones(b, 1, h, w)
        stacked = ones if masks is None else torch.cat([ones, masks.to(images.dtype)], 1)
        if self.geometric is not None and self.conf["warp"] == "sequential":
            warped, warped_masks = self.geometric(images, stacked)
            transform = self.geometric.transform_matrix.to(images.dtype)
        elif self.geometric is not None:
            # Only the matrix is needed from kornia: draw the parameters (they depend on batch size
            # and image size only) and compose the matrix without warping anything (the same matrix
            # as running the container, ~12x faster), then resample everything once.
            params = self.geometric.forward_parameters(ones.shape)
            transform = self.geometric.get_transformation_matrix(ones, params, recompute=True).to(images.dtype)
            out = warp_perspective(torch.cat([images, stacked], 1), transform, (h, w), align_corners=True)
            warped, warped_masks = out[:, :3], out[:, 3:]
        else:
            warped, warped_masks = images, stacked
            transform = torch.eye(3, device=images.device, dtype=images.dtype).expand(b, 3, 3).clone()
        if self.photometric is not None:
            warped = self.photometric(warped)
        valid = warped_masks[:, :1].clamp(0.0, 1.0)
        out_mask = None
        if masks is not None:
            out_mask = warped_masks[:, 1:2]
            threshold = self.conf["mask_threshold"]
            if threshold is not None:
                out_mask = (out_mask >= threshold).to(images.dtype)
            if masks.dtype == torch.bool:
                out_mask = out_mask > 0.5
        return AugmentedView(warped.clamp(0.0, 1.0), transform, valid, out_mask)


@contextlib.contextmanager
def _seeded(seed: int | None, device: torch.device):
    """Run with torch's RNG seeded (kornia draws from the global RNG), restoring it afterwards."""
    if seed is None:
        yield
        return
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.random.default_generator.manual_seed(seed)
        if devices:
            with torch.cuda.device(device):
                torch.cuda.manual_seed(seed)
        yield


def _valid_map_in_source(view: AugmentedView, min_valid: float) -> torch.Tensor:
    """``(B, H*W)`` bool: source pixels whose mapped location is inside ``A^`` on valid content."""
    b, _, h, w = view.valid.shape
    dtype = view.valid.dtype if view.valid.is_floating_point() else torch.float32
    ys, xs = torch.meshgrid(
        torch.arange(h, device=view.valid.device, dtype=dtype),
        torch.arange(w, device=view.valid.device, dtype=dtype),
        indexing="ij",
    )
    grid = torch.stack([xs, ys], -1).reshape(1, h * w, 2).expand(b, -1, -1)
    mapped = transform_points(view.transform.to(dtype), grid)  # B, P, 2 in A^
    scale = mapped.new_tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)])
    norm = (mapped * scale - 1.0).unsqueeze(2)  # B, P, 1, 2
    norm = torch.nan_to_num(norm, nan=-10.0, posinf=10.0, neginf=-10.0).clamp(-10.0, 10.0)
    validity = F.grid_sample(view.valid.to(dtype), norm, mode="bilinear", padding_mode="zeros", align_corners=True)
    return (validity[:, 0, :, 0] >= min_valid) & inside_image(mapped, (h, w))


def _rand(shape: tuple[int, ...], device: torch.device, generator: torch.Generator | None) -> torch.Tensor:
    """Uniform [0, 1) numbers on ``device``, drawn on the generator's own device (CPU or CUDA)."""
    if generator is None or generator.device == device:
        return torch.rand(shape, device=device, generator=generator)
    return torch.rand(shape, device=generator.device, generator=generator).to(device)


def sample_keypoints(
    view: AugmentedView,
    num_points: int = 500,
    generator: torch.Generator | None = None,
    foreground: torch.Tensor | None = None,
    foreground_fraction: float = 0.0,
    min_valid: float = 0.99,
) -> KeypointSample:
    """Draw ``num_points`` source pixels per image (without replacement) that map onto valid content.

    Points are uniform over the source pixels whose location under ``view.transform`` lies inside
    ``A^`` with validity ``>= min_valid`` (bilinear at the mapped point), i.e. not on black fill.
    With a ``foreground`` mask of the *source* image and ``foreground_fraction = f``,
    ``round(f * N)`` points are drawn from valid foreground pixels (all of them when fewer exist) and
    the rest uniformly from the remaining valid pixels (foreground included). This counters static
    backgrounds dominating the loss (docs/method.md, Pitfalls).

    Vectorised over the batch: each pixel gets a random key, and ``topk`` over keys offset by
    category (foreground quota, other valid, invalid) picks the points.

    Args:
        view: the output of :class:`PairAugmentation` (``A`` and ``A^`` have the same size).
        num_points: ``N``.
        generator: RNG for the draw (CPU or the tensors' device); torch's global RNG when ``None``.
        foreground: optional ``(B, 1, H, W)`` mask of ``A`` (float > 0.5 or bool = foreground).
        foreground_fraction: ``f`` in [0, 1].
        min_valid: validity threshold at the mapped point.

    Returns:
        :class:`KeypointSample`. ``valid`` is ``False`` only for padding slots (too few usable pixels).
    """
    check_shape("view.valid", view.valid, (None, 1, None, None))
    b, _, h, w = view.valid.shape
    check_shape("view.transform", view.transform, (b, 3, 3))
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if not 0.0 <= foreground_fraction <= 1.0:
        raise ValueError(f"foreground_fraction must be in [0, 1], got {foreground_fraction}")
    if foreground is None and foreground_fraction > 0:
        raise ValueError(f"foreground_fraction={foreground_fraction} needs a foreground mask (got None)")
    device = view.valid.device
    usable = _valid_map_in_source(view, min_valid)  # B, P
    p = h * w
    n = num_points
    keys = _rand((b, p), device, generator)  # in [0, 1)
    fg = None
    if foreground is not None:
        check_shape("foreground", foreground, (b, 1, h, w))
        fg = (foreground > 0.5).reshape(b, p).to(device)
    score = torch.where(usable, keys + 2.0, keys - 2.0)
    n_fg = round(foreground_fraction * n)
    if fg is not None and n_fg > 0:
        # Foreground quota first: the n_fg usable foreground pixels with the largest keys. The rest
        # needs fresh keys: the foreground pixels left over hold the smallest keys of this draw.
        fg_keys = torch.where(usable & fg, keys, keys.new_full((), -1.0))
        top_keys, top_idx = fg_keys.topk(min(n_fg, p), dim=1)
        chosen = torch.zeros_like(usable).scatter_(1, top_idx, top_keys >= 0)
        rest = _rand((b, p), device, generator)
        score = torch.where(chosen, keys + 4.0, torch.where(usable, rest + 2.0, rest - 2.0))
    top_score, idx = score.topk(min(n, p), dim=1)  # sorted: quota, then other usable, then padding
    if idx.shape[1] < n:  # fewer pixels than points: pad with the last slot, flagged invalid below
        pad = n - idx.shape[1]
        idx = torch.cat([idx, idx[:, -1:].expand(b, pad)], 1)
        top_score = torch.cat([top_score, top_score.new_full((b, pad), -3.0)], 1)
    valid = top_score >= 2.0
    # Padding slots repeat valid points (cyclically) when an image has any.
    count = valid.sum(1, keepdim=True)
    slot = torch.arange(n, device=device).expand(b, n)
    repeat = torch.where(valid, slot, slot % count.clamp(min=1))
    idx = torch.gather(idx, 1, repeat)
    dtype = view.transform.dtype if view.transform.is_floating_point() else torch.float32
    points_a = torch.stack([idx % w, idx // w], -1).to(dtype)
    points_b = transform_points(view.transform.to(dtype), points_a)
    on_fg = torch.gather(fg, 1, idx) if fg is not None else torch.zeros_like(valid)
    return KeypointSample(points_a, points_b, valid, on_fg & valid)
