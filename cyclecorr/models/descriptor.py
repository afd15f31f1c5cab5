"""The dense descriptor network: a stride-8 backbone, a 1x1-convolution head, L2 normalisation.

``DescriptorNet(images)`` gives unit descriptors at stride 8, ``(B, D, ceil(H/8), ceil(W/8))``,
the resolution the losses train on; ``describe(images)`` upsamples them bilinearly to the input
resolution ``(B, D, H, W)`` with the library's pixel-centre convention (``docs/conventions.md``).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from cyclecorr.conf import merge_conf
from cyclecorr.models.backbones import Backbone, check_images, create_backbone
from cyclecorr.ops.correspondence import DEFAULT_TEMPERATURE, upsample_bilinear


def l2_normalize(x: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Unit vectors along ``dim``, computed in float32 under half precision (fp16 norms underflow)."""
    if x.dtype in (torch.float16, torch.bfloat16):
        return F.normalize(x.float(), dim=dim)
    return F.normalize(x, dim=dim)


class DescriptorNet(nn.Module):
    """Backbone + head + L2 normalisation.

    Configuration (``default_conf``, merged with ``conf``):

    * ``backbone``: a name from :func:`cyclecorr.models.list_backbones` or ``timm:<name>``.
    * ``backbone_options``: extra keyword arguments of the backbone constructor (e.g.
      ``{"fuse": False}`` for timm models).
    * ``dim``: descriptor dimension ``D``.
    * ``head.hidden_dim``: ``0`` for a single 1x1 convolution (the paper's setting); ``> 0`` adds a
      hidden 1x1 layer with batch norm and ReLU.

    Args:
        conf: configuration overriding ``default_conf``.
        pretrained: load the backbone's pretrained weights (``False`` when weights come from a
            cyclecorr checkpoint).
        weights: local weights file for the backbone (see :func:`create_backbone`).

    Attributes:
        stride: output stride of :meth:`forward` (8).
        dim: descriptor dimension ``D``.
        config: the merged configuration; ``DescriptorNet(net.config, pretrained=False)`` rebuilds
            the same architecture.
        temperature: the softmax temperature ``tau`` the network was trained with (training sets
            ``loss.temperature``); saved in the model file, and the matching distribution of
            ``cyclecorr.api.track``, the viewer and the heatmaps uses it. Not part of ``config``.
    """

    default_conf: dict[str, Any] = {
        "backbone": "efficientnet_lite0",
        "backbone_options": {},
        "dim": 64,
        "head": {"hidden_dim": 0},
    }

    def __init__(
        self,
        conf: Mapping[str, Any] | None = None,
        pretrained: bool | str = True,
        weights: str | Path | None = None,
    ) -> None:
        super().__init__()
        conf = dict(conf or {})
        # backbone_options is free-form (backbone specific), so it is not merged key by key.
        options = dict(conf.pop("backbone_options", None) or {})
        self.config = merge_conf(self.default_conf, conf)
        self.config["backbone_options"] = copy.deepcopy(options)
        dim, hidden = int(self.config["dim"]), int(self.config["head"]["hidden_dim"])
        if dim < 1:
            raise ValueError(f"DescriptorNet: dim must be positive, got {dim}")
        if hidden < 0:
            raise ValueError(f"DescriptorNet: head.hidden_dim must be >= 0, got {hidden}")

        self.backbone: Backbone = create_backbone(
            self.config["backbone"], pretrained=pretrained, weights=weights, **options
        )
        self.stride = self.backbone.stride
        self.dim = dim
        self.temperature = DEFAULT_TEMPERATURE
        c = self.backbone.out_channels
        if hidden:
            self.head = nn.Sequential(
                nn.Conv2d(c, hidden, 1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU(inplace=True),
                nn.Conv2d(hidden, dim, 1),
            )
        else:
            self.head = nn.Conv2d(c, dim, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Descriptor map at stride 8.

        Args:
            images: ``(B, 3, H, W)`` float RGB in ``[0, 1]`` (not normalised).

        Returns:
            ``(B, D, ceil(H / 8), ceil(W / 8))`` unit vectors along ``D``; cell ``(j, i)`` is centred
            at input pixel ``(8 i + 3.5, 8 j + 3.5)``.
        """
        check_images(images, "DescriptorNet")
        return l2_normalize(self.head(self.backbone(images)), dim=1)

    def describe(self, images: torch.Tensor, upsample: bool = True) -> torch.Tensor:
        """Descriptors at the input resolution (``upsample=True``) or at stride 8.

        Args:
            images: ``(B, 3, H, W)`` float RGB in ``[0, 1]``.
            upsample: bilinearly upsample to ``(H, W)`` and re-normalise.

        Returns:
            ``(B, D, H, W)`` (or ``(B, D, ceil(H/8), ceil(W/8))``) unit vectors. Pixel ``(x, y)`` of
            the upsampled map equals the bilinear interpolation of the stride-8 map at cell
            coordinates ``((x - 3.5) / 8, (y - 3.5) / 8)`` (border cells extend to the edges), which
            is what ``cyclecorr.ops.correspondence.sample_descriptors(desc, points, stride=8)`` gives.
        """
        desc = self(images)
        if not upsample:
            return desc
        return upsample_descriptors(desc, images.shape[-2:], self.stride)

    def extra_repr(self) -> str:
        return f"backbone={self.config['backbone']!r}, dim={self.dim}, stride={self.stride}"


def upsample_descriptors(desc: torch.Tensor, size: tuple[int, int] | torch.Size, stride: int) -> torch.Tensor:
    """Upsample a stride-``stride`` descriptor map ``(B, D, h, w)`` to ``(B, D, H, W)``, re-normalised.

    Interpolating by the exact integer factor ``stride`` with ``align_corners=False`` maps output
    pixel ``p`` to cell ``(p + 0.5) / stride - 0.5``, i.e. cell ``j`` sits at pixel
    ``stride * j + (stride - 1) / 2``. When ``H`` or ``W`` is not a multiple of the stride the map
    covers the input padded on the right / bottom to ``(stride * h, stride * w)``, so the upsampled
    map is cropped there, never resized by a non-integer factor (which would shift every pixel).
    """
    h, w = desc.shape[-2:]
    H, W = size[0], size[1]
    if not torch.jit.is_tracing() and ((H + stride - 1) // stride, (W + stride - 1) // stride) != (h, w):
        raise ValueError(
            f"upsample_descriptors: a {h}x{w} stride-{stride} map does not belong to a {H}x{W} image"
        )
    return l2_normalize(upsample_bilinear(desc, (H, W), stride), dim=1)
