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

Beyond the paper (each off by default; docs/training.md, "Beyond the paper"):

* ``anchor.weight`` mu > 0: ``loss += mu * mean_cells(1 - cos(desc, desc_start))`` over the stack
  the network describes (``[A, A^, B]``; ``[A, A^]`` for identical view; ``[A, B]`` given
  correspondences), with ``desc_start`` from a frozen copy of the start network (``anchor_net``).
* ``teacher.ema`` d > 0: B's descriptors come from a mean teacher (``teacher_net``, no gradient),
  ``teacher <- d * teacher + (1 - d) * network`` after every optimizer step. The cycle's gradient
  still reaches the network through A (the query and the distribution over B) and A^.

Both copies are submodules (in every checkpoint, so a resumed run is exact) and never exported.
"""

from __future__ import annotations

import logging
from typing import Any

import lightning.pytorch as pl
import torch
import torch.nn.functional as F
from kornia.augmentation import ColorJitter

from cyclecorr.foreground.randomize import randomize_background, shifted_replacements
from cyclecorr.geometry.augment import PairAugmentation, sample_keypoints
from cyclecorr.losses import LOSSES, create_loss, needs_correspondences, uses_image_b
from cyclecorr.losses.base import masked_mean
from cyclecorr.models import DescriptorNet, create_model
from cyclecorr.models.head_init import freeze_batchnorm, freeze_early_layers
from cyclecorr.ops.correspondence import DEFAULT_TEMPERATURE
from cyclecorr.train.config import check_option_combinations, check_value
from cyclecorr.train.frozen import copy_weights, ema_update, frozen_copy, mirrored_forward
from cyclecorr.train.resume import step_seed

log = logging.getLogger("cyclecorr.train")


def loss_conf(conf: dict[str, Any], name: str | None = None) -> dict[str, Any]:
    """The loss section of a training config, in the form the loss class ``name`` (default: the
    chosen one, ``loss.name``) takes: the keys of its ``default_conf``, from the section's flat keys
    (``loss.temperature``, ``loss.quantile``, ...). A nested default is a sub-loss's settings
    (cycle+identical: ``cycle``, ``identical``, which name no reduction: the combined loss owns it,
    losses/combined.py), filled from the same flat keys. An unknown name lists the registered ones."""
    section = conf["loss"]

    def fill(defaults: dict[str, Any]) -> dict[str, Any]:
        return {key: fill(default) if isinstance(default, dict) else section[key]
                for key, default in defaults.items() if isinstance(default, dict) or (key in section and key != "name")}

    return fill(getattr(LOSSES.get(name or section["name"]), "default_conf", {}))


def anchor_distance(desc: torch.Tensor, desc_start: torch.Tensor) -> torch.Tensor:
    """Mean over all cells of ``1 - cos`` between two ``(B, D, h, w)`` unit descriptor maps: 0 where
    the network still describes as the start did, up to 2. Scalar tensor, with ``desc``'s graph."""
    return (1.0 - (desc.float() * desc_start.float()).sum(dim=1)).mean()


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
        model_conf = conf["model"]
        # head: absent from configurations saved before it was a training key (their default)
        head = dict(model_conf.get("head") or DescriptorNet.default_conf["head"])
        self.model = create_model(model_conf["backbone"], dim=model_conf["dim"], pretrained=model_conf["pretrained"],
                                  weights=model_conf["weights"], head=head)
        # the model file carries the loss's temperature: tracking and viewing match at it
        self.model.temperature = float(conf["loss"].get("temperature", DEFAULT_TEMPERATURE))
        if conf["trainer"].get("channels_last"):
            self.model.to(memory_format=torch.channels_last)  # saved weights stay in the standard order
        if model_conf.get("frozen_fraction"):
            freeze_early_layers(self.model, float(model_conf["frozen_fraction"]))
        self.loss_name = conf["loss"]["name"]
        self.loss = create_loss(self.loss_name, loss_conf(conf), stride=self.model.stride)
        self.supervised = needs_correspondences(self.loss_name)
        if not self.supervised:
            self.augment = PairAugmentation(conf["augment"])
            self.jitter_a = ColorJitter(brightness=0.2, contrast=0.2, p=1.0)
        # Beyond the paper: absent from configurations saved before they existed (then off).
        self.anchor_weight = float((conf.get("anchor") or {}).get("weight", 0.0))
        self.teacher_decay = float((conf.get("teacher") or {}).get("ema", 0.0))
        self.joint_collage_weight = float((conf.get("joint_collage") or {}).get("weight", 0.0))
        self.collage_loss = (create_loss("distributional", loss_conf(conf, "distributional"), stride=self.model.stride)
                             if self.joint_collage_weight > 0 else None)
        check_option_combinations(conf)  # teacher.ema with a loss that matches through B (as build_config checks)
        # Copies of the network as built here; train() sets them again once the start weights are
        # final (PCA head, --init weights), and a resumed run loads them from its checkpoint.
        self.anchor_net = frozen_copy(self.model) if self.anchor_weight > 0 else None
        self.teacher_net = frozen_copy(self.model) if self.teacher_decay > 0 else None
        self.skipped_steps = 0  # non-finite losses
        self.empty_steps = 0  # supervised batches without a valid correspondence
        self.used_batches = 0  # batches that reached the loss (in this process)

    # model.freeze_batchnorm: every way into training mode puts the BatchNorm layers back in eval
    # mode (Lightning does not call train() at the start of fit, so the hooks do it too).
    def train(self, mode: bool = True):
        super().train(mode)
        if mode:
            self._freeze_batchnorm()
        for net in self.frozen_copies():
            net.eval()  # run only through mirrored_forward, which takes the network's layer modes
        return self

    # -- the frozen copies (anchor.weight, teacher.ema) -----------------------------------------
    def frozen_copies(self) -> list[torch.nn.Module]:
        """The anchor's start network and the teacher, those that are on."""
        return [net for net in (self.anchor_net, self.teacher_net) if net is not None]

    def reset_frozen_copies(self) -> None:
        """Make the anchor and the teacher copies of the network as it is now: called once the
        start weights are final (after the PCA head or the --init weights), never on a resume."""
        for net in self.frozen_copies():
            copy_weights(net, self.model)

    def optimizer_step(self, epoch: int, batch_idx: int, optimizer, optimizer_closure=None) -> None:
        super().optimizer_step(epoch, batch_idx, optimizer, optimizer_closure)
        # Here, not in on_train_batch_end: the checkpoint callback saves in its on_train_batch_end,
        # which Lightning calls before the module's, and a checkpoint must hold the teacher of its
        # own step for a resumed run to be exact. Every optimizer step moves the teacher (a skipped
        # step too: the network did not change, and under DDP all ranks stay alike).
        if self.teacher_net is not None:
            ema_update(self.teacher_net, self.model, self.teacher_decay)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Fit a checkpoint's copies to this run's options before Lightning loads it (strictly)."""
        state = checkpoint.get("state_dict", {})
        for name, on in (("anchor_net", self.anchor_net is not None), ("teacher_net", self.teacher_net is not None)):
            prefix = f"{name}."
            held = [k for k in state if k.startswith(prefix)]
            if held and not on:
                log.warning("the checkpoint holds a %s that this run does not use: dropped", name)
                for k in held:
                    del state[k]
            elif on and not held:
                if name == "anchor_net":
                    raise ValueError(
                        "anchor.weight is on but the checkpoint holds no start network (the run began without "
                        "the anchor, and its start is gone): keep anchor.weight=0 to resume, or start anew "
                        "(--resume none)"
                    )
                log.warning("teacher.ema is on but the checkpoint holds no teacher: the teacher starts as the "
                            "checkpoint's network")
                state.update({prefix + k[len("model."):]: v for k, v in list(state.items()) if k.startswith("model.")})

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
            randomize = self.conf["background"]["randomize"]
            if randomize > 0 and mask_a is not None and mask_b is not None:
                # Position in a static scene must stop being a shortcut: new backgrounds for A^, B.
                ahat = self.new_background(ahat, view_ahat.mask, randomize)
                b = self.new_background(b, view_b.mask, randomize)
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
        uses_b = uses_image_b(self.loss_name)
        stack = torch.cat([a, ahat, b] if uses_b else [a, ahat])
        desc = self.model(stack)
        if not uses_b:
            desc_b = None
        elif self.teacher_net is not None:  # never with identical view (checked in __init__)
            desc_b = self.teacher_descriptors(stack, 2 * n)
        else:
            desc_b = desc[2 * n :]
        data = {
            "desc_a": desc[:n],
            "desc_ahat": desc[n : 2 * n],
            "desc_b": desc_b,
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
        if self.anchor_net is not None:
            data["anchor"] = anchor_distance(desc, mirrored_forward(self.model, self.anchor_net, stack))
        return data

    def teacher_descriptors(self, stack: torch.Tensor, start: int) -> torch.Tensor:
        """The teacher's ``(B, D, h, w)`` descriptors of ``stack[start:]`` (B's views), no gradient.

        Where a BatchNorm layer trains (batch statistics), the teacher sees the whole ``(3B, 3, H, W)``
        stack as the network does, so both normalise alike; otherwise every image is described on
        its own and B's views alone give the same maps at a third of the cost."""
        batch_dependent = any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.training
                              for m in self.model.modules())
        if batch_dependent:
            return mirrored_forward(self.model, self.teacher_net, stack)[start:]
        return mirrored_forward(self.model, self.teacher_net, stack[start:])

    def new_background(self, images: torch.Tensor, masks: torch.Tensor, probability: float) -> torch.Tensor:
        kind = self.conf["background"]["replacement"]
        check_value("background.replacement", kind)  # as build_config checks it
        replacements = shifted_replacements(images) if kind == "shifted" else None
        return randomize_background(images, masks, replacements, probability=probability)

    def supervised_inputs(self, batch: dict[str, torch.Tensor], anchor: bool = True) -> dict[str, torch.Tensor]:
        """The distributional loss's inputs: A and B described, their given correspondences; with
        ``anchor`` (and ``anchor.weight``) the drift of both from the start network."""
        n = batch["image_a"].shape[0]
        stack = torch.cat([batch["image_a"], batch["image_b"]])
        desc = self.model(stack)
        data = {
            "desc_a": desc[:n],
            "desc_b": desc[n:],
            "points_a": batch["points_a"],
            "points_b": batch["points_b"],
            "valid": batch["valid"],
        }
        if anchor and self.anchor_net is not None:
            data["anchor"] = anchor_distance(desc, mirrored_forward(self.model, self.anchor_net, stack))
        return data

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int):
        # The step's random draws (augmentation, points, backgrounds) depend on (seed, step, rank)
        # only, so a resumed run repeats them exactly.
        torch.manual_seed(step_seed(self.conf["trainer"]["seed"], self.global_step, self.global_rank))
        if self.supervised and not bool(batch["valid"].any()):
            return self.skip_empty_batch()
        self.used_batches += 1
        data = self.supervised_inputs(batch) if self.supervised else self.unordered_inputs(batch)
        out = self.loss(data)
        loss = out.loss
        logs = {f"train/{k}": v for k, v in out.diagnostics.items()}
        logs.update(self.foreground_diagnostics(data, out.per_point))
        collage = batch.get("collage") if self.collage_loss is not None else None
        if collage is not None and bool(collage["valid"].any()):
            # joint_collage.weight: the collages' known correspondences in the same step (no anchor
            # term on them: the anchor holds the frames' descriptors)
            term = self.collage_loss(self.supervised_inputs(collage, anchor=False))
            loss = loss + self.joint_collage_weight * term.loss
            logs["train/collage"] = float(term.loss.detach())  # unweighted
        if "anchor" in data:
            loss = loss + self.anchor_weight * data["anchor"]
            logs["train/anchor"] = float(data["anchor"].detach())  # unweighted: the drift from the start
        if not torch.isfinite(loss):
            self.skipped_steps += 1
            self.log("train/skipped_steps", float(self.skipped_steps), on_step=True, sync_dist=False)
            if self.trainer.world_size > 1:
                # Every rank must take part in the all-reduce: a zero loss with zero gradients.
                return sum((p * 0.0).sum() for p in self.parameters() if p.requires_grad)
            return None  # Lightning skips the optimizer step
        logs["train/loss"] = float(loss.detach())
        logs["train/skipped_steps"] = float(self.skipped_steps)
        self.log_dict(logs, on_step=True, batch_size=batch["image_a"].shape[0])
        self.log("loss", loss.detach(), prog_bar=True, logger=False, batch_size=batch["image_a"].shape[0])
        return loss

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
        optim = self.conf["optim"]
        params = [p for p in self.model.parameters() if p.requires_grad]
        # The fused kernel (CPU and CUDA) is several times faster than the per-tensor loop.
        return torch.optim.AdamW(params, lr=optim["lr"], weight_decay=optim["weight_decay"], fused=True)
