"""DescriptorNet: shapes, unit norm, gradients, upsampling convention, configuration."""

from __future__ import annotations

import math

import pytest
import torch

from cyclecorr.models import DescriptorNet, create_model, list_models, upsample_descriptors
from cyclecorr.ops.correspondence import sample_descriptors


def test_list_models_names_every_backbone():
    assert {"efficientnet_lite0", "resnet50"} <= set(list_models())


@pytest.mark.parametrize("size", [(70, 90), (64, 96)])
def test_forward_shape_and_unit_norm(backbone_name, size, build_cached):
    net = build_cached("model", backbone_name)
    assert net.stride == 8 and net.dim == 64
    h, w = size
    with torch.no_grad():
        desc = net(torch.rand(1, 3, h, w))
    assert desc.shape == (1, 64, math.ceil(h / 8), math.ceil(w / 8))
    assert torch.allclose(desc.norm(dim=1), torch.ones(()), atol=1e-5)


def test_describe_shape_and_unit_norm(backbone_name, build_cached):
    net = build_cached("model", backbone_name)
    images = torch.rand(1, 3, 37, 50)
    with torch.no_grad():
        dense = net.describe(images)
        coarse = net.describe(images, upsample=False)
    assert dense.shape == (1, 64, 37, 50)
    assert coarse.shape == (1, 64, 5, 7)
    assert torch.allclose(dense.norm(dim=1), torch.ones(()), atol=1e-5)


def test_gradients_reach_the_first_convolution(backbone_name, build_cached):
    net = build_cached("model", backbone_name)
    first_conv = next(m for m in net.backbone.modules() if isinstance(m, torch.nn.Conv2d))
    torch.manual_seed(0)
    images = torch.rand(1, 3, 64, 64)
    target = torch.randn(1, 64, 8, 8)
    net.zero_grad(set_to_none=True)
    (net(images) * target).sum().backward()
    grad = first_conv.weight.grad
    net.zero_grad(set_to_none=True)  # the model is shared between tests
    assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


@pytest.mark.parametrize("size", [(64, 96), (70, 90), (37, 50)])
def test_upsampling_matches_the_pixel_centre_convention(lite0_model, size):
    """``describe`` at every pixel equals ``ops.sample_descriptors`` of the stride-8 map there.

    ``sample_descriptors`` places cell ``i`` at pixel ``8 i + 3.5`` through ``pixel_to_cell``
    (an independent implementation with ``grid_sample``), so this pins the convention, including
    sizes that are not multiples of 8.
    """
    h, w = size
    torch.manual_seed(2)
    images = torch.rand(1, 3, h, w)
    with torch.no_grad():
        coarse = lite0_model(images)
        dense = lite0_model.describe(images)
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    points = torch.stack([xs, ys], -1).reshape(1, -1, 2).float()
    expected = sample_descriptors(coarse, points, stride=8)  # 1, H*W, D
    got = dense.flatten(2).transpose(1, 2)
    assert torch.allclose(got, expected, atol=1e-5)


