"""Homography sequences: HPatches (``1.ppm``..``6.ppm``, ``H_1_k``) and Oxford affine
(``img1.*``..``img6.*``, ``H1tokp``) layouts.

Each sequence gives the pairs ``1 -> k`` (k = 2..6). Query points are laid in image 1 on a regular
grid (``points="grid"``, every ``grid_step`` pixels, centred) or drawn uniformly at random
(``points="random"``, ``num_points``, seeded), mapped into image k with the ground-truth
homography and kept where they land inside image k (at least ``border`` pixels from its edge).

The homography files are 3x3 text matrices mapping image-1 pixels to image-k pixels; they are
applied directly to our pixel-centre coordinates.

**Resize.** ``resize=N`` scales every image so its long side is ``N`` pixels; the homography is
adjusted as ``H' = S_k H S_1^-1`` with ``S`` the pixel-centre scaling ``x' = s (x + 0.5) - 0.5``,
and all points (and so all errors) are then in resized pixels. (The evaluation's own ``resize``
option is different: it runs the model on smaller images but reports errors in the dataset's
pixels.)
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from cyclecorr.conf import merge_conf
from cyclecorr.data.images import long_side_size, stretch_to
from cyclecorr.eval.datasets.base import (
    EvalDataset,
    ImageReadError,
    ImageRecord,
    PairRecord,
    image_read_errors,
    read_image,
    read_image_size,
)
from cyclecorr.geometry.homography import inside_image_np, scale_matrix, transform_points_np

LAYOUTS = ("hpatches", "oxford")
IMAGE_SUFFIXES = (".ppm", ".png", ".jpg", ".jpeg", ".pgm", ".bmp", ".tif", ".tiff")


def read_homography(path: Path) -> np.ndarray:
    """Read a 3x3 text matrix (whitespace separated); ``ValueError`` naming the file if malformed."""
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a 3x3 matrix of numbers ({err})") from err
    if values.size != 9 or not np.isfinite(values).all():
        raise ValueError(f"{path}: expected 9 finite numbers (3x3 homography), got {values.size}")
    matrix = values.reshape(3, 3)
    if abs(np.linalg.det(matrix)) < 1e-12:
        raise ValueError(f"{path}: singular homography")
    return matrix


def detect_layout(folder: Path) -> str | None:
    """``"hpatches"`` or ``"oxford"`` for a sequence folder, ``None`` if it is neither."""
    names = {p.name for p in folder.iterdir()} if folder.is_dir() else set()
    if any(n.startswith("H_1_") for n in names) or any(re.fullmatch(r"1\.\w+", n) for n in names):
        return "hpatches"
    if any(re.fullmatch(r"H1to\dp?", n) for n in names) or any(re.fullmatch(r"img1\.\w+", n) for n in names):
        return "oxford"
    return None


def _find_image(folder: Path, stem: str) -> Path | None:
    for suffix in IMAGE_SUFFIXES:
        for candidate in (folder / f"{stem}{suffix}", folder / f"{stem}{suffix.upper()}"):
            if candidate.is_file():
                return candidate
    return None


def _homography_path(folder: Path, layout: str, k: int) -> Path | None:
    names = [f"H_1_{k}"] if layout == "hpatches" else [f"H1to{k}p", f"H1to{k}"]
    for name in names:
        if (folder / name).is_file():
            return folder / name
    return None


class HomographySequences(EvalDataset):
    """Pairs ``1 -> k`` of one or more homography sequences.

    Args:
        root: a sequence folder, or a folder of sequence folders.
        conf: options, see ``default_conf``: ``layout`` (``"auto"``, ``"hpatches"``,
            ``"oxford"``), ``points`` (``"grid"`` or ``"random"``), ``grid_step``, ``num_points``,
            ``seed``, ``border`` (pixels kept free at image k's edge), ``resize`` (long side or
            ``None``), ``sequences`` (names to keep), ``max_pairs``.
    """

    default_conf = {
        "layout": "auto",
        "points": "grid",
        "grid_step": 32,
        "num_points": 1000,
        "seed": 0,
        "border": 0.0,
        "resize": None,
        "sequences": None,
        "max_pairs": None,
    }

    def __init__(self, root: str | Path, conf: dict | None = None, **kwargs) -> None:
        super().__init__()
        self.conf = conf = merge_conf(self.default_conf, {**(conf or {}), **kwargs})
        if conf["layout"] not in ("auto",) + LAYOUTS:
            raise ValueError(f"layout must be 'auto', 'hpatches' or 'oxford', got {conf['layout']!r}")
        if conf["points"] not in ("grid", "random"):
            raise ValueError(f"points must be 'grid' or 'random', got {conf['points']!r}")
        self.root = root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"homography sequence folder not found: {root}")
        self.name = root.name
        self._scales: dict[str, tuple[float, float]] = {}
        folders = [root] if detect_layout(root) else sorted(p for p in root.iterdir() if p.is_dir())
        if conf["sequences"] is not None:
            wanted = set(conf["sequences"].split(",") if isinstance(conf["sequences"], str) else conf["sequences"])
            folders = [f for f in folders if f.name in wanted]
        rng = np.random.default_rng(conf["seed"])
        for folder in folders:
            layout = conf["layout"] if conf["layout"] != "auto" else detect_layout(folder)
            if layout is None:
                self.skipped.add("not a homography sequence", str(folder), "no 1.ppm/H_1_k or img1/H1tokp files")
                continue
            self._add_sequence(folder, layout, rng)
        if not folders:
            raise FileNotFoundError(f"{root}: no homography sequences (HPatches or Oxford layout) found")
        self.limit_pairs(conf["max_pairs"], conf["seed"])

    def _image_record(self, folder: Path, stem: str) -> ImageRecord | None:
        path = _find_image(folder, stem)
        item = f"{folder.name}/{stem}"
        if path is None:
            self.skipped.add("missing image file", item, f"no {stem}.* image in {folder}")
            return None
        try:
            h, w = read_image_size(path)
        except image_read_errors() as err:
            self.skipped.add("unreadable image file", item, str(err))
            return None
        sx = sy = 1.0
        if self.conf["resize"]:
            new = long_side_size((h, w), self.conf["resize"])
            sx, sy = new[1] / w, new[0] / h
            h, w = new
        image_id = f"{folder.name}/{path.name}" if folder != self.root else path.name
        self._scales[image_id] = (sx, sy)
        return ImageRecord(id=image_id, path=path, size=(h, w))

    def _query_points(self, size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        h, w = size
        if self.conf["points"] == "grid":
            step = float(self.conf["grid_step"])
            if step <= 0:
                raise ValueError(f"grid_step must be positive, got {step}")
            xs = np.arange(step / 2 - 0.5, w - 0.5, step)
            ys = np.arange(step / 2 - 0.5, h - 0.5, step)
            grid = np.stack(np.meshgrid(xs, ys, indexing="xy"), -1).reshape(-1, 2)
            return grid
        n = int(self.conf["num_points"])
        return rng.uniform([-0.5, -0.5], [w - 0.5, h - 0.5], size=(n, 2))

    def _add_sequence(self, folder: Path, layout: str, rng: np.random.Generator) -> None:
        first = self._image_record(folder, "1" if layout == "hpatches" else "img1")
        if first is None:
            return
        queries = self._query_points(first.size, rng)
        s1 = scale_matrix(*self._scales[first.id], dtype=np.float64)
        added = []
        for k in range(2, 7):
            stem = str(k) if layout == "hpatches" else f"img{k}"
            if _find_image(folder, stem) is None and _homography_path(folder, layout, k) is None:
                continue  # a shorter sequence, not an error
            h_path = _homography_path(folder, layout, k)
            if h_path is None:
                self.skipped.add("missing homography", f"{folder.name}/1->{k}", f"no homography file for image {k}")
                continue
            try:
                matrix = read_homography(h_path)
            except ValueError as err:
                self.skipped.add("malformed homography", f"{folder.name}/1->{k}", str(err))
                continue
            record = self._image_record(folder, stem)
            if record is None:
                continue
            sk = scale_matrix(*self._scales[record.id], dtype=np.float64)
            matrix = sk @ matrix @ np.linalg.inv(s1)
            # camera-plane homographies: points sent to infinity or behind the camera become NaN
            projected = transform_points_np(matrix, queries, drop_negative_w=True)
            # ``border`` pixels from the outermost pixel centres, i.e. 0.5 + border from the image edge
            keep = inside_image_np(projected, record.size, margin=0.5 + float(self.conf["border"]))
            if not keep.any():
                self.skipped.add("no common visible keypoint", f"{folder.name}/1->{k}", "no query point lands in image k")
                continue
            self.images.append(record)
            self.pairs.append(
                PairRecord(
                    source=first.id,
                    target=record.id,
                    points_source=queries[keep],
                    points_target=projected[keep],
                    object_id=folder.name,
                    name=f"{folder.name} 1->{k}",
                )
            )
            added.append(k)
        if added:
            self.images.insert(len(self.images) - len(added), first)  # source before its targets
        elif not any(item["item"].startswith(f"{folder.name}/") for item in self.skipped.items):
            self.skipped.add("missing homography", folder.name, "sequence has no image k with a homography")

    def load_image(self, image_id: str) -> np.ndarray:
        record = self.image(image_id)
        image = read_image(record.path)
        if tuple(image.shape[:2]) != tuple(record.size):
            if not self.conf["resize"]:
                raise ImageReadError(record.path, f"image is {image.shape[1]}x{image.shape[0]}, header said "
                                     f"{record.size[1]}x{record.size[0]}")
            # area averaging when shrinking (no aliasing), bilinear when enlarging
            image = stretch_to(image, record.size)
        return image
