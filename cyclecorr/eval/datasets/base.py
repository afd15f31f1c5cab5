"""The evaluation dataset interface: images, pairs of corresponding points, skipped items.

Every loader (COCO keypoints, homography sequences, correspondence lists, RGB-D frames) produces
the same three things:

* ``images``: ``ImageRecord`` (id, path, original size) for every usable image;
* ``pairs``: ``PairRecord`` (source id, target id, ``points_source (N, 2)``,
  ``points_target (N, 2)``), points ``(x, y)`` in pixels of the images as ``load_image`` returns
  them, ``(0, 0)`` the centre of the top-left pixel (``docs/conventions.md``);
* ``skipped``: a ``SkipLog`` of what was left out and why (missing files, malformed entries,
  keypoints outside the image, pairs without a common visible keypoint, ...).

``load_image(image_id)`` returns ``uint8 (H, W, 3)`` RGB. Loaders only check cheap things when
they are built (files exist, header sizes); a file that turns out unreadable when it is loaded is
skipped by the evaluation, which records it in the same log.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cyclecorr.data.images import ImageReadError, load_image, read_image_size

__all__ = [
    "EvalDataset", "ImageReadError", "ImageRecord", "PairRecord", "SkipLog", "image_read_errors",
    "read_image", "read_image_size",
]

logger = logging.getLogger("cyclecorr.eval")


# The image readers are ``cyclecorr.data.images``'s (one reader, one ``ImageReadError``, which is
# both a ValueError and an OSError); ``read_image`` is kept as the evaluation's name for it.
read_image = load_image


def image_read_errors() -> tuple[type[BaseException], ...]:
    """The exception types that mean "this image file is bad" (skip it, keep going)."""
    return (ImageReadError,)


@dataclass(frozen=True)
class ImageRecord:
    """One image: ``id`` (unique in the dataset), ``path`` and ``size = (H, W)`` in pixels of the
    image ``load_image`` returns (after a loader-level resize, if any). ``meta`` holds what the
    format says about the image beyond that, e.g. ``scene_id`` (COCO files of the simulator)."""

    id: str
    path: Path
    size: tuple[int, int]
    meta: dict = field(default_factory=dict, compare=False, hash=False)

    @property
    def scene(self):
        """The image's ``scene_id`` (``None`` where the dataset does not say)."""
        return self.meta.get("scene_id")


@dataclass
class PairRecord:
    """Corresponding points in two images.

    Attributes:
        source: id of the image the query points are in.
        target: id of the image they are to be found in.
        points_source: ``(N, 2)`` float ``(x, y)`` in source pixels.
        points_target: ``(N, 2)`` float ``(x, y)`` in target pixels (ground truth).
        object_id: identity of the annotated object, where the format has one.
        name: a readable label (used in messages and per-pair results).
    """

    source: str
    target: str
    points_source: np.ndarray
    points_target: np.ndarray
    object_id: str | None = None
    name: str | None = None

    def __post_init__(self) -> None:
        self.points_source = np.asarray(self.points_source, dtype=np.float64).reshape(-1, 2)
        self.points_target = np.asarray(self.points_target, dtype=np.float64).reshape(-1, 2)
        if len(self.points_source) != len(self.points_target):
            raise ValueError(
                f"pair {self.label}: {len(self.points_source)} source points but "
                f"{len(self.points_target)} target points"
            )

    @property
    def label(self) -> str:
        return self.name or f"{self.source} -> {self.target}" + (f" [{self.object_id}]" if self.object_id else "")

    def __len__(self) -> int:
        return len(self.points_source)


@dataclass
class SkipLog:
    """Items left out of an evaluation, with reasons.

    ``counts[reason]`` counts skipped things (images, pairs, annotations or keypoints, as the
    reason says); ``items`` keeps one ``{"reason", "item", "message", "count"}`` entry per
    occurrence so that a report can name each one.
    """

    counts: Counter = field(default_factory=Counter)
    items: list[dict] = field(default_factory=list)
    occurrences: Counter = field(default_factory=Counter, repr=False)  # add() calls per reason

    LOG_LIMIT = 5  # warnings logged per reason

    def add(self, reason: str, item: str, message: str = "", count: int = 1) -> None:
        """Record ``count`` skipped things of kind ``reason`` at ``item``; the first ``LOG_LIMIT``
        of each reason are logged as warnings."""
        if count <= 0:
            return
        self.counts[reason] += count
        self.items.append({"reason": reason, "item": str(item), "message": message, "count": int(count)})
        # A test set of many images can skip thousands of pairs for one reason: log a few, count all.
        self.occurrences[reason] += 1
        logged = self.occurrences[reason]
        if logged <= self.LOG_LIMIT:
            logger.warning("skipped %s (%s): %s%s", item, reason, message, f" [{count}]" if count > 1 else "")
        if logged == self.LOG_LIMIT:
            logger.warning("further skips for %r are counted, not logged (the evaluation reports the counts)", reason)

    def merge(self, other: SkipLog) -> None:
        self.counts.update(other.counts)
        self.occurrences.update(other.occurrences)
        self.items.extend(other.items)

    def __len__(self) -> int:
        return sum(self.counts.values())

    def to_dict(self) -> dict:
        return {"counts": dict(sorted(self.counts.items())), "items": list(self.items)}


