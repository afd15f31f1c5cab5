"""``cyclecorr train``: the arguments, the early checks (output folder, start model, run folder),
the one scan of the images and the recipe choice, then cyclecorr.train.run.train."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

HELP = "train a descriptor network (cycle, identical, cycle+identical or distributional loss)"


def loss_names() -> list[str]:
    """The registered losses (``cyclecorr.losses.LOSSES``)."""
    from cyclecorr.losses import list_losses

    return list_losses()


def kind_names() -> list[str]:
    """The registered data kinds (``cyclecorr.train.datasets.DATA_KINDS``)."""
    from cyclecorr.train.datasets import data_kind_names

    return data_kind_names()


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cyclecorr.commands import registered

    p.add_argument("--data", help="folder of images (recursive), an image list file, or an RGB-D / pairs folder")
    p.add_argument(
        "--loss", type=registered(loss_names, "loss"), metavar="LOSS",
        # the names are not read here: the loss registry imports torch, which would slow every --help
        help="a registered loss, e.g. cycle (default), identical, cycle+identical, distributional (--list names them all)",
    )
    p.add_argument("--config", action="append", default=None,
                   help="preset (paper, cpu, fixed-camera) or a YAML file; repeat to layer them (later wins), "
                        "e.g. --config cpu --config fixed-camera; default: built-in paper defaults")
    p.add_argument("--out", help="output folder (checkpoints, logs, model.safetensors)")
    p.add_argument("--kind", type=registered(kind_names, "data kind"), metavar="KIND",
                   help=f"data kind: {', '.join(kind_names())} (default unordered; --list describes them)")
    p.add_argument("--backbone", help="backbone name (see cyclecorr.models.list_backbones())")
    p.add_argument("--init", help="start from this model (weights only): .safetensors or training .ckpt")
    p.add_argument("--size", type=int, nargs=2, metavar=("H", "W"), help="training resolution")
    p.add_argument("--steps", type=int, help="stop after this many optimizer steps")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batches-per-epoch", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--devices", help="number of devices, or auto")
    p.add_argument("--num-nodes", type=int)
    p.add_argument("--strategy", help="auto, ddp, ... (Lightning strategies; ddp for multi-GPU/multi-node)")
    p.add_argument("--accelerator", help="auto, cpu, gpu")
    p.add_argument("--masks", help="folder of foreground masks: at the image's relative path or by stem, any image suffix (docs/data.md)")
    p.add_argument("--pattern", metavar="GLOB",
                   help="only image files whose name matches this shell pattern, e.g. '*.color.jpg' in an RGB-D folder")
    p.add_argument("--foreground-fraction", type=float, help="fraction of points drawn on the foreground")
    p.add_argument("--val", metavar="DIR", help="validate on the images of this folder instead of holding out a share")
    p.add_argument("--val-fraction", type=float, metavar="F",
                   help="share of the images held out for validation (default 0.1; 0: no validation)")
    p.add_argument("--val-keypoints", metavar="COCO_JSON",
                   help="validate with PCK@10 on these labelled keypoints (COCO, as cyclecorr evaluate reads them)")
    p.add_argument("--recipe", choices=["auto", "none"], default="auto",
                   help="auto (default): a fixed-camera recording trains with its foreground masks and the "
                        "fixed-camera preset (docs/validation.md); none: exactly the given settings")
    p.add_argument("--resume", default="auto",
                   help="auto (default: continue from the newest valid checkpoint in OUT/checkpoints), a .ckpt path, or none")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override any config value, e.g. loss.quantile=0.5")
    p.add_argument("--print-config", action="store_true", help="print the resolved configuration and exit")
    p.add_argument("--list", action="store_true",
                   help="list the backbones, presets (--config), losses and data kinds and exit")


# config key -> the option that sets it, so a bad value names what the user typed
FLAGS = {
    "data.root": "--data", "loss.name": "--loss", "out": "--out", "data.kind": "--kind",
    "model.backbone": "--backbone", "init": "--init", "data.size": "--size", "trainer.max_steps": "--steps",
    "trainer.epochs": "--epochs", "trainer.batches_per_epoch": "--batches-per-epoch",
    "trainer.batch_size": "--batch-size", "optim.lr": "--lr", "trainer.devices": "--devices",
    "trainer.num_nodes": "--num-nodes", "trainer.strategy": "--strategy", "trainer.accelerator": "--accelerator",
    "data.masks": "--masks", "data.pattern": "--pattern", "sampling.foreground_fraction": "--foreground-fraction",
    "validation.root": "--val", "validation.fraction": "--val-fraction", "validation.keypoints": "--val-keypoints",
}


def scan_training_images(conf: dict):
    """The one scan of ``data.root`` (``cyclecorr.data.folder.scan_images``)."""
    from cyclecorr.data.folder import scan_images

    return scan_images(conf["data"]["root"], pattern=conf["data"]["pattern"])


def run(args: argparse.Namespace) -> int:
    if args.list:
        from cyclecorr.registry import format_listing

        print(format_listing(["backbones", "presets", "losses", "kinds"]))
        return 0
    import yaml

    from cyclecorr.checks import check_output_dir
    from cyclecorr.conf import ConfigValueError
    from cyclecorr.train.config import build_config, nested, parse_override

    shortcuts = {
        "data.root": args.data,
        "loss.name": args.loss,
        "out": args.out,
        "data.kind": args.kind,
        "model.backbone": args.backbone,
        "init": args.init,
        "data.size": list(args.size) if args.size else None,
        "trainer.max_steps": args.steps,
        "trainer.epochs": args.epochs,
        "trainer.batches_per_epoch": args.batches_per_epoch,
        "trainer.batch_size": args.batch_size,
        "optim.lr": args.lr,
        "trainer.devices": int(args.devices) if args.devices and args.devices.isdigit() else args.devices,
        "trainer.num_nodes": args.num_nodes,
        "trainer.strategy": args.strategy,
        "trainer.accelerator": args.accelerator,
        "data.masks": args.masks,
        "sampling.foreground_fraction": args.foreground_fraction,
        "data.pattern": args.pattern,
        "validation.root": args.val,
        "validation.fraction": args.val_fraction,
        "validation.keypoints": args.val_keypoints,
    }
    given = {key for key, value in shortcuts.items() if value is not None}
    overrides = [nested(key, value) for key, value in shortcuts.items() if value is not None]
    overrides += [parse_override(item) for item in args.set]
    presets = list(args.config or [])

    def named(err: ConfigValueError) -> ConfigValueError:
        """``err`` naming the option that set its key, when an option did."""
        return ConfigValueError(f"{FLAGS[err.key]}: {err}", err.key) if err.key in given else err

    def build() -> dict:
        try:
            return build_config(presets, overrides)
        except ConfigValueError as err:
            raise named(err) from None

    conf = build()
    if args.print_config:
        print(yaml.safe_dump(conf, sort_keys=False))
        return 0
    # fail on a bad output folder or start model now, not after the data scan or the first epoch
    check_output_dir(conf["out"], "output folder (--out)")
    if conf["init"]:
        from cyclecorr.models.checkpoint import check_weights_file

        check_weights_file(conf["init"])
    if conf["model"].get("weights"):  # the backbone's own weights file: read now, named when broken
        from cyclecorr.models.weights import read_weights_file

        read_weights_file(conf["model"]["weights"])
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from cyclecorr.train.callbacks import quiet_lightning

    quiet_lightning()
    from cyclecorr.train.datasets import is_image_folder
    from cyclecorr.train.run import check_run_start, resolve_resume

    resume = None if args.resume in ("none", "no", "") else args.resume
    try:  # the hardware settings, the run folder and the checkpoint to resume: before the data scan
        check_run_start(conf, resolve_resume(Path(conf["out"]), resume)[0], fresh=resume is None)
    except ConfigValueError as err:
        raise named(err) from None
    data = conf["data"]
    scan = None
    # one scan of the image folder: the camera test, the masks and the dataset use its readable images
    plain = is_image_folder(data["kind"]) and data["root"] and data["verify"] and not data["pairs"]
    if plain and Path(data["root"]).exists():
        from cyclecorr.train.recipe import is_prepared

        if not (args.recipe == "auto" and is_prepared(data["root"])):  # a prepare output: after the recipe
            scan = scan_training_images(conf)
    if args.recipe == "auto" and is_image_folder(data["kind"]) and data["root"]:
        from cyclecorr.train.recipe import detect_recipe

        recipe = detect_recipe(data["root"], conf["out"], data["masks"], long_side=max(data["size"]),
                               paths=scan.paths if scan is not None else None)
        if recipe is not None:
            # the data's preset goes under the user's own settings: flags and --set still win
            presets += [p for p in recipe.presets if p not in presets]
            overrides.append({"data": {"root": recipe.root, "masks": recipe.masks}})
            conf = build()
            if recipe.message:
                logging.getLogger("cyclecorr.train").info(recipe.message)
    if plain and scan is None:
        scan = scan_training_images(conf)
    from cyclecorr.train.run import train

    path = train(conf, resume=resume, images=scan)
    summary = json.loads((path.parent / "summary.json").read_text())
    print(f"{summary['sentence']}\nmodel written to {path}")
    return 0
