"""The Lightning module: one training step of any cyclecorr loss.

Unordered images (identical view, cycle, cycle + identical):

* A is the loaded image with colour jitter only; A^ is A under a random geometric + colour
  augmentation with the known map ``A -> A^``; B is another image of the set, augmented
  independently (its map is never needed).
* ``N`` points are sampled in A where the map lands on real pixels of A^ (never on fill), and
  mapped exactly.
* One backbone forward over the stacked ``[A, A^, B]`` (``[A, A^]`` for identical view, which
  never uses B) gives stride-8 descriptor maps; the loss is computed on those (the paper trains
  on the low-resolution maps).

Given correspondences (``data.kind`` ``correspondences`` or ``rgbd``): the distributional loss from
A's points to their ground-truth locations in B.

A step whose loss is not finite is skipped (no optimizer update) and counted.
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
import torch.nn.functional as F
from kornia.augmentation import ColorJitter

from cyclecorr.foreground.randomize import randomize_background, shifted_replacements
from cyclecorr.geometry.augment import PairAugmentation, sample_keypoints
from cyclecorr.losses import LOSSES, create_loss, needs_correspondences
from cyclecorr.losses.base import masked_mean
from cyclecorr.models import DescriptorNet, create_model
from cyclecorr.models.head_init import freeze_batchnorm, freeze_early_layers
from cyclecorr.train.resume import step_seed


def loss_conf(conf: dict[str, Any]) -> dict[str, Any]:
    """The loss section of a training config, in the form the chosen loss class takes."""
    c = conf["loss"]
    cycle = {k: c[k] for k in ("temperature", "quantile", "quantile_drop", "variance_scaling", "variance_unit", "reduction")}
    identical = {k: c[k] for k in ("temperature", "reduction")}
    if c["name"] == "cycle":
        return cycle
    if c["name"] in ("identical", "distributional"):
        return identical
    if c["name"] == "cycle+identical":
        return {"weight_identical": c["weight_identical"], "cycle": cycle, "identical": identical}
    # Another registered loss: the loss settings its default_conf names (an unknown name lists the registered ones).
    defaults = getattr(LOSSES.get(c["name"]), "default_conf", {})
    return {k: c[k] for k in defaults if k in c and k != "name"}


def foreground_cells(mask: torch.Tensor, size: tuple[int, int], dilation: int = 1) -> torch.Tensor:
    """``(B, 1, H, W)`` pixel mask -> ``(B, h, w)`` bool stride cells holding any foreground pixel,
    grown by ``dilation`` cells (estimated masks miss object borders)."""
    cells = F.adaptive_max_pool2d((mask > 0.5).float(), tuple(size))
    if dilation > 0:
        cells = F.max_pool2d(cells, 2 * dilation + 1, stride=1, padding=dilation)
    return cells[:, 0] > 0.5


class DescriptorTrainer(pl.LightningModule):
    """Trains a ``DescriptorNet`` with the loss named in ``conf["loss"]["name"]``."""

    def __init__(self, conf: dict[str, Any]):
        super().__init__()
        self.save_hyperparameters({"conf": conf})
        self.conf = conf
        m = conf["model"]
        # head: absent from configurations saved before it was a training key (their default)
        head = dict(m.get("head") or DescriptorNet.default_conf["head"])
        self.model = create_model(m["backbone"], dim=m["dim"], pretrained=m["pretrained"], weights=m["weights"],
                                  head=head)
        if conf["trainer"].get("channels_last"):
            self.model.to(memory_format=torch.channels_last)  # saved weights stay in the standard order
        if m.get("frozen_fraction"):
            freeze_early_layers(self.model, float(m["frozen_fraction"]))
        self.loss_name = conf["loss"]["name"]
        self.loss = create_loss(self.loss_name, loss_conf(conf), stride=self.model.stride)
        self.supervised = needs_correspondences(self.loss_name)
        if not self.supervised:
            self.augment = PairAugmentation(conf["augment"])
            self.jitter_a = ColorJitter(brightness=0.2, contrast=0.2, p=1.0)
        self.skipped_steps = 0  # non-finite losses
        self.empty_steps = 0  # supervised batches without a valid correspondence
        self.used_batches = 0  # batches that reached the loss (in this process)

    # model.freeze_batchnorm: every way into training mode puts the BatchNorm layers back in eval
    # mode (Lightning does not call train() at the start of fit, so the hooks do it too).
    def train(self, mode: bool = True):
        super().train(mode)
        if mode:
            self._freeze_batchnorm()
        return self

    def _freeze_batchnorm(self) -> None:
        if self.conf["model"].get("freeze_batchnorm"):
            freeze_batchnorm(self.model)
        elif self.conf["model"].get("frozen_fraction"):
            freeze_batchnorm(self.model, only_frozen=True)  # frozen layers keep their statistics

    def on_train_start(self) -> None:
        self._freeze_batchnorm()

    def on_train_epoch_start(self) -> None:
        self._freeze_batchnorm()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model(images)

    # -- one step -----------------------------------------------------------------------------
    def unordered_inputs(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Augment, sample points, describe: the loss inputs for identical / cycle / combined."""
        image_a, image_b = batch["image_a"], batch["image_b"]
        mask_a, mask_b = batch.get("mask_a"), batch.get("mask_b")
        with torch.no_grad():
            a = self.jitter_a(image_a)
            view_ahat = self.augment(image_a, mask_a)
            view_b = self.augment(image_b, mask_b)
            ahat, b = view_ahat.image, view_b.image
            p = self.conf["background"]["randomize"]
            if p > 0 and mask_a is not None and mask_b is not None:
                # Position in a static scene must stop being a shortcut: new backgrounds for A^, B.
                ahat = self.new_background(ahat, view_ahat.mask, p)
                b = self.new_background(b, view_b.mask, p)
            sample = sample_keypoints(
                view_ahat,
                self.conf["sampling"]["num_points"],
                foreground=mask_a,
                foreground_fraction=self.conf["sampling"]["foreground_fraction"] if mask_a is not None else 0.0,
            )
        n = image_a.shape[0]
        # Identical view never looks at B: describing it would cost a third of the step (B is
        # still drawn and augmented above, so the step's random numbers stay the same). With
        # BatchNorm in training mode its batch statistics then come from A and A^ alone.
        uses_b = self.loss_name != "identical"
        desc = self.model(torch.cat([a, ahat, b] if uses_b else [a, ahat]))
        data = {
            "desc_a": desc[:n],
            "desc_ahat": desc[n : 2 * n],
            "desc_b": desc[2 * n :] if uses_b else None,
            "points_a": sample.points_a,
            "points_ahat": sample.points_b,
            "valid": sample.valid,
            "on_foreground": sample.on_foreground if mask_a is not None else None,
            "image_size": tuple(image_a.shape[-2:]),
        }
        if self.conf["background"]["foreground_cycle"] and mask_a is not None and view_b.mask is not None:
            data["foreground_b"] = foreground_cells(
                view_b.mask, desc.shape[-2:], self.conf["background"]["foreground_cycle_dilation"]
            )
        return data

    def new_background(self, images: torch.Tensor, masks: torch.Tensor, probability: float) -> torch.Tensor:
        kind = self.conf["background"]["replacement"]
        if kind not in ("textures", "shifted"):
            raise ValueError(f"background.replacement must be textures or shifted, got {kind!r}")
        replacements = shifted_replacements(images) if kind == "shifted" else None
        return randomize_background(images, masks, replacements, probability=probability)

    def supervised_inputs(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        n = batch["image_a"].shape[0]
        desc = self.model(torch.cat([batch["image_a"], batch["image_b"]]))
        return {
            "desc_a": desc[:n],
            "desc_b": desc[n:],
            "points_a": batch["points_a"],
            "points_b": batch["points_b"],
            "valid": batch["valid"],
        }

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int):
        # The step's random draws (augmentation, points, backgrounds) depend on (seed, step, rank)
        # only, so a resumed run repeats them exactly.
        torch.manual_seed(step_seed(self.conf["trainer"]["seed"], self.global_step, self.global_rank))
        if self.supervised and not bool(batch["valid"].any()):
            return self.skip_empty_batch()
        self.used_batches += 1
        data = self.supervised_inputs(batch) if self.supervised else self.unordered_inputs(batch)
        out = self.loss(data)
        logs = {f"train/{k}": v for k, v in out.diagnostics.items()}
        logs.update(self.foreground_diagnostics(data, out.per_point))
        if not torch.isfinite(out.loss):
            self.skipped_steps += 1
            self.log("train/skipped_steps", float(self.skipped_steps), on_step=True, sync_dist=False)
            if self.trainer.world_size > 1:
                # Every rank must take part in the all-reduce: a zero loss with zero gradients.
                return sum((p * 0.0).sum() for p in self.parameters() if p.requires_grad)
            return None  # Lightning skips the optimizer step
        logs["train/loss"] = float(out.loss.detach())
        logs["train/skipped_steps"] = float(self.skipped_steps)
        self.log_dict(logs, on_step=True, batch_size=batch["image_a"].shape[0])
        self.log("loss", out.loss.detach(), prog_bar=True, logger=False, batch_size=batch["image_a"].shape[0])
        return out.loss

    # Training that never sees a correspondence must not end as "model written" with loss 0.
    EMPTY_STEPS_LIMIT = 20

    def skip_empty_batch(self):
        self.empty_steps += 1
        if self.used_batches == 0 and self.empty_steps >= self.EMPTY_STEPS_LIMIT:
            raise ValueError(
                f"the first {self.empty_steps} batches hold no valid correspondence (all points empty, outside "
                "the images or filtered out): check the correspondence files / depth and poses, or the image size"
            )
        self.log("train/empty_steps", float(self.empty_steps), on_step=True, sync_dist=False)
        if self.trainer.world_size > 1:
            return sum((p * 0.0).sum() for p in self.parameters() if p.requires_grad)
        return None

    @staticmethod
    def foreground_diagnostics(data: dict[str, Any], per_point: dict[str, torch.Tensor] | None) -> dict[str, float]:
        """Where the points fall when foreground masks exist (static-background training)."""
        fg = data.get("on_foreground")
        if fg is None or per_point is None:
            return {}
        valid = data["valid"].bool()
        fg = fg.bool() & valid
        bg = ~fg & valid
        keep = per_point.get("keep", valid)
        logs = {
            "train/fg/sampled_fraction": float(masked_mean(fg.float(), valid)),
            "train/fg/kept_fraction": float(masked_mean(fg.float(), keep)),
        }
        if "variance" in per_point:
            logs["train/fg/variance_fg"] = float(masked_mean(per_point["variance"], fg))
            logs["train/fg/variance_bg"] = float(masked_mean(per_point["variance"], bg))
        return logs

    def configure_optimizers(self):
        o = self.conf["optim"]
        params = [p for p in self.model.parameters() if p.requires_grad]
        # The fused kernel (CPU and CUDA) is several times faster than the per-tensor loop.
        return torch.optim.AdamW(params, lr=o["lr"], weight_decay=o["weight_decay"], fused=True)
