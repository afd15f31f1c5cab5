"""Fixtures for the model tests: one instance of each backbone per session (building them is the slow part)."""

from __future__ import annotations

import pytest
import torch

from cyclecorr.models import create_backbone, create_model, list_backbones

# Every registered backbone plus one small timm model for the generic ``timm:<name>`` path.
BACKBONES = list_backbones() + ["timm:mobilenetv3_small_050"]
# Offline-friendly construction: resnet50 and timm models random, efficientnet_lite0 with its real weights.
PRETRAINED = {"efficientnet_lite0": True}

_cache: dict[tuple[str, str], torch.nn.Module] = {}


def build(kind: str, name: str) -> torch.nn.Module:
    """A cached backbone (``kind='backbone'``) or descriptor model (``kind='model'``), seeded, in eval mode."""
    key = (kind, name)
    if key not in _cache:
        torch.manual_seed(0)
        pretrained = PRETRAINED.get(name, False)
        if kind == "backbone":
            _cache[key] = create_backbone(name, pretrained=pretrained).eval()
        else:
            _cache[key] = create_model(name, pretrained=pretrained).eval()
    return _cache[key]


@pytest.fixture(scope="session")
def build_cached():
    """``build_cached(kind, name)``: see :func:`build`."""
    return build


@pytest.fixture(params=BACKBONES)
def backbone_name(request) -> str:
    return request.param


@pytest.fixture(scope="session")
def lite0_model():
    """The default model (efficientnet_lite0 with ImageNet weights), D = 64."""
    return build("model", "efficientnet_lite0")
