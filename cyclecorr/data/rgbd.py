"""RGB-D frame folders (7-Scenes layout) and ground-truth correspondences by depth reprojection.

One folder holds consecutive frames of one camera::

    camera-intrinsics.txt        3 x 3 K (fx, 0, cx / 0, fy, cy / 0, 0, 1), whitespace separated
    frame-000000.color.jpg       colour image (.jpg or .png)
    frame-000000.depth.png       16-bit depth, millimetres by default (0 and 65535: no measurement)
    frame-000000.pose.txt        4 x 4 camera-to-world pose, metres
    ...

``RGBDFolder`` indexes and reads such a folder (checking every file), ``pair_correspondences``
turns one frame pair into point correspondences with ``cyclecorr.geometry.reproject`` (occlusion
test against the target depth, optional photometric test) and ``RGBDCorrespondenceDataset`` serves
random frame pairs at a training size for supervised training. The evaluation loader
``cyclecorr.eval.datasets.rgbd.RGBDPairs`` uses the same code. See ``docs/rgbd.md``.

The depth map is assumed to be registered to the colour image (same pixel grid), as the usual
7-Scenes tools do; on 7-Scenes it is not exactly, which costs a few pixels (``docs/rgbd.md``).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from cyclecorr.cache import LRUCache
from cyclecorr.conf import merge_conf
from cyclecorr.data.images import ImageReadError, load_image, read_raw
from cyclecorr.geometry.reproject import reproject_points

__all__ = [
    "RGBDFrameError",
    "RGBDFrame",
    "RGBDFolder",
    "parse_frames",
    "write_rgbd_frame",
    "pair_correspondences",
    "photometric_error",
    "scale_points",
    "RGBDCorrespondenceDataset",
]

_FRAME_RE = re.compile(r"^frame-(\d+)\.(color\.(?:jpg|jpeg|png)|depth\.png|pose\.txt)$", re.IGNORECASE)


class RGBDFrameError(ValueError):
    """A frame of an RGB-D folder cannot be used; the message names the file and the problem.

    ``frame`` is the frame number when the problem belongs to one frame.
    """

    def __init__(self, message: str, frame: int | None = None) -> None:
        super().__init__(message)
        self.frame = frame


@dataclass(frozen=True)
class RGBDFrame:
    """Files of one frame; ``index`` is the frame number ``NNNNNN`` of ``frame-NNNNNN.*``."""

    index: int
    name: str
    color: Path
    depth: Path
    pose: Path


def read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """Read a whitespace-separated matrix of the given shape; ``RGBDFrameError`` when malformed."""
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (OSError, UnicodeDecodeError) as err:
        raise RGBDFrameError(f"{path}: cannot read ({err})") from err
    except ValueError as err:
        raise RGBDFrameError(f"{path}: not a matrix of numbers ({err})") from err
    if values.size != shape[0] * shape[1]:
        count = shape[0] * shape[1]
        raise RGBDFrameError(f"{path}: expected {shape[0]}x{shape[1]} = {count} numbers, got {values.size}")
    matrix = values.reshape(shape)
    if not np.isfinite(matrix).all():
        raise RGBDFrameError(f"{path}: contains non-finite values")
    return matrix


def _load_rgb(path: Path) -> np.ndarray:
    """Colour image as ``(H, W, 3)`` float32 RGB in ``[0, 1]`` (``load_image``: EXIF, grey, alpha)."""
    return np.asarray(load_image(path), dtype=np.float32) / 255.0


def parse_frames(frames: Iterable[int] | str) -> list[int]:
    """Frame numbers from an iterable of ints or a ``"START:STOP[:STEP]"`` string (stop exclusive,
    like ``range``; handy on the command line)."""
    if isinstance(frames, str):
        parts = frames.split(":")
        try:
            if len(parts) not in (2, 3):
                raise ValueError
            return list(range(*(int(p) for p in parts)))
        except ValueError:
            raise ValueError(f"frames: expected 'START:STOP' or 'START:STOP:STEP', got {frames!r}") from None
    try:
        return [int(i) for i in frames]
    except (TypeError, ValueError) as err:
        raise ValueError(f"frames: expected frame numbers or 'START:STOP', got {frames!r} ({err})") from None


def _check_pose(pose: np.ndarray, path: Path) -> None:
    """A camera-to-world pose must be ``[[R, t], [0, 0, 0, 1]]`` with an invertible ``R``."""
    if not np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6):
        raise RGBDFrameError(f"{path}: last row is {pose[3].tolist()}, expected [0, 0, 0, 1]")
    if abs(np.linalg.det(pose[:3, :3])) < 1e-6:
        raise RGBDFrameError(f"{path}: rotation part is singular (determinant {np.linalg.det(pose[:3, :3]):.3g})")


def _header_size(path: Path) -> tuple[int, int]:
    """``(H, W)`` of an image file from its header (no decode); ``RGBDFrameError`` if unreadable."""
    try:
        with Image.open(path) as pil:
            return pil.height, pil.width
    except (OSError, ValueError, Image.DecompressionBombError) as err:
        raise RGBDFrameError(f"{path}: cannot read image header ({err})") from err


class RGBDFolder:
    """Index of an RGB-D frame folder in the 7-Scenes layout (module docstring).

    Args:
        root: the folder.
        frames: optional subset of frame numbers (e.g. ``range(0, 400)`` or ``"0:400"`` for a
            training split; see ``parse_frames``).
        depth_scale: depth-file units per metre (1000: millimetres).
        invalid_depth: raw depth values meaning "no measurement".
        intrinsics: file name of the ``3 x 3`` intrinsics inside ``root``.

    Attributes:
        K: ``(3, 3)`` float64 intrinsics.
        frames: ``{index: RGBDFrame}`` of the frames whose three files exist, whose pose is a
            finite 4 x 4 rigid-motion matrix (last row 0 0 0 1, invertible rotation) and whose
            colour and depth headers give the same size, in frame order (files are decoded only
            later, when used).
        skipped: messages ``"frame-NNNNNN: problem"`` for frames left out (missing files,
            malformed or non-finite pose, unreadable header, depth and colour sizes differ).
    """

    def __init__(
        self,
        root: str | Path,
        frames: Iterable[int] | None = None,
        depth_scale: float = 1000.0,
        invalid_depth: Sequence[int] = (0, 65535),
        intrinsics: str = "camera-intrinsics.txt",
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"RGB-D folder not found: {self.root}")
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be positive, got {depth_scale}")
        self.depth_scale = float(depth_scale)
        self.invalid_depth = tuple(int(v) for v in invalid_depth)
        k_path = self.root / intrinsics
        if not k_path.is_file():
            raise FileNotFoundError(f"{k_path}: intrinsics file not found (expected a 3x3 matrix)")
        self.K = read_matrix(k_path, (3, 3))
        if not (self.K[0, 0] > 0 and self.K[1, 1] > 0):
            raise RGBDFrameError(f"{k_path}: focal lengths must be positive, got fx={self.K[0, 0]}, fy={self.K[1, 1]}")
        self.skipped: list[str] = []
        self._sizes: dict[int, tuple[int, int]] = {}

        found: dict[int, dict[str, Path]] = {}
        for path in self.root.iterdir():
            match = _FRAME_RE.match(path.name)
            if match:
                kind = match.group(2).split(".")[0].lower()
                found.setdefault(int(match.group(1)), {})[kind] = path
        wanted = sorted(found) if frames is None else sorted(set(parse_frames(frames)))
        self.frames: dict[int, RGBDFrame] = {}
        self._poses: dict[int, np.ndarray] = {}
        for index in wanted:
            name = f"frame-{index:06d}"
            files = found.get(index, {})
            missing = [kind for kind in ("color", "depth", "pose") if kind not in files]
            if missing:
                self.skipped.append(f"{name}: missing {', '.join(missing)} file(s) in {self.root}")
                continue
            try:
                pose = read_matrix(files["pose"], (4, 4))
                _check_pose(pose, files["pose"])
            except RGBDFrameError as err:
                self.skipped.append(f"{name}: {err}")
                continue
            try:
                size = _header_size(files["color"])
                depth_size = _header_size(files["depth"])
            except RGBDFrameError as err:
                self.skipped.append(f"{name}: {err}")
                continue
            if depth_size != size:
                self.skipped.append(
                    f"{name}: {files['depth']}: depth size {depth_size[1]}x{depth_size[0]} differs from the colour "
                    f"image's {size[1]}x{size[0]}"
                )
                continue
            self.frames[index] = RGBDFrame(index, name, files["color"], files["depth"], files["pose"])
            self._poses[index] = pose
            self._sizes[index] = size

    def __len__(self) -> int:
        return len(self.frames)

    def pose(self, index: int) -> np.ndarray:
        """``(4, 4)`` float64 camera-to-world pose (metres)."""
        return self._poses[index]

    def image_size(self, index: int) -> tuple[int, int]:
        """``(H, W)`` of the colour image (from its header, read when the folder was indexed)."""
        return self._sizes[index]

    def depth(self, index: int) -> np.ndarray:
        """``(H, W)`` float32 depth in metres, 0 where there is no measurement.

        Raises ``RGBDFrameError`` when the file cannot be read, is not a single-channel 16-bit (or
        8-bit) image, or its size differs from the colour image's.
        """
        frame = self.frames[index]
        try:
            raw = read_raw(frame.depth)
        except ImageReadError as err:
            raise RGBDFrameError(f"{frame.depth}: cannot read depth image ({err.reason})", index) from err
        size = self.image_size(index)
        if raw.shape != size:
            raise RGBDFrameError(
                f"{frame.depth}: depth size {raw.shape[1]}x{raw.shape[0]} differs from the colour image's "
                f"{size[1]}x{size[0]}",
                index,
            )
        depth = raw.astype(np.float32) / self.depth_scale
        depth[np.isin(raw, self.invalid_depth)] = 0.0
        return depth

    def color(self, index: int) -> np.ndarray:
        """``(H, W, 3)`` float32 RGB in ``[0, 1]``; ``RGBDFrameError`` when unreadable or not of
        the size the file header announced."""
        path = self.frames[index].color
        try:
            color = _load_rgb(path)
        except RGBDFrameError as err:
            raise RGBDFrameError(str(err), index) from err
        except Exception as err:  # the shared loader's own error types: report them with the frame
            raise RGBDFrameError(f"{path}: cannot read image ({err})", index) from err
        if color.ndim != 3 or color.shape[2] != 3 or color.shape[:2] != self.image_size(index):
            expected = (*self.image_size(index), 3)
            raise RGBDFrameError(f"{path}: decoded image has shape {color.shape}, expected {expected}", index)
        return color


def write_rgbd_frame(
    root: str | Path,
    index: int,
    color: np.ndarray,
    depth: np.ndarray,
    pose: np.ndarray,
    depth_scale: float = 1000.0,
    K: np.ndarray | None = None,
) -> None:
    """Write one frame in the layout ``RGBDFolder`` reads (e.g. rendered frames, converted data).

    Args:
        root: folder (created if needed).
        index: frame number (``frame-NNNNNN``).
        color: ``(H, W, 3)`` RGB, uint8 or float in ``[0, 1]``; written as PNG (lossless).
        depth: ``(H, W)`` metres, 0 / non-finite where unknown; written as 16-bit PNG of
            ``round(depth * depth_scale)`` (values beyond 65534 units are marked invalid).
        pose: ``(4, 4)`` camera-to-world.
        K: ``(3, 3)`` intrinsics; when given, ``camera-intrinsics.txt`` is (re)written.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    name = f"frame-{int(index):06d}"
    color = np.asarray(color)
    if color.dtype != np.uint8:
        color = np.clip(np.round(color * 255.0), 0, 255).astype(np.uint8)
    Image.fromarray(color[..., :3]).save(root / f"{name}.color.png")
    raw = np.nan_to_num(np.asarray(depth, np.float64) * depth_scale, nan=0.0, posinf=0.0, neginf=0.0)
    raw = np.where((raw > 0) & (raw < 65534.5), np.round(raw), 0).astype(np.uint16)
    if not cv2.imwrite(str(root / f"{name}.depth.png"), raw):
        raise OSError(f"{root / f'{name}.depth.png'}: cannot write depth image")
    np.savetxt(root / f"{name}.pose.txt", np.asarray(pose, np.float64).reshape(4, 4))
    if K is not None:
        np.savetxt(root / "camera-intrinsics.txt", np.asarray(K, np.float64).reshape(3, 3))