def test_upsampling_weights_analytically():
    """Pixels 8i+3 and 8i+4 lie 1/16 cell either side of cell i's centre (8i + 3.5)."""
    torch.manual_seed(3)
    d = torch.nn.functional.normalize(torch.randn(1, 4, 3, 5), dim=1)
    dense = upsample_descriptors(d, (21, 37), stride=8)  # neither is a multiple of 8
    assert dense.shape == (1, 4, 21, 37)
    j, i, near, far = 1, 2, 15 / 16, 1 / 16

    def unit(v: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.normalize(v, dim=0)

    # pixel (8i+3, 8j+3) is at cell (i - 1/16, j - 1/16); (8i+4, 8j+4) at (i + 1/16, j + 1/16).
    top_left = unit(near * near * d[0, :, j, i] + near * far * (d[0, :, j, i - 1] + d[0, :, j - 1, i])
                    + far * far * d[0, :, j - 1, i - 1])
    bottom_right = unit(near * near * d[0, :, j, i] + near * far * (d[0, :, j, i + 1] + d[0, :, j + 1, i])
                        + far * far * d[0, :, j + 1, i + 1])
    assert torch.allclose(dense[0, :, 8 * j + 3, 8 * i + 3], top_left, atol=1e-6)
    assert torch.allclose(dense[0, :, 8 * j + 4, 8 * i + 4], bottom_right, atol=1e-6)
    # Pixels 0..3 lie left of column 0's centre (3.5): they keep the border cell's value.
    assert torch.allclose(dense[0, :, 8 * j + 3, 0], dense[0, :, 8 * j + 3, 3], atol=1e-6)
    with pytest.raises(ValueError, match="does not belong"):
        upsample_descriptors(d, (40, 40), stride=8)


def test_config_rebuilds_the_same_architecture():
    net = create_model("timm:mobilenetv3_small_050", dim=16, pretrained=False, head={"hidden_dim": 32})
    assert net.config == {
        "backbone": "timm:mobilenetv3_small_050",
        "backbone_options": {},
        "dim": 16,
        "head": {"hidden_dim": 32},
    }
    assert isinstance(net.head, torch.nn.Sequential)
    twin = DescriptorNet(net.config, pretrained=False)
    assert {k: v.shape for k, v in twin.state_dict().items()} == {k: v.shape for k, v in net.state_dict().items()}
    assert twin(torch.rand(1, 3, 24, 40)).shape == (1, 16, 3, 5)

    options = create_model("timm:mobilenetv3_small_050", pretrained=False, backbone_options={"fuse": False})
    assert options.config["backbone_options"] == {"fuse": False}
    assert options.backbone.level_strides == [8]


def test_bad_configuration_and_inputs(lite0_model):
    with pytest.raises(KeyError, match="unknown configuration key 'dimension'"):
        create_model("efficientnet_lite0", pretrained=False, dimension=32)
    with pytest.raises(ValueError, match="dim must be positive"):
        create_model("efficientnet_lite0", dim=0, pretrained=False)
    with pytest.raises(ValueError, match="3 \\(RGB\\) channels"):
        lite0_model(torch.rand(1, 4, 32, 32))
    with pytest.raises(TypeError, match="float"):
        lite0_model.describe(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        lite0_model(torch.rand(3, 32, 32))


def test_half_precision_output_is_unit_float32(lite0_model):
    """Under autocast (the paper trains in 16 bit) the normalisation runs in float32."""
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        desc = lite0_model(torch.rand(1, 3, 32, 32))
    assert desc.dtype == torch.float32
    assert torch.allclose(desc.norm(dim=1), torch.ones(()), atol=1e-5)


def test_pretrained_lite0_features_are_not_random(lite0_model):
    """ImageNet features: a crop shifted by one cell matches best at the shifted cells, noise not at all.

    (The head is random; a random 1x1 projection keeps the backbone's similarities roughly.)
    """
    from skimage import data

    cat = torch.from_numpy(data.chelsea().copy()).permute(2, 0, 1)[None].float() / 255
    a = cat[..., 40:168, 40:232]
    b = cat[..., 48:176, 48:240]  # same scene shifted by 8 pixels = exactly one cell
    noise = torch.rand_like(a)
    with torch.no_grad():
        da, db, dn = lite0_model(torch.cat([a, b, noise])).unbind(0)
    # cell (j, i) of b shows what cell (j+1, i+1) of a shows.
    same = (da[:, 1:, 1:] * db[:, :-1, :-1]).sum(0).mean()
    misaligned = (da[:, :-1, :-1] * db[:, :-1, :-1]).sum(0).mean()
    other = (da * dn).sum(0).mean()
    assert same > misaligned + 0.05 and misaligned > other + 0.3, (same, misaligned, other)
