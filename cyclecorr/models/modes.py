"""A network in evaluation mode for a while, each layer's own mode restored afterwards."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch.nn as nn


@contextmanager
def eval_mode(net: nn.Module) -> Iterator[nn.Module]:
    """``net`` in eval mode inside the block; afterwards every submodule gets back the mode it had.

    ``net.train(was_training)`` would not do: it puts every layer in training mode, also those that
    training keeps in eval mode (the BatchNorm layers of ``model.freeze_batchnorm``), so a
    validation or a retrieval pass in the middle of training would unfreeze their statistics.
    """
    modes = [(module, module.training) for module in net.modules()]
    net.eval()
    try:
        yield net
    finally:
        for module, training in modes:
            module.training = training