def photometric_error(
    color_a: np.ndarray, color_b: np.ndarray, points_a: np.ndarray, points_b: np.ndarray, blur_sigma: float = 1.0
) -> np.ndarray:
    """Colour disagreement of correspondences: mean absolute RGB difference in ``[0, 1]``.

    Both images are smoothed with a Gaussian of ``blur_sigma`` pixels first so a one-pixel
    misalignment on texture does not count as a mismatch, then sampled bilinearly.

    Args:
        color_a, color_b: ``(H, W, 3)`` float32 images in ``[0, 1]``.
        points_a, points_b: ``(N, 2)`` pixel coordinates.

    Returns:
        ``(N,)`` float32 errors.
    """
    if len(points_a) == 0:
        return np.zeros(0, np.float32)

    def sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
        if blur_sigma > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_sigma)
        map_x = points[:, 0].astype(np.float32)[None]
        map_y = points[:, 1].astype(np.float32)[None]
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]

    return np.abs(sample(color_a, points_a) - sample(color_b, points_b)).mean(-1)


def pair_correspondences(
    folder: RGBDFolder,
    source: int,
    target: int,
    num_points: int,
    rng: np.random.Generator,
    depth_source: np.ndarray | None = None,
    depth_target: np.ndarray | None = None,
    occlusion_tolerance: float = 0.02,
    occlusion_relative: float = 0.02,
    photometric_threshold: float | None = None,
    colors: tuple[np.ndarray, np.ndarray] | None = None,
    oversample: int = 4,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Ground-truth correspondences from frame ``source`` to frame ``target``.

    Query points are pixel centres drawn at random (``rng``) among the source pixels with a valid
    depth; ``oversample * num_points`` candidates are reprojected and the first ``num_points``
    that pass every test are kept (fewer when not enough pass).

    Args:
        folder: the frame folder.
        source, target: frame numbers.
        num_points: wanted number of correspondences.
        rng: random generator for the query points.
        depth_source, depth_target: depth maps when the caller has them already (else read).
        occlusion_tolerance, occlusion_relative: see ``reproject_points``.
        photometric_threshold: drop correspondences whose ``photometric_error`` is above this
            (``None``: no photometric test).
        colors: ``(color_source, color_target)`` when the caller has them (else read when needed).
        oversample: candidates per wanted point.

    Returns:
        ``points_source (n, 2)``, ``points_target (n, 2)`` float64 (``n <= num_points``) and counts
        ``{"candidates", "geometric", "photometric"}``: candidates drawn, those passing the
        geometric tests, those passing the photometric test as well.

    Raises:
        RGBDFrameError: a depth or colour file of the pair is unusable.
    """
    depth_a = folder.depth(source) if depth_source is None else depth_source
    depth_b = folder.depth(target) if depth_target is None else depth_target
    valid_pixels = np.flatnonzero(depth_a > 0)
    count = min(len(valid_pixels), max(1, oversample) * num_points)
    picked = rng.choice(valid_pixels, size=count, replace=False) if count else valid_pixels[:0]
    H, W = depth_a.shape
    points_a = np.stack([picked % W, picked // W], -1).astype(np.float64)

    def batch(array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float64))[None]

    points_b, valid = reproject_points(
        batch(points_a),
        batch(depth_a),
        batch(folder.K),
        batch(folder.pose(source)),
        batch(folder.K),
        batch(folder.pose(target)),
        depth_b=batch(depth_b),
        occlusion_tolerance=occlusion_tolerance,
        occlusion_relative=occlusion_relative,
    )
    keep = valid[0].numpy()
    points_a, points_b = points_a[keep], points_b[0].numpy()[keep]
    stats = {"candidates": int(count), "geometric": int(keep.sum())}
    if photometric_threshold is not None and len(points_a):
        color_a, color_b = colors if colors is not None else (folder.color(source), folder.color(target))
        ok = photometric_error(color_a, color_b, points_a, points_b) <= photometric_threshold
        points_a, points_b = points_a[ok], points_b[ok]
    stats["photometric"] = len(points_a)
    return points_a[:num_points], points_b[:num_points], stats


def scale_points(points: torch.Tensor | np.ndarray, size_from: tuple[int, int], size_to: tuple[int, int]):
    """Map ``(x, y)`` pixels of an ``(H, W)`` image to a resized ``(H', W')`` one.

    Pixel centres sit at integer coordinates, so the image spans ``[-0.5, W - 0.5]`` and the map is
    ``x' = (x + 0.5) * W' / W - 0.5`` (same for ``y``), not ``x * W' / W``.
    """
    (h0, w0), (h1, w1) = size_from, size_to
    scale = points.new_tensor([w1 / w0, h1 / h0]) if isinstance(points, torch.Tensor) else np.array([w1 / w0, h1 / h0])
    return (points + 0.5) * scale - 0.5


class RGBDCorrespondenceDataset(torch.utils.data.Dataset):
    """Random frame pairs of an RGB-D folder with ground-truth correspondences, for supervised training.

    Each item is a pair ``(a, b)`` with ``b = a +- gap``, ``gap`` drawn uniformly in
    ``conf["gap_range"]`` (both directions), and ``conf["num_points"]`` correspondences found by
    depth reprojection with the occlusion test (``pair_correspondences``). Images are resized to
    ``conf["size"]`` and the points scaled with ``scale_points``. A fixed number of points, padded
    with zeros and flagged by ``valid``, lets the default collate stack items.

    Options are ``default_conf`` keys, given as a dict ``conf`` and/or as keyword arguments.

    Item: ``{"image_a": (3, H, W) float [0, 1], "image_b": (3, H, W), "points_a": (N, 2),
    "points_b": (N, 2), "valid": (N,) bool, "frames": (2,) int64}`` with points in pixels of the
    resized images.

    Randomness: with ``conf["deterministic"]`` False (training) pairs and points come from torch's
    random state, which the DataLoader seeds differently per worker and epoch; with True item ``i``
    is always the same (seeded by ``(conf["seed"], i)``), for validation and tests.

    Frames that fail to load are skipped: the item falls back to another random pair (at most
    ``conf["max_retries"]`` times) and the problem is recorded in ``self.skipped`` and warned about
    once per frame.
    """

    default_conf: dict[str, Any] = {
        "size": (240, 320),  # (H, W) training size
        "num_points": 256,
        "gap_range": (1, 10),  # frame gaps, inclusive; keep small on 7-Scenes (docs/rgbd.md)
        "frames": None,  # subset of frame numbers, e.g. range(0, 400)
        "length": None,  # items per epoch; default: number of usable frames
        "depth_scale": 1000.0,
        "invalid_depth": (0, 65535),
        "occlusion_tolerance": 0.02,
        "occlusion_relative": 0.02,
        "photometric_threshold": None,  # e.g. 0.15 to also drop colour mismatches
        "min_points": 1,  # pairs with fewer correspondences are redrawn
        "deterministic": False,
        "seed": 0,
        "max_retries": 10,
        "cache_frames": 8,
    }

    def __init__(self, root: str | Path, conf: dict[str, Any] | None = None, **kwargs: Any) -> None:
        self.conf = conf = merge_conf(self.default_conf, {**(conf or {}), **kwargs})
        self.folder = RGBDFolder(root, conf["frames"], conf["depth_scale"], conf["invalid_depth"])
        self.indices = list(self.folder.frames)
        g0, g1 = (int(g) for g in conf["gap_range"])
        if not 1 <= g0 <= g1:
            raise ValueError(f"gap_range must satisfy 1 <= min <= max, got {conf['gap_range']}")
        # Every frame that has at least one partner within the gap range can start an item.
        present = set(self.indices)
        self.partners = {
            i: [i + s * g for g in range(g0, g1 + 1) for s in (1, -1) if i + s * g in present] for i in self.indices
        }
        self.starts = [i for i in self.indices if self.partners[i]]
        if not self.starts:
            raise ValueError(
                f"{root}: no frame pair with a gap in {conf['gap_range']} among {len(self.indices)} usable frames"
            )
        self.skipped = list(self.folder.skipped)
        self._bad: set[int] = set()
        self._cache = LRUCache(max_items=int(conf["cache_frames"]))

    def __len__(self) -> int:
        return int(self.conf["length"] or len(self.starts))

    def _random(self, index: int, attempt: int):
        if self.conf["deterministic"]:
            return np.random.default_rng([int(self.conf["seed"]), index, attempt])
        return np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))

    def _frame(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        return self._cache.get_or_load(index, lambda: (self.folder.color(index), self.folder.depth(index)))

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        for attempt in range(int(self.conf["max_retries"]) + 1):
            rng = self._random(index, attempt)
            a = self.starts[index % len(self.starts)] if attempt == 0 else self.starts[rng.integers(len(self.starts))]
            partners = [p for p in self.partners[a] if p not in self._bad]
            if a in self._bad or not partners:
                continue
            b = partners[rng.integers(len(partners))]
            try:
                color_a, depth_a = self._frame(a)
                color_b, depth_b = self._frame(b)
                pa, pb, _ = pair_correspondences(
                    self.folder, a, b, int(self.conf["num_points"]), rng, depth_a, depth_b,
                    self.conf["occlusion_tolerance"], self.conf["occlusion_relative"],
                    self.conf["photometric_threshold"], (color_a, color_b),
                )
            except RGBDFrameError as err:
                self._mark_bad(err)
                continue
            if len(pa) < int(self.conf["min_points"]):
                continue
            return self._item(a, b, color_a, color_b, pa, pb)
        raise RuntimeError(
            f"{self.folder.root}: no usable frame pair found for item {index} after "
            f"{int(self.conf['max_retries']) + 1} tries; skipped so far: {self.skipped[-5:]}"
        )

    def _mark_bad(self, err: RGBDFrameError) -> None:
        if err.frame is None:  # not tied to one frame: nothing to exclude, the retry redraws
            return
        self._bad.add(err.frame)
        message = f"{self.folder.frames[err.frame].name}: {err}"
        self.skipped.append(message)
        warnings.warn(f"skipping RGB-D frame {message}", stacklevel=3)

    def _item(self, a, b, color_a, color_b, pa, pb) -> dict[str, torch.Tensor]:
        size = tuple(int(s) for s in self.conf["size"])
        n = int(self.conf["num_points"])

        def image(color: np.ndarray) -> torch.Tensor:
            tensor = torch.from_numpy(color).permute(2, 0, 1)[None]
            if tuple(tensor.shape[-2:]) != size:
                tensor = F.interpolate(tensor, size=size, mode="bilinear", align_corners=False, antialias=True)
            return tensor[0].clamp(0, 1).contiguous()

        def padded(points: np.ndarray, size_from: tuple[int, int]) -> torch.Tensor:
            out = torch.zeros(n, 2, dtype=torch.float32)
            out[: len(points)] = scale_points(torch.from_numpy(points), size_from, size).float()
            return out

        valid = torch.zeros(n, dtype=torch.bool)
        valid[: len(pa)] = True
        return {
            "image_a": image(color_a),
            "image_b": image(color_b),
            "points_a": padded(pa, color_a.shape[:2]),
            "points_b": padded(pb, color_b.shape[:2]),
            "valid": valid,
            "frames": torch.tensor([a, b], dtype=torch.int64),
        }
