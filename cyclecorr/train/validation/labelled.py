"""Labelled scores: PCK@10 and AUC of :func:`cyclecorr.eval.evaluate` with the network being trained,
on COCO keypoints."""

from __future__ import annotations

import numpy as np
import torch

from cyclecorr.models.modes import eval_mode
from cyclecorr.train.selection import LABELLED_SCORES, PointScores


class LiveDescriber:
    """The network being trained as a ``cyclecorr.eval`` method (its stride-8 map, unit length)."""

    def __init__(self, model: torch.nn.Module, name: str = "training") -> None:
        self.model, self.name = model, name
        self.device = next(model.parameters()).device

    @torch.no_grad()
    def describe_coarse(self, image: torch.Tensor) -> tuple[torch.Tensor, int]:
        return self.model(image.to(self.device, torch.float32)).float().cpu(), int(self.model.stride)

    @torch.no_grad()
    def describe(self, image: torch.Tensor) -> torch.Tensor:
        return self.model.describe(image.to(self.device, torch.float32), upsample=True).float().cpu()


def labelled_points(model: torch.nn.Module, dataset, resize: int | None) -> dict[str, PointScores]:
    """Per-keypoint PCK@10 and AUC of ``model`` on a keypoint dataset (``cyclecorr.eval``, eval
    mode), each keypoint's cluster its labelled pair."""
    from cyclecorr.eval import evaluate
    from cyclecorr.eval.metrics import keypoint_table

    with eval_mode(model):  # frozen BatchNorm stays frozen after it
        result = evaluate(LiveDescriber(model), dataset, resize=resize, progress=False)
    tables = [keypoint_table(np.asarray(e, dtype=np.float64), 1.0) for e in result.errors]
    clusters = np.concatenate([np.full(len(e), i) for i, e in enumerate(result.errors)] or [np.zeros(0)]).astype(np.int64)
    out = {}
    for name in LABELLED_SCORES:
        values = np.concatenate([t[name] for t in tables]) if tables else np.zeros(0)
        out[name] = PointScores(values.astype(np.float64), clusters)
    return out


def labelled_scores(model: torch.nn.Module, dataset, resize: int | None) -> dict[str, float]:
    """PCK@10 and AUC of ``model`` on a keypoint dataset: the means of :func:`labelled_points`."""
    return {name: p.mean for name, p in labelled_points(model, dataset, resize).items()}
