"""Combined loss ``L = L_cycle + lambda * L_identical`` (the paper uses lambda = 0.1).

How the two terms are reduced matters. In the paper both terms are *sums* over the N sampled points
of a pair: ``L_cycle = sum_i w_i l_i`` runs over the points that survive the quantile drop (the
others are discarded, i.e. contribute 0), ``L_identical = sum_i e_i`` over all N points. Lambda
weighs these two sums against each other.

Taking each term's own mean instead (cycle: divide by the ~q N kept points; identical: by the N
points) silently rescales lambda by ``q``: with q = 0.35, lambda = 0.1 would act like 0.035 in the
paper's equations. This module therefore sums both terms and divides the whole by one common
count, so their ratio is the paper's:

* ``reduction="mean"`` (default): ``(sum_kept w_i l_i + lambda * sum_valid e_i) / N_valid``, the
  paper's ``L_cycle + lambda L_identical`` divided by the number of valid sampled points (summed
  over the batch). The identical term is then exactly ``lambda`` times the identical-view loss's
  mean; the cycle term is the cycle loss's mean times the kept fraction (~q).
* ``reduction="sum"``: the paper's equation as written (sums over the batch).
* ``reduction="per_term_mean"``: the former behaviour, each term its own mean
  (``mean_kept(w l) + lambda * mean_valid(e)``); only to reproduce runs made before the change.

The combined loss owns the reduction: its sub-losses always run with ``reduction="sum"``, and
setting ``cycle.reduction`` or ``identical.reduction`` is an error. Every other sub-loss setting
(``cycle.quantile``, ``identical.temperature``, ...) is passed to the sub-loss.
"""

from __future__ import annotations

import torch
from torch import nn

from cyclecorr.conf import merge_conf
from cyclecorr.losses.base import LossOutput
from cyclecorr.losses.cycle import CycleLoss
from cyclecorr.losses.identical import IdenticalViewLoss

REDUCTIONS = ("mean", "sum", "per_term_mean")


def _without_reduction(conf: dict) -> dict:
    return {k: v for k, v in conf.items() if k != "reduction"}


class CombinedLoss(nn.Module):
    default_conf = {
        "weight_identical": 0.1,
        "reduction": "mean",  # mean | sum | per_term_mean (module docstring)
        "cycle": _without_reduction(CycleLoss.default_conf),
        "identical": _without_reduction(IdenticalViewLoss.default_conf),
    }
    required_data_keys = CycleLoss.required_data_keys

    def __init__(self, conf: dict | None = None, stride: int = 8):
        super().__init__()
        for part in ("cycle", "identical"):
            if "reduction" in ((conf or {}).get(part) or {}):
                raise ValueError(
                    f"cycle+identical reduces both terms together: set its reduction ({', '.join(REDUCTIONS)}), "
                    f"not {part}.reduction"
                )
        self.conf = merge_conf(self.default_conf, conf)
        if self.conf["reduction"] not in REDUCTIONS:
            raise ValueError(f"unknown reduction {self.conf['reduction']!r}; choose one of {', '.join(REDUCTIONS)}")
        self.cycle = CycleLoss({**self.conf["cycle"], "reduction": "sum"}, stride)
        self.identical = IdenticalViewLoss({**self.conf["identical"], "reduction": "sum"}, stride)

    def forward(self, data: dict[str, torch.Tensor]) -> LossOutput:
        cycle = self.cycle(data)
        identical = self.identical(data)
        lam = self.conf["weight_identical"]
        keep = cycle.per_point["keep"]
        n_valid = data["valid"].bool().sum().clamp(min=1).to(cycle.loss.dtype)
        n_kept = keep.sum().clamp(min=1).to(cycle.loss.dtype)
        if self.conf["reduction"] == "sum":
            cycle_term, identical_term = cycle.loss, lam * identical.loss
        elif self.conf["reduction"] == "mean":
            cycle_term, identical_term = cycle.loss / n_valid, lam * identical.loss / n_valid
        else:  # per_term_mean
            cycle_term, identical_term = cycle.loss / n_kept, lam * identical.loss / n_valid
        loss = cycle_term + identical_term
        diagnostics = {f"cycle/{k}": v for k, v in cycle.diagnostics.items()}
        diagnostics.update({f"identical/{k}": v for k, v in identical.diagnostics.items()})
        diagnostics["cycle_term"] = float(cycle_term.detach())
        diagnostics["identical_term"] = float(identical_term.detach())
        return LossOutput(loss, diagnostics, cycle.per_point)
