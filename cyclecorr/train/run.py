"""Build the data, the module and the Lightning trainer from a config, and run training.

Output folder layout (``conf["out"]``)::

    config.yaml               the full configuration of the run
    camera.json               the fixed-camera test of the training images (unordered sets only)
    checkpoints/last.ckpt     latest training state (weights, optimizer, step): resume point
    checkpoints/step=*.ckpt   the latest checkpoint of those written every ``trainer.checkpoint_every``
                              steps (Lightning keeps one)
    model.safetensors(.json)  the descriptor network alone (loads without training code): the
                              best-scoring model by validation, the start included; without
                              validation the network at the last step
    last.safetensors(.json)   the network at the last step
    split.json                the held-out validation images (never trained on; only when a share
                              of an unordered set is held out)
    validation/step=N.safetensors(.json)  every scored model (validation.save_models only)
    neighbours.json           B's candidates per training image (pairing.mode retrieval only)
    summary.json              with validation: start, best and last scores and which model was
                              written; without: that the last model was written
    tb/                       TensorBoard logs
    csv/version_N/metrics.csv the same scalars as CSV, one folder per (re)start
"""

from __future__ import annotations

import json
import logging
import warnings
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
import yaml
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

from cyclecorr.conf import ConfigValueError
from cyclecorr.files import atomic_path, atomic_write_text
from cyclecorr.losses import LOSSES, needs_correspondences
from cyclecorr.models.checkpoint import read_training_checkpoint
from cyclecorr.models.head_init import pca_init_head
from cyclecorr.train.callbacks import (
    CheckedCheckpoint,
    CountSkippedImages,
    ExportModel,
    RunFolderCheckpointIO,
    StepsProgressBar,
)
from cyclecorr.train.config import check_option_combinations, check_value
from cyclecorr.train.datasets import DATA_KINDS, build_dataset, is_image_folder, with_joint_collages
from cyclecorr.train.module import DescriptorTrainer
from cyclecorr.train.pairing import retrieval_candidates
from cyclecorr.train.resume import StepSampler, newest_valid_checkpoint, remove_partial_files
from cyclecorr.train.validation import build_validation, unvalidated_summary, write_summary

log = logging.getLogger("cyclecorr.train")


def _names(names: list[str]) -> str:
    return ", ".join(names[:-1]) + " or " + names[-1] if len(names) > 1 else "".join(names)


def check_loss_matches_data(conf: dict[str, Any]) -> None:
    """The loss and the data kind agree on given correspondences (both from their registries)."""
    loss, kind = conf["loss"]["name"], conf["data"]["kind"]
    if needs_correspondences(loss) != DATA_KINDS.get(kind).correspondences:
        supervised = [n for n in LOSSES if needs_correspondences(n)]
        given = [n for n, k in DATA_KINDS.items() if k.correspondences]
        unordered = [n for n, k in DATA_KINDS.items() if not k.correspondences]
        raise ValueError(
            f"loss {loss!r} does not fit data.kind {kind!r}: the {_names(supervised)} loss"
            f"{'es need' if len(supervised) > 1 else ' needs'} correspondences (kind {_names(given)}); "
            f"the other losses need unordered images (kind {_names(unordered)})"
        )


def report_camera(dataset, conf: dict[str, Any]) -> dict[str, Any] | None:
    """Say at training start whether the set looks fixed-camera, and what that implies."""
    paths = getattr(dataset, "paths", None)
    if not is_image_folder(conf["data"]["kind"]) or not paths:
        return None
    from cyclecorr.foreground import camera_report
    from cyclecorr.foreground.background import describe_camera

    report = camera_report(paths, long_side=max(conf["data"]["size"]))
    verdict = "fixed camera" if report["fixed_camera"] else "moving camera"
    log.info("%d images; %s (%s)", len(paths), verdict, describe_camera(report))
    if report["fixed_camera"] and not conf["data"]["masks"]:
        log.warning(
            "a fixed camera and no foreground masks: most sampled points will lie on the static background, "
            "which the losses can solve by encoding image position (docs/foreground.md). Consider "
            "`cyclecorr prepare --masks auto` and then --masks DIR --config fixed-camera (after the base preset)"
        )
    elif report["fixed_camera"] and not conf["background"]["randomize"]:
        log.info("fixed camera with masks: `--config fixed-camera` adds the measured static-background settings "
                 "(background randomisation, full-rotation augmentation, PCA head; docs/foreground.md)")
    return report


