"""Identical-view loss: the distributional loss from image A to its augmented copy A^.

The correspondences are synthetic: the augmentation's known map sends each sampled point of A to
its location in A^, so every point has a valid target.
"""

from __future__ import annotations

import torch

from cyclecorr.losses.base import LossOutput, check_data_keys
from cyclecorr.losses.distributional import DistributionalLoss


class IdenticalViewLoss(DistributionalLoss):
    required_data_keys = ("desc_a", "desc_ahat", "points_a", "points_ahat", "valid")

    def forward(self, data: dict[str, torch.Tensor]) -> LossOutput:
        check_data_keys(self, data)
        return self.compute(data["desc_a"], data["desc_ahat"], data["points_a"], data["points_ahat"], data["valid"])
