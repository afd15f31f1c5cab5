"""PCA initialisation of the descriptor head and frozen BatchNorm."""

import pytest
import torch

from cyclecorr.models import create_model
from cyclecorr.models.head_init import freeze_batchnorm, pca_init_head


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return create_model("efficientnet_lite0", dim=8, pretrained=False)


def test_head_projects_onto_decreasing_uncorrelated_components(net):
    images = [torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(i)) for i in range(3)]
    info = pca_init_head(net, images)
    assert info["samples"] == 3 * 2 * 8 * 12
    assert 0 < info["explained_variance"] <= 1
    with torch.no_grad():
        net.eval()
        feats = torch.cat([net.backbone(x) for x in images])
        out = net.head(feats).permute(0, 2, 3, 1).reshape(-1, 8).double()
    assert out.mean(0).abs().max() < 1e-3 * out.std(0).max()  # centred by the bias
    cov = torch.cov(out.T)
    var = cov.diag()
    assert (var[:-1] >= var[1:] * (1 - 1e-4)).all()  # largest component first
    off = cov - torch.diag(var)
    assert off.abs().max() < 1e-3 * var.max()  # uncorrelated
    # The components are the covariance's top eigenvectors: they keep the most variance.
    x = feats.permute(0, 2, 3, 1).reshape(-1, feats.shape[1]).double()
    top = torch.linalg.eigvalsh(torch.cov(x.T))[-8:].sum()
    assert torch.isclose(var.sum(), top, rtol=1e-3)


def test_head_init_needs_a_linear_head():
    hidden = create_model("efficientnet_lite0", dim=8, pretrained=False, head={"hidden_dim": 16})
    with pytest.raises(ValueError, match="single 1x1 convolution"):
        pca_init_head(hidden, [torch.rand(1, 3, 32, 32)])
    with pytest.raises(ValueError, match="no images"):
        pca_init_head(create_model("efficientnet_lite0", dim=8, pretrained=False), [])


def test_frozen_batchnorm_keeps_statistics(net):
    net.train()
    assert freeze_batchnorm(net) > 10
    before = {k: v.clone() for k, v in net.state_dict().items() if "running" in k}
    net(torch.rand(2, 3, 64, 64))
    after = net.state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items())
    assert net.training  # the rest is still in training mode


def test_freeze_early_layers_and_their_batchnorm():
    from cyclecorr.models.head_init import freeze_early_layers

    net = create_model("efficientnet_lite0", dim=8, pretrained=False)
    params = list(net.backbone.parameters())
    count = freeze_early_layers(net, 0.5)
    assert count == round(0.5 * len(params))
    assert not any(p.requires_grad for p in params[:count]) and all(p.requires_grad for p in params[count:])
    assert all(p.requires_grad for p in net.head.parameters())
    net.train()
    frozen_bn = freeze_batchnorm(net, only_frozen=True)
    bns = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert 0 < frozen_bn < len(bns)
    assert sum(not m.training for m in bns) == frozen_bn
    with pytest.raises(ValueError, match="frozen fraction"):
        freeze_early_layers(net, 1.5)
