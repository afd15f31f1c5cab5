"""Frozen copies of the network being trained: the start network (``anchor.weight``) and a mean
teacher (``teacher.ema``).

A copy is a submodule of the ``DescriptorTrainer`` (so every training checkpoint holds it and a
resumed run goes on with the same copy), its parameters never take a gradient and are in no
optimizer, and it is never exported: ``model.safetensors`` is the trained network alone.

A copy describes images with :func:`mirrored_forward`: the trained network's own code, with the
copy's weights. Every layer then computes as the trained network's layer does in this step (a
BatchNorm layer in training mode normalises with the batch's statistics, a frozen one with its
running statistics), so a copy that equals the network gives exactly the network's descriptors.
A copy run in eval mode instead would differ from the network already at step 0 wherever
BatchNorm trains, and the anchor would pull the training-mode descriptors towards eval-mode ones
rather than hold them where they started.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


def frozen_copy(net: nn.Module) -> nn.Module:
    """A deep copy of ``net`` (memory format included) whose parameters take no gradient, in eval
    mode (it is only ever run through :func:`mirrored_forward`, which uses ``net``'s modes)."""
    out = copy.deepcopy(net)
    for p in out.parameters():
        p.requires_grad_(False)
    return out.eval()


def copy_weights(target: nn.Module, source: nn.Module) -> None:
    """Set every parameter and buffer of ``target`` to ``source``'s (the same architecture)."""
    with torch.no_grad():
        target.load_state_dict(source.state_dict())


@torch.no_grad()
def mirrored_forward(net: nn.Module, frozen: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """``net``'s forward with ``frozen``'s weights, without a graph.

    Args:
        net: the network being trained (its layers' training modes are used).
        frozen: a copy of ``net`` (same parameter and buffer names).
        images: the input of ``net``, e.g. ``(3B, 3, H, W)`` for the stacked ``[A, A^, B]``.

    Returns:
        ``net``'s output for ``images`` under ``frozen``'s weights, e.g. ``(3B, D, h, w)``.

    ``frozen``'s buffers are passed as clones: a BatchNorm layer in training mode updates its
    running statistics in place, and the copy must stay as it is.
    """
    state = dict(frozen.named_parameters())
    state.update({name: b.clone() for name, b in frozen.named_buffers()})
    return torch.func.functional_call(net, state, (images,), strict=True)


@torch.no_grad()
def ema_update(teacher: nn.Module, student: nn.Module, decay: float) -> None:
    """``teacher <- decay * teacher + (1 - decay) * student`` for every floating-point parameter and
    buffer (BatchNorm running statistics included); other buffers (BatchNorm's batch counters) are
    copied. ``decay`` 1 leaves the teacher as it is, 0 makes it the student."""
    weight = 1.0 - float(decay)
    sources = dict(student.named_parameters())
    sources.update(dict(student.named_buffers()))
    targets = dict(teacher.named_parameters())
    targets.update(dict(teacher.named_buffers()))
    if targets.keys() != sources.keys():
        raise ValueError("ema_update: the teacher and the student differ in their parameters or buffers")
    for name, t in targets.items():
        s = sources[name]
        if t.is_floating_point():
            # lerp: t + w (s - t); w = 0 leaves t bit-identical, as decay 1 promises
            t.lerp_(s.to(t.dtype), weight)
        else:
            t.copy_(s)
