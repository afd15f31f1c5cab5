"""The hold-out split of a run's images: which are held out (by seed), ``split.json``, the labelled
images taken out of the training images, and the split of an unordered dataset (read back when
resumed)."""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cyclecorr.files import atomic_write_text

log = logging.getLogger("cyclecorr.train")


def split_holdout(count: int, fraction: float, minimum: int, seed: int) -> tuple[list[int], list[int]]:
    """Indices ``(train, held_out)`` of ``count`` images, the held-out ones chosen by ``seed``:
    ``round(fraction * count)`` of them, raised to ``minimum`` where that keeps three quarters for
    training. ``held_out`` is empty when ``fraction`` is 0 or fewer than two would be held out (a
    set of fewer than 8 images)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"validation.fraction must be in [0, 1), got {fraction}")
    n_val = max(int(round(fraction * count)), min(int(minimum), count // 4)) if fraction > 0 else 0
    if n_val < 2 or count - n_val < 2:
        return list(range(count)), []
    rng = np.random.default_rng([int(seed), 7])
    held = sorted(int(i) for i in rng.choice(count, n_val, replace=False))
    chosen = set(held)
    return [i for i in range(count) if i not in chosen], held


def write_split(path: Path, train: Sequence[str], held_out: Sequence[str], seed: int, source: str,
                annotated: Sequence[str] = ()) -> None:
    """The split as JSON (``source``, ``seed``, ``train``, ``validation`` file lists, and
    ``annotated``: the training folder's images that the labelled keypoints use, never trained on)."""
    record = {"source": source, "seed": seed, "train": [str(p) for p in train], "validation": [str(p) for p in held_out],
              "annotated": [str(p) for p in annotated]}
    atomic_write_text(path, json.dumps(record, indent=1))


def annotated_images(paths: Sequence[str | Path], labels: str | Path) -> list[int]:
    """Indices of ``paths`` (training images) that the COCO keypoints file ``labels`` labels.

    An image entry matches a training image when its ``file_name``, resolved as the COCO reader
    resolves it (relative to the file's folder, its ``images/``, ...), is the same file (resolved
    path, links followed); an entry that holds only a name (``frame-000012.png``, no folder: CVAT
    and Label Studio exports) also matches every training image of that name, wherever it lies.
    """
    from cyclecorr.eval.datasets.coco import labelled_images

    entries = labelled_images(labels)
    files = {p.resolve() for _, p in entries if p.exists()}
    names = {Path(name).name for name, _ in entries if len(Path(name).parts) == 1}
    return [i for i, p in enumerate(paths) if Path(p).name in names or Path(p).resolve() in files]


def take_out_annotated(dataset, labels: str | Path) -> list[Path]:
    """Remove the images ``labels`` labels from ``dataset`` (never trained on); their paths."""
    paths = [Path(p) for p in dataset.paths]
    taken = set(annotated_images(paths, labels))
    if not taken:
        log.info("--val-keypoints %s: none of its images is among the training images", labels)
        return []
    if len(paths) - len(taken) < 2:
        raise ValueError(f"--val-keypoints {labels}: labels {len(taken)} of the {len(paths)} training images; "
                         "they are never trained on, and fewer than 2 would be left: add images to the training data")
    dataset.keep_images([i for i in range(len(paths)) if i not in taken])
    log.info("took the %d labelled images of %s out of the training images (never trained on; named in split.json)",
             len(taken), labels)
    return [paths[i] for i in sorted(taken)]


def split_dataset(dataset, conf: dict[str, Any], out: Path,
                  annotated: Sequence[Path] = ()) -> tuple[list[Path], list[Path] | None]:
    """Hold the validation images out of an unordered ``dataset`` (its ``keep_images``): those
    ``out/split.json`` names when it exists (a resumed run), else :func:`split_holdout`'s choice,
    then written there. Returns the held-out paths and their masks (``[], None``: too few images)."""
    v = conf["validation"]
    paths = [Path(p) for p in dataset.paths]
    split_file = out / "split.json"
    if split_file.is_file():
        try:
            held = {str(p) for p in json.loads(split_file.read_text())["validation"]}
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{split_file}: cannot read the run's validation split ({err!r:.100}); delete it to "
                             "split anew") from None
        known = ({str(p) for p in paths} | {str(p) for p in getattr(dataset, "skipped", ())}
                 | {str(p) for p in annotated})
        absent = sorted(held - known)
        if absent:
            raise ValueError(
                f"{split_file}: {len(absent)} of {len(held)} held-out images it names are not in the training data "
                f"{conf['data']['root']} (e.g. {absent[0]}): the split belongs to other data; delete the file to "
                "split anew, or give another --out for a new run")
        held_idx = [i for i, p in enumerate(paths) if str(p) in held]
        train_idx = [i for i, p in enumerate(paths) if str(p) not in held]
    else:
        train_idx, held_idx = split_holdout(len(paths), float(v["fraction"]), int(v["min_images"]),
                                            int(conf["trainer"]["seed"]))
    if not held_idx:
        log.warning("validation off: %d images are too few to hold out %d (validation.min_images) and train "
                    "on the rest", len(paths), int(v["min_images"]))
        return [], None
    masks = getattr(dataset, "mask_paths", None)
    held_paths = [paths[i] for i in held_idx]
    held_masks = [masks[i] for i in held_idx] if masks is not None else None
    dataset.keep_images(train_idx)
    out.mkdir(parents=True, exist_ok=True)
    if not split_file.is_file():
        write_split(split_file, [paths[i] for i in train_idx], held_paths, int(conf["trainer"]["seed"]),
                    str(conf["data"]["root"]), annotated)
    log.info("held out %d of %d images for validation (never trained on; %s)", len(held_paths), len(paths), split_file)
    return held_paths, held_masks
