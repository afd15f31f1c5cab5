"""Lightning callbacks of ``cyclecorr train``: model export, checked checkpoints, skipped-image
counts, a progress bar over the run's real length, and one line per log message."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.plugins.io.torch_plugin import TorchCheckpointIO

from cyclecorr.files import atomic_path
from cyclecorr.models import save_model


class ExportModel(Callback):
    """Writes the network as it is (``last.safetensors``) next to every training checkpoint and at
    the end; without validation also as ``model.safetensors`` (with validation that file is the
    best-scoring model, written by :class:`cyclecorr.train.validation.Validation`)."""

    def __init__(self, out: Path, also_model: bool):
        self.paths = [out / "last.safetensors"] + ([out / "model.safetensors"] if also_model else [])

    def _export(self, trainer: pl.Trainer, module) -> None:
        if trainer.is_global_zero:
            for path in self.paths:
                save_model(module.model, path, extra={"step": int(trainer.global_step)})

    def on_save_checkpoint(self, trainer, module, checkpoint) -> None:
        self._export(trainer, module)

    def on_train_end(self, trainer, module) -> None:
        self._export(trainer, module)


class KeepModelsAt(Callback):
    """Writes the network (``folder/step=N.safetensors``, weights only, for evaluation) when the
    training reaches each of ``steps``: the models of a test curve. A resumed run that passes a step
    again writes the same weights again (resuming is exact)."""

    def __init__(self, steps, folder: Path):
        self.steps, self.folder = {int(s) for s in steps}, Path(folder)

    def path(self, step: int) -> Path:
        return self.folder / f"step={int(step)}.safetensors"

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        step = int(trainer.global_step)
        if step in self.steps and trainer.is_global_zero:
            save_model(module.model, self.path(step), extra={"step": step})


class CheckedCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` that fails when its file did not appear: Lightning's save reports a
    write error (an unwritable folder, a full disk) only as a log line and goes on."""

    def _save_checkpoint(self, trainer: pl.Trainer, filepath: str) -> None:
        super()._save_checkpoint(trainer, filepath)
        if trainer.is_global_zero and not Path(filepath).is_file():
            raise OSError(f"could not write the training checkpoint {filepath} (is the folder writable, the disk full?)")


class RunFolderCheckpointIO(TorchCheckpointIO):
    """Training checkpoints written atomically *inside the run folder*: through a hidden
    ``.NAME.tmp`` beside the file, then renamed. Lightning's own atomic save stages each checkpoint
    in the system's temporary folder, where a killed run leaves a full-size file nobody removes;
    here a kill leaves at most ``checkpoints/.NAME.tmp``, which the next start of the run deletes
    (:func:`cyclecorr.train.resume.remove_partial_files`)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError("storage_options are not supported by cyclecorr's checkpoint writer")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            torch.save(checkpoint, f)


class CountSkippedImages(Callback):
    """Logs how many unreadable images the dataset skipped (found by the start-up scan, plus those
    met later in this process)."""

    def __init__(self, dataset):
        self.dataset = dataset

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        skipped = getattr(self.dataset, "skipped", None)
        if skipped is not None and trainer.global_step % max(1, trainer.log_every_n_steps) == 0:
            module.log("train/skipped_images", float(len(skipped)), on_step=True, sync_dist=False)


class StepsProgressBar(TQDMProgressBar):
    """The progress bar counts the steps this epoch will really run: with ``max_steps`` shorter
    than an epoch the total is ``max_steps``, not the epoch's batch count."""

    def on_train_epoch_start(self, trainer, *args) -> None:
        super().on_train_epoch_start(trainer, *args)
        total = self.total_train_batches
        if trainer.max_steps and trainer.max_steps > 0 and isinstance(total, (int, float)) and math.isfinite(total):
            done = trainer.fit_loop.epoch_loop.batch_progress.current.ready
            left = trainer.max_steps - trainer.global_step + done
            if left < total:
                self.train_progress_bar.reset(int(left))
                self.train_progress_bar.n = done
                self.train_progress_bar.refresh()


# Lightning lines that say nothing to a cyclecorr user (hardware we do not use, advertisements,
# the stop reason our own summary states in words).
_NOISE = ("💡 Tip", "GPU available", "TPU available", "HPU available", "`Trainer.fit` stopped", "Seed set to",
          "You are using a CUDA device")


class _DropNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).startswith(_NOISE)


def quiet_lightning() -> None:
    """One line per message: Lightning's loggers lose their own handlers (the root logger prints,
    once) and the lines in ``_NOISE``. Idempotent."""
    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logger = logging.getLogger(name)
        for handler in list(logger.handlers):
            if isinstance(handler, logging.StreamHandler):
                logger.removeHandler(handler)
        logger.propagate = True
        if not any(isinstance(f, _DropNoise) for f in logger.filters):
            logger.addFilter(_DropNoise())
    # Sub-loggers (lightning.pytorch.utilities.rank_zero, ...) log through their parents' handlers
    # but not through their filters: filter on the root's handlers too.
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, _DropNoise) for f in handler.filters):
            handler.addFilter(_DropNoise())
