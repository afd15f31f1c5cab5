"""The validation of a run from its training config (``build_validation``): the held-out images, the
labelled keypoints, the score."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from cyclecorr.train.config import check_value
from cyclecorr.train.datasets import is_image_folder
from cyclecorr.train.selection import LABELLED_SCORES
from cyclecorr.train.validation.callback import Validation
from cyclecorr.train.validation.label_free import build_triplets
from cyclecorr.train.validation.split import split_dataset, take_out_annotated, write_split

log = logging.getLogger("cyclecorr.train")


def load_held_out(paths: Sequence[Path], masks: Sequence[Path] | None, size: tuple[int, int]):
    """Held-out images ``(V, 3, H, W)`` at the training size ``(H, W)`` (centre crop) and their masks
    ``(V, 1, H, W)`` (None without), as validation scores them."""
    from cyclecorr.data.images import apply_resize, load_image, load_mask, plan_resize, to_tensor

    images, mask_tensors = [], []
    for k, path in enumerate(paths):
        image = load_image(path)
        plan = plan_resize(image.shape[:2], size, "crop")  # the centre crop: the same every time
        images.append(to_tensor(apply_resize(image, plan)))
        if masks is not None:
            mask = apply_resize(load_mask(masks[k]), plan, interpolation="nearest")
            mask_tensors.append((to_tensor(mask) > 0.5).float())
    return torch.stack(images), (torch.stack(mask_tensors) if masks is not None else None)


def choose_score(conf: dict[str, Any], has_masks: bool, labelled: bool) -> str:
    """``validation.score``; ``auto``: AUC with keypoints (over PCK@1..50: with a few labelled frames
    PCK@10 alone is too coarse to see a gain through its interval), else the measured label-free
    default."""
    name = conf["validation"]["score"]
    check_value("validation.score", name)  # the configuration's own check (a dict not built by build_config)
    if name == "auto":
        return "auc" if labelled else "cycle_fg" if has_masks else "start"
    if name in LABELLED_SCORES and not labelled:
        raise ValueError(f"validation.score {name!r} needs labelled keypoints (validation.keypoints, --val-keypoints)")
    if (name.endswith("_fg") or name == "fg_to_fg") and not has_masks:
        raise ValueError(f"validation.score {name!r} needs foreground masks (data.masks, --masks)")
    return name


def build_validation(conf: dict[str, Any], dataset, out: Path) -> Validation | None:
    """The validation of a run, or None when it has none. Holds the images out of ``dataset``
    (an ``UnorderedImageDataset``: its ``keep_images``) and writes ``out/split.json``; a resumed
    run reads the split back from that file, so it holds out the same images."""
    v = conf["validation"]
    every = int(v["every"]) or int(conf["trainer"]["checkpoint_every"])
    size = tuple(conf["data"]["size"])
    keypoints = None
    if v["keypoints"]:
        from cyclecorr.eval.datasets import load_dataset

        keypoints = load_dataset("coco", v["keypoints"])
        if not keypoints.pairs:
            raise ValueError(f"{v['keypoints']}: no keypoint pairs to validate with")
        keypoints.limit_pairs(v["max_pairs"], seed=0)
    held_paths: list[Path] = []
    held_masks: list[Path] | None = None
    annotated: list[Path] = []
    if keypoints is not None and hasattr(dataset, "keep_images"):  # image folders and collage crop sources
        annotated = take_out_annotated(dataset, v["keypoints"])
    if v["root"]:
        from cyclecorr.data.images import find_images

        held_paths = find_images(v["root"])
        if len(held_paths) < 2:
            raise ValueError(f"validation folder {v['root']}: needs at least 2 images, found {len(held_paths)}")
    elif is_image_folder(conf["data"]["kind"]) and hasattr(dataset, "keep_images") and v["fraction"] > 0:
        held_paths, held_masks = split_dataset(dataset, conf, out, annotated)
    if annotated and not (out / "split.json").is_file():  # no held-out split: still name them
        out.mkdir(parents=True, exist_ok=True)
        write_split(out / "split.json", [str(p) for p in dataset.paths], [], int(conf["trainer"]["seed"]),
                    str(conf["data"]["root"]), annotated)
    if not held_paths and keypoints is None:
        return None
    triplets = None
    if held_paths:
        use = slice(0, int(v["max_images"]))
        images, masks = load_held_out(held_paths[use], held_masks[use] if held_masks else None, size)
        triplets = build_triplets(images, masks, conf["augment"], int(v["points"]), int(conf["trainer"]["seed"]))
    score = choose_score(conf, triplets is not None and triplets.masks is not None, keypoints is not None)
    if triplets is None and score not in LABELLED_SCORES:
        raise ValueError(f"validation.score {score!r} needs held-out images")
    resize = v["resize"] if v["resize"] else max(size)
    log.info("validation every %d steps on %s; selecting by %s", every,
             ", ".join(filter(None, [f"{len(held_paths)} held-out images" if held_paths else "",
                                     f"{len(keypoints.pairs)} labelled pairs" if keypoints else ""])), score)
    return Validation(out, score, every, triplets, float(v["radius"]), keypoints, resize, int(v["patience"]),
                      bool(v["save_models"]), held_out=len(held_paths), confidence=float(v["confidence"]))
