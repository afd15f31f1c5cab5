"""Reading and writing RGB-D frame folders in the 7-Scenes layout (``cyclecorr.data.rgbd``): the
index of a folder with its checks of every file (``RGBDFolder``), frame numbers, the frame writer."""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from cyclecorr.data.images import ImageReadError, load_image, read_raw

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