def load_initial_weights(module: DescriptorTrainer, path: str) -> None:
    """Initialise the network from an earlier model: weights only, the optimizer starts fresh."""
    from cyclecorr.models.checkpoint import load_network_weights
    from cyclecorr.models.weights import short_list, state_dict_differences

    p = Path(path)
    state = load_network_weights(p)  # model, run folder or training checkpoint; clear errors naming the file
    missing, unexpected, shapes = state_dict_differences(module.model.state_dict(), state)
    if missing or unexpected or shapes:
        detail = "; ".join(part for part in (f"tensors of other shapes: {short_list(shapes, 3)}" if shapes else "",
                                             f"missing: {short_list(missing, 3)}" if missing else "",
                                             f"unexpected: {short_list(unexpected, 3)}" if unexpected else "") if part)
        raise ValueError(f"{p}: does not fit the model of this run ({len(missing)} missing, {len(unexpected)} "
                         f"unexpected keys, {len(shapes)} of other shapes: {detail}); use the model.backbone, "
                         "model.dim and model.head it was trained with")
    module.model.load_state_dict(state)
    log.info("initialised the network from %s (fresh optimizer)", p)


# The hardware settings Lightning checks when the trainer is built (config key -> Trainer argument).
TRAINER_KEYS = {"trainer.accelerator": "accelerator", "trainer.devices": "devices", "trainer.strategy": "strategy",
                "trainer.num_nodes": "num_nodes", "trainer.precision": "precision"}


def check_trainer_settings(conf: dict[str, Any]) -> None:
    """Lightning's own checks of accelerator, devices, strategy, nodes and precision, before any
    data is read: a trainer is built with them alone (nothing is written, no process started).

    ``--accelerator gpu`` on a machine without one, ``--devices 0`` or ``--devices abc`` are a
    :class:`~cyclecorr.conf.ConfigValueError` naming the key, the value and Lightning's reason.
    """
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    t = conf["trainer"]
    kwargs = {arg: t[key.split(".")[1]] for key, arg in TRAINER_KEYS.items()}
    kwargs["precision"] = precision_for(conf)
    previous = logging.root.manager.disable
    logging.disable(logging.INFO)  # the probe's "GPU available: ..." lines belong to the real trainer
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pl.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                       enable_model_summary=False, **kwargs)
    except (MisconfigurationException, ValueError, TypeError) as err:
        text = " ".join(str(err).split())
        # the key Lightning's message is about (its messages on devices name the accelerator too)
        words = {"trainer.devices": ("devices",), "trainer.strategy": ("strategy",), "trainer.precision": ("precision",),
                 "trainer.num_nodes": ("num_nodes", "nodes"), "trainer.accelerator": ("accelerator", "gpu", "backend")}
        key = next((k for k, found in words.items() if any(w in text.lower() for w in found)), "trainer.accelerator")
        settings = ", ".join(f"{k} {t[k.split('.')[1]]!r}" for k in ("trainer.accelerator", "trainer.devices"))
        hint = {"trainer.accelerator": "auto (what this machine has), cpu, or a GPU kind it has (cuda, mps)",
                "trainer.devices": "auto, a count >= 1, or a list of device ids the accelerator has",
                "trainer.strategy": "auto, ddp, ... (Lightning's strategy names)"}.get(key)
        raise ConfigValueError(f"config {key}: {t[key.split('.')[1]]!r} is refused by Lightning here ({settings}): "
                               f"{text[:300]}" + (f"; use {hint}" if hint else ""), key) from None
    finally:
        logging.disable(previous)


