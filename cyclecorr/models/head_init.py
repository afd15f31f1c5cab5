"""Initialising the descriptor head from data: principal components of the backbone's features.

A freshly initialised random 1x1 head maps the backbone's C channels (472 for EfficientNet-Lite0,
2048 for ResNet-50) to D = 64 by a random projection, which at step 0 matches worse than the raw
ImageNet features, and short trainings spend their steps recovering that. Setting the head to the
top-D principal components of the features of some training images gives, at step 0, the best
linear D-dimensional summary of the ImageNet features (in the least-squares sense), so training
starts from "ImageNet features, 64 dimensions" rather than from a random projection of them.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.nn as nn

from cyclecorr.models.modes import eval_mode

# model.head_init: random (as built) or pca (pca_init_head on the first training batches)
HEAD_INITS = ("random", "pca")


@torch.no_grad()
def pca_init_head(
    net: nn.Module, images: Iterable[torch.Tensor], max_samples: int = 200_000, seed: int = 0
) -> dict[str, float]:
    """Set ``net.head`` (a single 1x1 convolution) to project onto the top-``D`` principal
    components of ``net.backbone``'s features of ``images``: ``head(f) = U^T (f - mean)``.

    Args:
        net: a ``DescriptorNet`` with ``head.hidden_dim = 0``.
        images: batches ``(B, 3, H, W)`` float RGB in ``[0, 1]``.
        max_samples: feature vectors (pixels of the stride-8 maps) used at most, drawn at random.
        seed: of that draw.

    Returns:
        ``samples`` used and ``explained_variance``: the fraction of the features' variance the
        ``D`` components keep.
    """
    head = net.head
    if not isinstance(head, nn.Conv2d) or head.kernel_size != (1, 1):
        raise ValueError("pca_init_head: needs a single 1x1 convolution head (head.hidden_dim = 0)")
    dim, channels = head.out_channels, head.in_channels
    device = head.weight.device
    generator = torch.Generator().manual_seed(seed)
    chunks, total = [], 0
    with eval_mode(net):  # BatchNorm statistics must not move
        for batch in images:
            feats = net.backbone(batch.to(device)).float()  # (B, C, h, w)
            flat = feats.permute(0, 2, 3, 1).reshape(-1, channels).cpu()
            chunks.append(flat)
            total += len(flat)
    if not chunks:
        raise ValueError("pca_init_head: no images")
    x = torch.cat(chunks).double()
    if len(x) > max_samples:
        x = x[torch.randperm(len(x), generator=generator)[:max_samples]]
    if len(x) < dim + 1:
        raise ValueError(f"pca_init_head: {len(x)} feature vectors are too few for {dim} components")
    mean = x.mean(0)
    centred = x - mean
    cov = centred.T @ centred / (len(x) - 1)
    eigenvalues, eigenvectors = torch.linalg.eigh(cov)  # ascending
    top = eigenvectors[:, -dim:].flip(1)  # (C, D), largest first
    weight = top.T.float()  # (D, C)
    head.weight.copy_(weight[:, :, None, None].to(head.weight))
    if head.bias is not None:
        head.bias.copy_((-(weight.double() @ mean)).float().to(head.bias))
    explained = float(eigenvalues[-dim:].sum() / eigenvalues.sum().clamp(min=1e-30))
    return {"samples": float(len(x)), "explained_variance": explained}


def freeze_batchnorm(net: nn.Module, only_frozen: bool = False) -> int:
    """Put the BatchNorm layers of ``net`` in eval mode (running statistics fixed; the affine
    parameters still train): all of them, or with ``only_frozen`` those whose parameters do not
    train (see :func:`freeze_early_layers`). Returns how many layers. Call again after every
    ``net.train()``."""
    layers = [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if only_frozen:
        layers = [m for m in layers if not any(p.requires_grad for p in m.parameters())]
    for m in layers:
        m.eval()
    return len(layers)


def freeze_early_layers(net: nn.Module, fraction: float) -> int:
    """Stop training the first ``fraction`` of ``net.backbone``'s parameter tensors (in the order
    the backbone registers them: input side first), so fine-tuning changes only the later layers
    and the head. Returns how many tensors were frozen."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"frozen fraction must be in [0, 1], got {fraction}")
    params = list(net.backbone.parameters())
    count = round(fraction * len(params))
    for p in params[:count]:
        p.requires_grad_(False)
    return count
