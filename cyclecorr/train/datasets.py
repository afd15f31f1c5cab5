"""The training data kinds (``data.kind``, ``cyclecorr train --kind``) and the datasets they build.

``DATA_KINDS`` maps each name to a :class:`DataKind`: a builder ``(conf, size, length) -> Dataset``
whether its items carry given correspondences (``points_a``, ``points_b``, ``valid``: the
supervised losses need them, the others need unordered images), and whether it draws its pairs
from the images of ``data.root`` (``image_folder``: the training scans them once, tests them for a
fixed camera, holds some out for validation and can pair them by retrieval). ``register_data_kind``
adds one.
This module imports no dataset code until a builder runs, so the configuration checks and
``cyclecorr train --help`` can read the names cheaply.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from cyclecorr.names import Registry


class DataKind(NamedTuple):
    """``build(conf, size, length)``: the dataset of a full training config at ``size = (H, W)``
    with ``length`` items per epoch; ``correspondences``: its items carry given correspondences;
    ``description``: one line for ``cyclecorr list kinds``; ``image_folder``: it draws its pairs
    from the images of ``data.root`` (see the module docstring)."""

    build: Callable[[dict[str, Any], tuple[int, int], int], Any]
    correspondences: bool
    description: str
    image_folder: bool = False


DATA_KINDS = Registry("data kind")


def register_data_kind(name: str, build: Callable[[dict[str, Any], tuple[int, int], int], Any],
                       correspondences: bool, description: str = "", image_folder: bool = False) -> None:
    """Add a data kind; a name that is already registered is a ``ValueError``."""
    DATA_KINDS.register(name, DataKind(build, bool(correspondences), description, bool(image_folder)))


def is_image_folder(name: str) -> bool:
    """Whether the data kind ``name`` draws its pairs from the images of ``data.root`` (False for a
    name not registered)."""
    return name in DATA_KINDS and DATA_KINDS.get(name).image_folder


def data_kind_names() -> list[str]:
    """The registered data kinds, sorted."""
    return DATA_KINDS.list()


def _unordered(conf: dict[str, Any], size: tuple[int, int], length: int, scanned=None):
    from cyclecorr.data.folder import UnorderedImageDataset

    data = conf["data"]
    return UnorderedImageDataset(
        data["root"], size=size, pairs=data["pairs"], length=length, seed=conf["trainer"]["seed"], masks=data["masks"],
        verify=data["verify"], pattern=data["pattern"], scanned=scanned,
    )


def _correspondences(conf: dict[str, Any], size: tuple[int, int], length: int):
    from cyclecorr.data.pairs import CorrespondenceDataset

    return CorrespondenceDataset(conf["data"]["root"], size=size, num_points=conf["sampling"]["num_points"],
                                 length=length)


def _rgbd(conf: dict[str, Any], size: tuple[int, int], length: int):
    from cyclecorr.data.rgbd import RGBDCorrespondenceDataset

    data, rgbd = conf["data"], conf["data"]["rgbd"]
    return RGBDCorrespondenceDataset(
        data["root"], size=size, gap_range=tuple(rgbd["gap_range"]), num_points=rgbd["num_points"], length=length,
        seed=conf["trainer"]["seed"],
    )


def _collage(conf: dict[str, Any], size: tuple[int, int], length: int):
    from cyclecorr.data.collage import CollageDataset

    collage = conf["data"]["collage"]
    return CollageDataset(
        conf["data"]["root"], size=size, num_points=collage["num_points"], length=length, seed=conf["trainer"]["seed"],
        backgrounds=collage["backgrounds"], conf=collage["conf"],
    )


register_data_kind("unordered", _unordered, False,
                   "a folder or list file of images, pairs drawn at random (cycle and identical-view losses)",
                   image_folder=True)
register_data_kind("correspondences", _correspondences, True,
                   "an index of image pairs with x1 y1 x2 y2 correspondence files")
register_data_kind("rgbd", _rgbd, True,
                   "7-Scenes style RGB-D frames, correspondences by depth reprojection")
register_data_kind("collage", _collage, True,
                   "object crops with masks pasted into pairs of synthetic scenes (docs/collage.md)")


def build_dataset(conf: dict[str, Any], images=None):
    """The training dataset ``conf["data"]`` describes (``data.kind`` from ``DATA_KINDS``).

    ``images``: the :func:`cyclecorr.data.folder.scan_images` of ``data.root`` already made
    (``cyclecorr train`` scans once, before the fixed-camera test): the unordered dataset takes
    its readable images instead of scanning again."""
    data, trainer = conf["data"], conf["trainer"]
    if data["root"] is None:
        raise ValueError("no training data: set data.root (cyclecorr train --data DIR)")
    kind = DATA_KINDS.get(data["kind"])  # an unknown name lists the registered ones
    size, length = tuple(data["size"]), trainer["batches_per_epoch"] * trainer["batch_size"]
    if images is not None and kind.image_folder and kind.build is _unordered:
        return _unordered(conf, size, length, scanned=images)
    return kind.build(conf, size, length)


class JointCollages:
    """The items of an unordered image dataset, each with item ``i`` of a :class:`CollageDataset`
    under ``"collage"`` (``joint_collage.weight``); the length and the order are the frames'. A
    map-style dataset (a plain class: this module stays free of torch until a builder runs)."""

    def __init__(self, frames, collages) -> None:
        self.frames, self.collages = frames, collages

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return {**self.frames[index], "collage": self.collages[index % len(self.collages)]}


def with_joint_collages(conf: dict[str, Any], dataset):
    """``dataset`` itself, or with ``joint_collage.weight`` > 0 a :class:`JointCollages` of it and
    the collages of its images' objects: crops cut out of ``data.root``'s frames by ``data.masks``,
    only from the images ``dataset`` trains on (after the validation split: held-out and labelled
    frames are never pasted), drawn with ``data.collage``'s settings."""
    if not (conf.get("joint_collage") or {}).get("weight", 0.0):
        return dataset
    from cyclecorr.data.collage import CollageDataset

    data, collage = conf["data"], conf["data"]["collage"]
    if not data["masks"]:
        raise ValueError("joint_collage.weight: the collages' objects are cut out of the training frames by their "
                         "masks: set data.masks (cyclecorr train --masks; cyclecorr prepare writes them)")
    root = Path(data["root"])
    if not root.is_dir():
        raise ValueError(f"joint_collage.weight: data.root {root} is not a folder; the collages' objects are cut "
                         "out of a folder of frames by data.masks")
    collages = CollageDataset(root, size=tuple(data["size"]), num_points=collage["num_points"], length=len(dataset),
                              seed=conf["trainer"]["seed"], backgrounds=collage["backgrounds"],
                              conf={**(collage["conf"] or {}), "mask_dir": data["masks"]})
    training = {Path(p).resolve() for p in dataset.paths}
    keep = [i for i, p in enumerate(collages.paths) if Path(p).resolve() in training]
    if not keep:
        raise ValueError(f"joint_collage.weight: none of the {len(collages.paths)} images with object crops in "
                         f"{root} (masks {data['masks']}) is a training image")
    collages.keep_images(keep)
    return JointCollages(dataset, collages)