ARCHITECTURE_KEYS = ("backbone", "dim", "head")


def check_model_fits(conf: dict[str, Any], path: str | Path, what: str) -> bool:
    """``ValueError`` naming ``path`` when the network stored there (its saved configuration) has
    another backbone, descriptor dimension or head than ``conf["model"]``; checked before the data
    scan. ``False`` for a file without a stored configuration (a checkpoint without hyper-parameters):
    its tensors are compared when the network exists (:func:`check_checkpoint_tensors`)."""
    from cyclecorr.models.checkpoint import stored_model_config
    from cyclecorr.models.descriptor import DescriptorNet

    stored = stored_model_config(path)
    if stored is None:
        return False
    wanted = conf["model"]
    default_head = DescriptorNet.default_conf["head"]
    differ = []
    for key in ARCHITECTURE_KEYS:
        have, want = stored.get(key), wanted.get(key)
        if key == "head":
            have, want = {**default_head, **(have or {})}, {**default_head, **(want or {})}
        if have != want:
            differ.append(f"model.{key} is {have!r} there but {want!r} here")
    if differ:
        hint = (" (--set model.dim=..., --backbone ...), or resume with the run's own config.yaml, or "
                "--resume none / another --out to start anew" if what == "resume" else
                " (--backbone ..., --set model.dim=...)")
        raise ValueError(f"{path}: the {'checkpoint to resume' if what == 'resume' else 'start model (--init)'} "
                         f"does not fit this run's network: {'; '.join(differ)}; use the same settings{hint}")
    return True


def check_checkpoint_tensors(module: DescriptorTrainer, path: Path) -> None:
    """``ValueError`` naming the training checkpoint ``path`` when its ``model.*`` tensors do not fit
    ``module``'s network (names or shapes), before Lightning would fail on them while loading."""
    from cyclecorr.models.weights import short_list, state_dict_differences

    state = {k[len("model."):]: v for k, v in read_training_checkpoint(path)["state_dict"].items()
             if k.startswith("model.")}
    missing, unexpected, shapes = state_dict_differences(module.model.state_dict(), state)
    if missing or unexpected or shapes:
        raise ValueError(f"{path}: the checkpoint to resume does not fit this run's network ({len(missing)} missing, "
                         f"{len(unexpected)} unexpected, {len(shapes)} tensors of other shapes: "
                         f"{short_list(shapes or missing or unexpected, 3)}); resume with the run's own settings, or "
                         "--resume none / another --out to start anew")


def check_split_file(path: Path) -> None:
    """``ValueError`` naming ``path`` (a run's ``split.json``) unless it is a JSON object whose
    ``validation`` entry lists image paths; a missing file passes (a new run writes it)."""
    if not path.is_file():
        return
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path}: cannot read the run's validation split ({err}); delete it to split anew") from None
    if not isinstance(record, dict):
        raise ValueError(f"{path}: expected a JSON object with a 'validation' list, got {type(record).__name__}; "
                         "delete the file to split anew")
    held = record.get("validation")
    if not isinstance(held, list) or not all(isinstance(p, str) for p in held):
        raise ValueError(f"{path}: 'validation' must be a list of image paths, got {held!r:.80}; delete the file to "
                         "split anew")


def resolve_resume(out: Path, resume: str | None) -> tuple[Path | None, int]:
    """The training checkpoint a run resumes from and its step: ``"auto"`` the newest valid one in
    ``OUT/checkpoints``, a path that checkpoint, ``None`` none (``(None, 0)``)."""
    if resume == "auto":
        return newest_valid_checkpoint(out / "checkpoints")
    if resume:
        return Path(resume), int(read_training_checkpoint(resume).get("global_step", 0))
    return None, 0


