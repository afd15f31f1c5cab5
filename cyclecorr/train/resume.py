"""Resuming a killed run exactly: the newest valid checkpoint, and data drawn as a function of
(seed, step).

* :func:`newest_valid_checkpoint` looks at every ``*.ckpt`` of a run (``last.ckpt`` and the
  ``step=N.ckpt`` written every ``trainer.checkpoint_every`` steps), skips those that do not load
  (a kill during a write truncates one) and returns the one with the highest step.
* :class:`StepSampler` orders the items of epoch ``e`` by a permutation seeded by ``(seed, e)``
  and, after a resume in the middle of an epoch, starts where the run stopped; together with the
  per-step seeding of the augmentation (``DescriptorTrainer.training_step``) a resumed run ends
  with the same weights as an uninterrupted one (single process; under DDP Lightning's distributed
  sampler replaces it and resuming is not exact).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import torch
from torch.utils.data import Sampler

from cyclecorr.files import PARTIAL_GLOB
from cyclecorr.models.checkpoint import CheckpointError, read_training_checkpoint

log = logging.getLogger("cyclecorr.train")


def newest_valid_checkpoint(ckpt_dir: Path) -> tuple[Path | None, int]:
    """The loadable training checkpoint with the highest step in ``ckpt_dir`` and that step
    (``(None, 0)`` when there is none); unloadable ones are named in a warning and skipped."""
    best: tuple[Path | None, int] = (None, -1)
    for path in sorted(ckpt_dir.glob("*.ckpt")) if ckpt_dir.is_dir() else []:
        try:
            step = int(read_training_checkpoint(path).get("global_step", 0))
        except CheckpointError as err:
            log.warning("skipping checkpoint %s: %s", path, err.problem)
            continue
        # last.ckpt wins a tie: it is written after the interval checkpoint of the same step
        if step > best[1] or (step == best[1] and path.name == "last.ckpt"):
            best = (path, step)
    return (best[0], best[1]) if best[0] is not None else (None, 0)


def remove_partial_files(*folders: Path) -> list[Path]:
    """Delete the hidden ``.NAME.tmp`` files (``cyclecorr.files.partial_path``) an interrupted
    atomic write left behind."""
    removed = []
    for folder in folders:
        for tmp in folder.glob(PARTIAL_GLOB) if folder.is_dir() else []:
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


class StepSampler(Sampler[int]):
    """Indices of a dataset of ``size`` items: in epoch ``e`` a permutation seeded by
    ``(seed, e)``; ``skip`` items of the first epoch that runs are left out (a resume mid-epoch).
    Lightning calls :meth:`set_epoch` before each epoch."""

    def __init__(self, size: int, seed: int, epoch: int = 0, skip: int = 0) -> None:
        self.size, self.seed, self.epoch, self.skip = int(size), int(seed), int(epoch), int(skip)

    def set_epoch(self, epoch: int) -> None:
        if int(epoch) != self.epoch:
            self.skip = 0  # only the epoch the run resumed in is partly done
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[int]:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        order = torch.randperm(self.size, generator=generator)[self.skip :]
        self.skip = 0
        return iter(order.tolist())

    def __len__(self) -> int:
        # The whole epoch, skipped items included: Lightning restores how many batches of it are
        # done and counts the epoch's length from this.
        return self.size


def step_seed(seed: int, step: int, rank: int = 0) -> int:
    """The seed of one training step's random draws (augmentation, point sampling)."""
    return (int(seed) * 1_000_003 + int(step)) * 1_009 + int(rank)
