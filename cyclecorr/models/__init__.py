"""Descriptor models: backbone registry, the descriptor network, checkpoints.

    from cyclecorr.models import create_model, save_model, load_model
    net = create_model("efficientnet_lite0", dim=64)      # ImageNet backbone, offline
    desc = net(images)                                     # B, 64, ceil(H/8), ceil(W/8)
    save_model(net, "model.safetensors"); net2 = load_model("model.safetensors")
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cyclecorr.models.backbones import Backbone, create_backbone, list_backbones, register_backbone
from cyclecorr.models.checkpoint import (
    CheckpointError,
    check_model_file,
    check_weights_file,
    load_any,
    load_model,
    load_network_weights,
    model_name,
    read_checkpoint_info,
    read_training_checkpoint,
    resolve_model_path,
    save_model,
)
from cyclecorr.models.descriptor import DescriptorNet, upsample_descriptors


def list_models() -> list[str]:
    """Backbone names :func:`create_model` accepts (plus ``timm:<name>`` for any timm model)."""
    return list_backbones()


def create_model(
    backbone: str = DescriptorNet.default_conf["backbone"],
    dim: int = DescriptorNet.default_conf["dim"],
    pretrained: bool | str = True,
    weights: str | Path | None = None,
    **conf: Any,
) -> DescriptorNet:
    """Build a :class:`DescriptorNet`.

    Args:
        backbone: a name from :func:`list_models` or ``timm:<name>``.
        dim: descriptor dimension ``D``.
        pretrained: load the backbone's ImageNet weights (a clear ``RuntimeError`` when they
            cannot be obtained).
        weights: local weights file for the backbone.
        conf: further ``DescriptorNet.default_conf`` keys (``head``, ``backbone_options``).
    """
    return DescriptorNet({"backbone": backbone, "dim": dim, **conf}, pretrained=pretrained, weights=weights)


__all__ = [
    "Backbone",
    "DescriptorNet",
    "create_backbone",
    "create_model",
    "list_backbones",
    "list_models",
    "load_any",
    "load_model",
    "model_name",
    "read_checkpoint_info",
    "read_training_checkpoint",
    "check_weights_file",
    "check_model_file",
    "load_network_weights",
    "CheckpointError",
    "register_backbone",
    "resolve_model_path",
    "save_model",
    "upsample_descriptors",
]