def check_validation_folder(conf: dict[str, Any]) -> None:
    """:class:`~cyclecorr.conf.ConfigValueError` (key ``validation.root``) when the validation
    folder is the training folder, lies inside it or holds it: its images would be trained on and
    then scored as held out."""
    val, data = conf["validation"]["root"], conf["data"]["root"]
    if not val or not data:
        return
    v, d = Path(val).resolve(), Path(data).resolve()
    if v == d or d in v.parents or v in d.parents:
        how = "is the training folder (data.root)" if v == d else (
            "lies inside the training folder (data.root)" if d in v.parents else "holds the training folder (data.root)")
        raise ConfigValueError(
            f"config validation.root: {val} {how}: its images would be trained on and scored as held out; "
            "give a folder of other images, or leave it out to hold out a share of the data (--val-fraction)",
            "validation.root")


def check_fresh_run_folder(out: Path) -> None:
    """``ValueError`` naming the run folder when a run that starts anew (``--resume none``) would
    write into the checkpoints of an earlier run there (its ``step=N.ckpt`` would be mixed with the
    new ones, and ``--resume auto`` would later pick whichever has the highest step)."""
    ckpt_dir = out / "checkpoints"
    old = sorted(ckpt_dir.glob("*.ckpt")) if ckpt_dir.is_dir() else []
    if old:
        shown = ", ".join(p.name for p in old[:3]) + (", ..." if len(old) > 3 else "")
        raise ConfigValueError(
            f"{out} holds the checkpoints of an earlier run ({len(old)} in {ckpt_dir}: {shown}); "
            "starting anew there (--resume none) would mix them with this run's: give another --out, delete "
            f"{ckpt_dir} to start anew in this folder, or --resume auto to continue that run", "out")


def check_run_start(conf: dict[str, Any], ckpt_path: Path | None, fresh: bool = False) -> bool:
    """The checks that need no data, before the data scan: Lightning's hardware settings, the
    validation folder, the run folder's ``split.json`` (and with ``fresh``, a run started anew on
    purpose, that it holds no earlier checkpoints), and that the resumed checkpoint or the start
    model fits. ``False`` when that file stores no configuration to compare (its tensors are
    compared on loading)."""
    check_trainer_settings(conf)
    check_validation_folder(conf)
    if fresh:
        check_fresh_run_folder(Path(conf["out"]))
    check_split_file(Path(conf["out"]) / "split.json")
    if ckpt_path is not None:
        return check_model_fits(conf, ckpt_path, "resume")
    if conf["init"]:
        return check_model_fits(conf, conf["init"], "init")
    return True


def init_head(module: DescriptorTrainer, loader, conf: dict[str, Any]) -> dict[str, float]:
    """``model.head_init``: set the head from the first training batches (fresh starts only: a
    resumed run or ``init`` weights keep theirs)."""
    check_value("model.head_init", conf["model"]["head_init"])  # as build_config checks it
    count = int(conf["model"]["head_init_batches"])
    images = (batch["image_a"] for _, batch in zip(range(count), loader))
    info = pca_init_head(module.model, images)
    log.info("head initialised from PCA of %d feature vectors (%.0f%% of their variance)",
             int(info["samples"]), 100 * info["explained_variance"])
    return info


def precision_for(conf: dict[str, Any]) -> str:
    p = conf["trainer"]["precision"]
    if p != "auto":
        return str(p)
    return "16-mixed" if torch.cuda.is_available() and conf["trainer"]["accelerator"] in ("auto", "gpu", "cuda") else "32-true"


