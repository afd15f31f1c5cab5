"""``eval_mode``: every layer gets back its own mode, not the network's."""

from __future__ import annotations

import pytest
import torch.nn as nn

from cyclecorr.models.modes import eval_mode


def test_eval_mode_restores_each_layers_mode():
    net = nn.Sequential(nn.Conv2d(3, 4, 1), nn.BatchNorm2d(4), nn.Sequential(nn.BatchNorm2d(4), nn.ReLU()))
    net.train()
    net[1].eval()  # a frozen BatchNorm inside a network in training mode
    before = [m.training for m in net.modules()]
    with eval_mode(net) as inside:
        assert inside is net and not any(m.training for m in net.modules())
    assert [m.training for m in net.modules()] == before and not net[1].training and net[2][0].training


def test_eval_mode_restores_after_an_error():
    net = nn.Sequential(nn.BatchNorm1d(2))
    net.train()
    with pytest.raises(RuntimeError), eval_mode(net):
        raise RuntimeError("inside")
    assert net.training and net[0].training
