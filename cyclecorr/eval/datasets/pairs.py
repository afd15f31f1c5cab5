"""Explicit correspondence lists: an index file of ``image1 image2 correspondences.txt`` lines.

Each correspondence file holds ``x1 y1 x2 y2`` lines in pixels of the original images (pixel-centre
convention); both formats are parsed by ``cyclecorr.data.pairs`` (``read_pair_index``,
``read_correspondences``). An image used by several pairs is one image of the dataset (its
descriptors are computed once). Correspondences outside either image are dropped and counted;
pairs with missing or unreadable files, malformed correspondence files or no correspondence left
are skipped and counted.
"""

from __future__ import annotations

from pathlib import Path

from cyclecorr.conf import merge_conf
from cyclecorr.data.pairs import CorrespondenceFormatError, read_correspondences, read_pair_index
from cyclecorr.eval.datasets.base import (
    EvalDataset,
    ImageRecord,
    PairRecord,
    image_read_errors,
    read_image_size,
)
from cyclecorr.geometry.homography import inside_image_np

INDEX_NAMES = ("pairs.txt", "index.txt")


class CorrespondencePairs(EvalDataset):
    """Pairs listed in an index file.

    Args:
        path: the index file, or a folder holding ``pairs.txt`` (or ``index.txt``).
        conf: ``max_pairs`` / ``seed`` (seeded random sample of the pairs).
    """

    default_conf = {"max_pairs": None, "seed": 0}

    def __init__(self, path: str | Path, conf: dict | None = None, **kwargs) -> None:
        super().__init__()
        self.conf = conf = merge_conf(self.default_conf, {**(conf or {}), **kwargs})
        path = Path(path)
        if path.is_dir():
            found = [path / n for n in INDEX_NAMES if (path / n).is_file()]
            if not found:
                raise FileNotFoundError(f"{path}: no pair index file ({' or '.join(INDEX_NAMES)}) in this folder")
            path = found[0]
        self.path = path
        self.name = path.parent.name if path.name in INDEX_NAMES else path.stem
        records: dict[Path, ImageRecord | None] = {}
        for line, (image1, image2, corr) in enumerate(read_pair_index(path), start=1):
            item = f"{path.name} pair {line} ({image1.name} {image2.name})"
            ends = []
            for image in (image1, image2):
                key = image.resolve()
                if key not in records:
                    records[key] = self._record(image, item)
                ends.append(records[key])
            if None in ends:
                self.skipped.add("pair with a bad image", item, "see the image entry above")
                continue
            try:
                corr_array = read_correspondences(corr)
            except FileNotFoundError as err:
                self.skipped.add("missing correspondence file", item, str(err))
                continue
            except CorrespondenceFormatError as err:
                self.skipped.add("malformed correspondence file", item, str(err))
                continue
            src, tgt = corr_array[:, :2], corr_array[:, 2:]
            keep = inside_image_np(src, ends[0].size) & inside_image_np(tgt, ends[1].size)
            if (~keep).any():
                self.skipped.add(
                    "keypoint outside the image", item, f"{int((~keep).sum())} correspondence(s) outside an image",
                    count=int((~keep).sum()),
                )
            if not keep.any():
                self.skipped.add("no common visible keypoint", item, f"no usable correspondence in {corr}")
                continue
            self.pairs.append(
                PairRecord(ends[0].id, ends[1].id, src[keep], tgt[keep], name=f"{line}: {ends[0].id} -> {ends[1].id}")
            )
        used = {p.source for p in self.pairs} | {p.target for p in self.pairs}
        self.images = [r for r in records.values() if r is not None and r.id in used]
        self.limit_pairs(conf["max_pairs"], conf["seed"])

    def _record(self, image: Path, item: str) -> ImageRecord | None:
        try:
            size = read_image_size(image)
        except image_read_errors() as err:
            reason = "missing image file" if not image.is_file() else "unreadable image file"
            self.skipped.add(reason, item, str(err))
            return None
        try:
            image_id = str(image.resolve().relative_to(self.path.parent.resolve()))
        except ValueError:
            image_id = str(image.resolve())
        return ImageRecord(id=image_id, path=image, size=size)