def train(
    conf: dict[str, Any],
    resume: str | None = "auto",
    extra_callbacks: list[Callback] | None = None,
    dataset: torch.utils.data.Dataset | None = None,
    images=None,
) -> Path:
    """Train as configured; returns the path of the exported ``model.safetensors``.

    ``dataset``: train on this dataset instead of the one ``conf["data"]`` describes (items as the
    built-in datasets yield them: ``image_a``, ``image_b`` and, for the distributional loss,
    ``points_a``, ``points_b``, ``valid``).

    ``resume``: ``"auto"`` continues from the newest valid checkpoint in ``OUT/checkpoints`` when
    there is one (a killed run started again with the same command goes on where it stopped, and
    ends with the weights it would have had; a finished run started with a larger
    ``trainer.max_steps`` continues to the new length), a path resumes from that training
    checkpoint, ``None`` starts anew.

    ``images``: the :func:`cyclecorr.data.folder.scan_images` of ``data.root`` made before (by
    ``cyclecorr train``): the dataset takes its readable images, no second scan.
    """
    if dataset is None:
        check_loss_matches_data(conf)
    check_option_combinations(conf)
    out = Path(conf["out"])
    pl.seed_everything(conf["trainer"]["seed"], workers=True, verbose=False)
    remove_partial_files(out, out / "checkpoints", out / "validation")
    ckpt_path, start_step, compared = _resolve_start(conf, out, resume)

    if dataset is None:
        dataset = build_dataset(conf, images=images)
    camera = report_camera(dataset, conf)
    validation = build_validation(conf, dataset, out)  # holds its images out of the dataset
    per_epoch = _batches_per_epoch(conf, dataset)
    # joint_collage.weight: collages of the frames the run trains on (after the split), beside them
    loader = _training_loader(conf, with_joint_collages(conf, dataset), per_epoch, start_step)
    module = _start_module(conf, dataset, ckpt_path, compared)
    _set_retrieval_candidates(conf, dataset, module, out, resuming=ckpt_path is not None)
    _write_run_files(conf, out, camera)

    callbacks = _callbacks(conf, out, dataset, validation, extra_callbacks)
    trainer = _make_trainer(conf, out, per_epoch, callbacks)
    _fit(trainer, module, loader, ckpt_path, start_step)
    _finish_run(trainer, module, validation, out)
    return out / "model.safetensors"


def _resolve_start(conf: dict[str, Any], out: Path, resume: str | None) -> tuple[Path | None, int, bool]:
    """The checkpoint to resume from (or ``None``), its step, and whether :func:`check_run_start`
    already compared it with this run; ``ValueError`` when it is at or past ``trainer.max_steps``
    (nothing to train)."""
    ckpt_path, start_step = resolve_resume(out, resume)
    compared = check_run_start(conf, ckpt_path, fresh=not resume)
    max_steps = int(conf["trainer"]["max_steps"])
    if ckpt_path is not None and max_steps >= 0 and start_step >= max_steps:
        raise ValueError(
            f"{out} is at step {start_step} ({ckpt_path.name}), "
            + ("already finished" if start_step == max_steps else f"past the requested {max_steps} steps")
            + ": nothing to train (a larger --steps continues it; another --out or --resume none starts anew)"
        )
    return ckpt_path, start_step, compared


def _batches_per_epoch(conf: dict[str, Any], dataset) -> int:
    """``trainer.batches_per_epoch``, or fewer when the dataset holds fewer full batches."""
    t = conf["trainer"]
    return min(int(t["batches_per_epoch"]), len(dataset) // int(t["batch_size"]))


def _training_loader(conf: dict[str, Any], dataset, per_epoch: int, start_step: int) -> torch.utils.data.DataLoader:
    """The training loader: the data of step k depend on (seed, k) only, so a resumed run picks up
    the epoch's order where it stopped."""
    t = conf["trainer"]
    sampler = StepSampler(len(dataset), t["seed"], epoch=start_step // max(per_epoch, 1),
                          skip=(start_step % max(per_epoch, 1)) * int(t["batch_size"]))
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=t["batch_size"],
        sampler=sampler,
        num_workers=conf["data"]["num_workers"],
        drop_last=True,
        persistent_workers=conf["data"]["num_workers"] > 0,
    )


