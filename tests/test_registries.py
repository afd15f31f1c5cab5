"""Every entry of every registry (backbones, evaluation methods, dataset formats) can be looked up
and built, and all three behave alike: duplicates are refused, unknown names listed."""

from __future__ import annotations

import pytest
import torch

from cyclecorr.eval import datasets as ds
from cyclecorr.eval import methods as em
from cyclecorr.models import backbones as bb
from cyclecorr.names import Registry, UnknownNameError


@pytest.mark.parametrize("name", bb.list_backbones())
def test_every_backbone_builds(name):
    backbone = bb.create_backbone(name, pretrained=False)
    assert isinstance(backbone, bb.Backbone) and backbone.stride == 8
    with torch.no_grad():
        out = backbone(torch.rand(1, 3, 32, 48))
    assert out.shape == (1, backbone.out_channels, 4, 6)


@pytest.mark.parametrize("name", list(em._FACTORIES))
def test_every_method_entry_looks_up(name):
    factory, description = em._FACTORIES.get(name)
    assert callable(factory) and description
    if not name.endswith("-"):
        assert name in em.list_methods() and em.describe_methods()[name] == description


# the others need downloads or optional packages (their look-up is tested above); Lite0's ImageNet
# weights ship in a package
@pytest.mark.parametrize("name", ["sift", "imagenet-efficientnet_lite0"])
def test_methods_without_downloads_build(name):
    assert em.create_method(name, "cpu").name == name


@pytest.mark.parametrize("name", list(ds.FORMATS))
def test_every_dataset_format_has_its_loader(name):
    cls = ds.loader_class(name)
    assert issubclass(cls, ds.EvalDataset) and isinstance(getattr(cls, "default_conf", {}), dict)


@pytest.mark.parametrize("registry", [bb._REGISTRY, em._FACTORIES, ds.FORMATS])
def test_the_three_registries_behave_alike(registry):
    assert isinstance(registry, Registry) and len(registry) > 0
    first = next(iter(registry))
    with pytest.raises(ValueError, match="already registered"):
        registry.register(first, registry.get(first))
    with pytest.raises(UnknownNameError, match=f"unknown {registry.kind} 'no-such-name'; registered: .*{first}"):
        registry.get("no-such-name")


def test_public_entry_points_keep_their_errors(monkeypatch):
    with pytest.raises(KeyError, match="unknown backbone 'nope'.*timm:<name>"):
        bb.create_backbone("nope")
    with pytest.raises(ValueError, match="unknown method 'nope'.*sift"):
        em.create_method("nope")
    with pytest.raises(ValueError, match="unknown dataset format 'nope'; registered: coco"):
        ds.load_dataset("nope", ".")
    monkeypatch.setattr(em, "_FACTORIES", em._FACTORIES.copy())
    with pytest.raises(ValueError, match="method 'sift' is already registered"):
        em.register_method("sift", "again")(lambda device, **o: None)
    monkeypatch.setattr(ds, "FORMATS", ds.FORMATS.copy())
    ds.register_format("coco2", "cyclecorr.eval.datasets.coco", "COCOKeypoints")
    assert ds.loader_class("coco2") is ds.loader_class("coco")


def test_every_loss_is_built_and_names_behave_as_in_the_other_registries():
    from cyclecorr.losses import LOSSES, create_loss, list_losses
    from cyclecorr.names import UnknownNameError
    from cyclecorr.train.config import build_config
    from cyclecorr.train.module import loss_conf

    for name in list_losses():
        conf = build_config(None, [{"loss": {"name": name}}])
        loss = create_loss(name, loss_conf(conf))
        assert isinstance(loss, LOSSES.get(name))
    with pytest.raises(UnknownNameError, match="unknown loss 'nope'; registered: cycle"):
        create_loss("nope")
    with pytest.raises(ValueError, match="already registered"):
        LOSSES.register("cycle", object)