class EvalDataset:
    """Base class of evaluation datasets (see the module docstring for the interface).

    Subclasses fill ``images``, ``pairs`` and ``skipped`` in ``__init__`` and may override
    ``load_image`` (e.g. to resize). ``name`` identifies the dataset in reports, ``conf`` holds
    the options it was built with.
    """

    name: str = "dataset"

    def __init__(self) -> None:
        self.images: list[ImageRecord] = []
        self.pairs: list[PairRecord] = []
        self.skipped = SkipLog()
        self.conf: dict = {}
        self._by_id: dict[str, ImageRecord] | None = None

    def image(self, image_id: str) -> ImageRecord:
        """The record of ``image_id`` (``KeyError`` naming it if unknown)."""
        if self._by_id is None or len(self._by_id) != len(self.images):
            self._by_id = {record.id: record for record in self.images}
        try:
            return self._by_id[image_id]
        except KeyError:
            raise KeyError(f"{self.name}: unknown image id {image_id!r}") from None

    def load_image(self, image_id: str) -> np.ndarray:
        """``uint8 (H, W, 3)`` RGB of ``image_id``; raises an image read error for a bad file or
        one whose size differs from the recorded ``size``."""
        record = self.image(image_id)
        image = read_image(record.path)
        if tuple(image.shape[:2]) != tuple(record.size):
            raise ImageReadError(
                record.path,
                f"image is {image.shape[1]}x{image.shape[0]} but the dataset says "
                f"{record.size[1]}x{record.size[0]} (width x height)",
            )
        return image

    def limit_pairs(self, max_pairs: int | None, seed: int = 0) -> None:
        """Keep a seeded random sample of at most ``max_pairs`` pairs (in their original order)
        and drop images no pair uses."""
        if max_pairs is None or len(self.pairs) <= max_pairs:
            return
        if max_pairs < 1:
            raise ValueError(f"max_pairs must be positive, got {max_pairs}")
        keep = np.sort(np.random.default_rng(seed).choice(len(self.pairs), size=max_pairs, replace=False))
        self.pairs = [self.pairs[i] for i in keep]
        self.drop_unused_images()

    def drop_unused_images(self) -> None:
        """Drop the images no pair uses (the others keep their order)."""
        used = {p.source for p in self.pairs} | {p.target for p in self.pairs}
        self.images = [record for record in self.images if record.id in used]

    def keep_pairs(self, predicate: Callable[[PairRecord], bool]) -> EvalDataset:
        """Keep the pairs for which ``predicate(pair)`` is true (in their order) and drop the images
        no pair uses; returns the dataset."""
        self.pairs = [pair for pair in self.pairs if predicate(pair)]
        self.drop_unused_images()
        return self

    def cross_scene(self) -> EvalDataset:
        """Keep the pairs whose two images have different scene ids (``ImageRecord.scene``): the
        object moved and the background changed between them. ``ValueError`` if an image of a pair
        has no scene id. Returns the dataset."""
        missing = sorted({i for p in self.pairs for i in (p.source, p.target) if self.image(i).scene is None})
        if missing:
            shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
            raise ValueError(f"{self.name}: {len(missing)} image(s) have no scene id ({shown}); cannot tell cross-scene pairs")
        return self.keep_pairs(lambda p: self.image(p.source).scene != self.image(p.target).scene)

    def one_direction(self) -> EvalDataset:
        """Keep one direction of each image pair: ``A -> B`` where ``A`` comes before ``B`` in
        ``images`` (not also ``B -> A``); returns the dataset."""
        order = {record.id: i for i, record in enumerate(self.images)}
        return self.keep_pairs(lambda p: order[p.source] < order[p.target])

    def why_no_pairs(self) -> str:
        """Why ``pairs`` is empty, for error messages (subclasses say more)."""
        return f"{len(self.images)} image(s); skipped: {dict(sorted(self.skipped.counts.items()))}"

    @property
    def num_points(self) -> int:
        return int(sum(len(p) for p in self.pairs))

    def summary(self) -> dict:
        """Counts for reports: images, pairs, points, skipped."""
        return {
            "name": self.name,
            "images": len(self.images),
            "pairs": len(self.pairs),
            "points": self.num_points,
            "skipped": dict(sorted(self.skipped.counts.items())),
        }

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.name!r}: {len(self.images)} images, {len(self.pairs)} pairs, "
            f"{self.num_points} points, {len(self.skipped)} skipped)"
        )