def _start_module(conf: dict[str, Any], dataset, ckpt_path: Path | None, compared: bool) -> DescriptorTrainer:
    """The Lightning module with its start weights: checked against the checkpoint it resumes from
    (unless :func:`check_run_start` did), else from ``init`` or an initialised head, and with the
    frozen copies (the anchor's start network, the teacher) set to those start weights."""
    t = conf["trainer"]
    module = DescriptorTrainer(conf)
    if ckpt_path is not None and not compared:
        check_checkpoint_tensors(module, ckpt_path)
    if conf["init"] and ckpt_path is None:
        load_initial_weights(module, conf["init"])
    elif ckpt_path is None and conf["model"]["head_init"] != "random":
        head_loader = torch.utils.data.DataLoader(dataset, batch_size=t["batch_size"], shuffle=False,
                                                  sampler=StepSampler(len(dataset), t["seed"] + 1))
        init_head(module, head_loader, conf)
    if ckpt_path is None:
        # The anchor's start network and the teacher begin as the start weights, final only now
        # (PCA head, --init); a resumed run loads both from its checkpoint.
        module.reset_frozen_copies()
    return module


def _set_retrieval_candidates(conf: dict[str, Any], dataset, module: DescriptorTrainer, out: Path,
                              resuming: bool) -> None:
    """With ``pairing.mode: retrieval``, give the dataset each image's B candidates (after the
    validation split, so held-out images are never candidates, and after the start weights)."""
    pairing = conf.get("pairing") or {"mode": "random"}
    if pairing["mode"] == "retrieval":
        if not hasattr(dataset, "set_candidates"):
            raise ValueError(f"pairing.mode retrieval needs an unordered image dataset, not a {type(dataset).__name__}")
        dataset.set_candidates(retrieval_candidates(module.model, dataset.paths, int(pairing["k"]),
                                                    tuple(conf["data"]["size"]), out, resuming=resuming))


def _write_run_files(conf: dict[str, Any], out: Path, camera: dict[str, Any] | None) -> None:
    """``config.yaml`` and (for unordered image sets) ``camera.json`` in the run folder."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.yaml", yaml.safe_dump(conf, sort_keys=False))
    if camera is not None:
        atomic_write_text(out / "camera.json", json.dumps(camera, indent=2))


def _callbacks(conf: dict[str, Any], out: Path, dataset, validation: Callback | None,
               extra_callbacks: list[Callback] | None) -> list[Callback]:
    """Validation first (when there is one), the checkpoints, the model export, the skipped-image
    count, the progress bar (when asked for), then ``extra_callbacks``."""
    t = conf["trainer"]
    callbacks: list[Callback] = [
        CheckedCheckpoint(
            dirpath=out / "checkpoints",
            filename="{step}",
            every_n_train_steps=t["checkpoint_every"],
            save_last=True,
            save_top_k=1,
        ),
        ExportModel(out, also_model=validation is None),
        CountSkippedImages(dataset),
    ]
    if validation is not None:
        callbacks.insert(0, validation)
    if t["progress_bar"]:
        callbacks.append(StepsProgressBar(refresh_rate=max(1, t["log_every"])))
    callbacks += extra_callbacks or []
    return callbacks


def _make_trainer(conf: dict[str, Any], out: Path, per_epoch: int, callbacks: list[Callback]) -> pl.Trainer:
    """The Lightning trainer: ``--steps`` sets the length, whatever the epochs (a finished run
    given more steps goes on); TensorBoard and CSV logs in the run folder."""
    t = conf["trainer"]
    max_steps = int(t["max_steps"])
    return pl.Trainer(
        default_root_dir=out,
        max_epochs=-1 if max_steps > 0 else t["epochs"],
        max_steps=max_steps,
        limit_train_batches=per_epoch,
        precision=precision_for(conf),
        accelerator=t["accelerator"],
        devices=t["devices"],
        num_nodes=t["num_nodes"],
        strategy=t["strategy"],
        # CSV: one version_N folder per start, so a resumed run never overwrites earlier logs.
        logger=[TensorBoardLogger(out, name="tb", version=""), CSVLogger(out, name="csv")],
        log_every_n_steps=t["log_every"],
        callbacks=callbacks,
        enable_progress_bar=bool(t["progress_bar"]),
        enable_model_summary=False,
        plugins=[RunFolderCheckpointIO()],
    )


def _fit(trainer: pl.Trainer, module: DescriptorTrainer, loader, ckpt_path: Path | None, start_step: int) -> None:
    """``trainer.fit`` (from ``ckpt_path`` when resuming), without the warnings that do not apply."""
    if ckpt_path is not None:
        log.info("resuming from %s (step %d)", ckpt_path, start_step)
    with warnings.catch_warnings():
        # Lightning cannot see that StepSampler picks up the epoch where the run stopped.
        warnings.filterwarnings("ignore", message=".*ended before the epoch ended.*")
        if module.frozen_copies():  # the anchor's and the teacher's copies stay in eval mode on purpose
            warnings.filterwarnings("ignore", message=".*module\\(s\\) in eval mode.*")
        trainer.fit(module, loader, ckpt_path=ckpt_path, weights_only=True)


def _finish_run(trainer: pl.Trainer, module: DescriptorTrainer, validation, out: Path) -> None:
    """After fitting: the validation summary of a 0-step run, the end checkpoint, the skipped-step
    report, the summary without validation, and ``model.safetensors`` restored if it went missing."""
    ckpt_dir = out / "checkpoints"
    if validation is not None and validation.summary is None:  # 0 steps: the start is the model
        validation.finish(trainer, module)
    # The interval checkpoints miss the final steps: save the end state too (all ranks must call).
    trainer.save_checkpoint(ckpt_dir / "last.ckpt", weights_only=False)
    if trainer.is_global_zero and not (ckpt_dir / "last.ckpt").is_file():
        raise OSError(f"could not write the training checkpoint {ckpt_dir / 'last.ckpt'}")
    report_skipped_steps(module, trainer)
    if validation is None:
        summary = unvalidated_summary(out, int(trainer.global_step))
        if trainer.is_global_zero:
            write_summary(out, summary)
        log.info(summary["sentence"])
    if trainer.is_global_zero and not (out / "model.safetensors").is_file():
        restore_missing_model(out)


def restore_missing_model(out: Path) -> Path:
    """Write ``out/model.safetensors`` again when it went missing (deleted after an earlier start
    of the run wrote it, and the resumed run found no better model to write): from the copy of the
    best step that ``validation.save_models`` kept, or from ``last.safetensors`` when the best
    step is the last. ``FileNotFoundError`` naming the file when neither holds it."""
    import shutil

    model = out / "model.safetensors"
    try:
        summary = json.loads((out / "summary.json").read_text())
        best, last = int(summary["best"]["step"]), int(summary["last"]["step"])
    except (OSError, ValueError, KeyError, TypeError):
        best, last = None, None
    sources = [out / "validation" / f"step={best}.safetensors"] if best is not None else []
    if best is not None and best == last:
        sources.append(out / "last.safetensors")
    for source in sources:
        if source.is_file():
            for suffix in (".safetensors", ".json"):
                if source.with_suffix(suffix).is_file():
                    with atomic_path(model.with_suffix(suffix)) as tmp:
                        shutil.copyfile(source.with_suffix(suffix), tmp)
            log.warning("%s was missing (removed after the run wrote it?): written again from %s", model, source)
            return model
    step = f" (step {best})" if best is not None else ""
    raise FileNotFoundError(
        f"{model} is missing (removed after the run wrote it?) and the best model{step} is stored nowhere else, so "
        f"it was not written again; the network of the last step is in {out / 'last.safetensors'}; train anew into "
        "another --out for a best model (--set validation.save_models=true keeps every scored model)")


def report_skipped_steps(module: DescriptorTrainer, trainer: pl.Trainer) -> None:
    """Say at the end how many steps did not update the network, and why."""
    for count, why in ((module.skipped_steps, "a non-finite loss"), (module.empty_steps, "no valid correspondence")):
        if count:
            total = int(trainer.global_step)  # a skipped batch still counts as a step
            log.warning("%d of %d steps were skipped (%s)", count, total, why)
