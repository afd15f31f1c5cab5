"""Robust image loading, image lists and aspect-preserving resizing.

Training, evaluation, ``prepare``, the collage sources and the foreground tools decode image and
mask files through this module (elsewhere only file headers are read: ``data/folder.py``'s
16-bit and size checks, ``data/rgbd/``; the simulator loads its own texture files with PIL), and
arrays become image values here by one rule (:func:`image_to_float`):

* :func:`load_image` reads any common file (grayscale, palette, RGBA, 16-bit, CMYK, EXIF-rotated)
  into ``uint8 (H, W, 3)`` RGB, or raises :class:`ImageReadError` naming the file.
* :func:`read_image_size` reads ``(H, W)`` from the header (EXIF rotation applied).
* :func:`read_mask` / :func:`load_mask` read a mask file by the one mask rule (see
  :func:`read_mask` and ``docs/data.md``).
* :func:`read_raw` reads the stored 8- or 16-bit values of a label or depth image unchanged.
* :func:`resize_long_side` scales an image so its long side has a given length.
* :func:`find_images` lists the images of a folder (recursively) or of a list file.
* :func:`match_masks` finds the mask file of each image in a mask folder (the one matching rule).
* :func:`image_to_float` / :func:`image_to_uint8` / :func:`to_tensor` turn arrays into image
  values by the one value rule (``cyclecorr.api`` and the foreground tools use it too).
* :func:`resize_and_crop` scales an image to cover ``(H, W)`` and crops it, and can return the
  ``3 x 3`` map from original to output pixels so points and masks follow the same geometry;
  :func:`stretch_to` resizes to ``(H, W)`` ignoring the aspect ratio.
"""

from __future__ import annotations

import fnmatch
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch
from PIL import Image, ImageOps, UnidentifiedImageError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
RESIZE_MODES = ("crop", "random_crop", "stretch")


class ImageReadError(ValueError, OSError):
    """An image file that cannot be read (missing, not an image, corrupt or truncated).

    The only such class in cyclecorr; it is both a ``ValueError`` and an ``OSError`` so that
    callers catching either keep working.
    """

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot read image {self.path}: {reason}")

    def __reduce__(self):  # picklable across DataLoader worker processes
        return (type(self), (self.path, self.reason))


def _open(path: Path) -> Image.Image:
    """Open and fully decode ``path`` with PIL (decoding is what detects truncation)."""
    if not path.is_file():
        raise ImageReadError(path, "no such file")
    try:
        with warnings.catch_warnings():
            # PIL warns (DecompressionBombWarning) or reports EXIF problems as warnings; errors stay errors.
            warnings.simplefilter("ignore")
            img = Image.open(path)
            img.load()
            return ImageOps.exif_transpose(img)
    except UnidentifiedImageError:
        raise ImageReadError(path, "not a recognised image format (corrupt or not an image)") from None
    except Image.DecompressionBombError as err:
        raise ImageReadError(path, f"too large to decode safely ({err})".split(", could be")[0] + ")") from err
    except (OSError, SyntaxError, ValueError) as err:
        raise ImageReadError(path, f"corrupt or truncated file ({err})") from err


# -- arrays -> image values: the one rule -----------------------------------------------------
# float images may overshoot [0, 1] a little after resampling; within this they are clamped
FLOAT_TOLERANCE = 0.01


def check_unit_range(low: float, high: float, nonfinite: int, size: int, name: str = "image") -> None:
    """``ValueError`` naming ``name`` unless a float image (its minimum ``low``, maximum ``high``,
    ``nonfinite`` NaN / infinite values of ``size``) lies in [0, 1] within :data:`FLOAT_TOLERANCE`."""
    if size == 0:
        raise ValueError(f"{name}: the image is empty")
    if nonfinite:
        what = "only NaN or infinite values" if nonfinite == size else f"{nonfinite} NaN or infinite value(s)"
        raise ValueError(f"{name}: the image holds {what}")
    if low < -FLOAT_TOLERANCE or high > 1 + FLOAT_TOLERANCE:
        hint = "; values up to 255: pass uint8, or divide by 255" if high > 1.5 else ""
        raise ValueError(f"{name}: float image values must lie in [0, 1], got [{low:g}, {high:g}]{hint}")


def image_to_float(image: np.ndarray, name: str = "image") -> np.ndarray:
    """An image array as ``float32`` in [0, 1], same shape: **the** value rule of cyclecorr.

    ``uint8`` is divided by 255, ``uint16`` by 65535, ``bool`` is 0 / 1; float arrays (float16,
    float32, float64) must be finite and lie in [0, 1] (an overshoot up to :data:`FLOAT_TOLERANCE`
    is clamped away; a float image with values up to 255 is refused, not guessed). Other dtypes are
    refused. Every entry point that turns arrays into images goes through it (``to_tensor``,
    ``image_to_uint8``, ``cyclecorr.api.as_image_tensor``, ``cyclecorr.foreground.io.to_uint8_rgb``).

    Raises:
        ValueError: naming ``name``: a float image outside [0, 1], non-finite values, an
            unsupported dtype.
    """
    array = np.asarray(image)
    if array.dtype == np.uint8:
        return array.astype(np.float32) / np.float32(255.0)
    if array.dtype == np.uint16:
        return array.astype(np.float32) / np.float32(65535.0)
    if array.dtype == np.bool_:
        return array.astype(np.float32)
    if np.issubdtype(array.dtype, np.floating):
        finite = np.isfinite(array)
        nonfinite = int(array.size - np.count_nonzero(finite))
        low = float(array.min()) if array.size and not nonfinite else 0.0
        high = float(array.max()) if array.size and not nonfinite else 0.0
        check_unit_range(low, high, nonfinite, int(array.size), name)
        return np.clip(array.astype(np.float32), 0.0, 1.0)
    raise ValueError(f"{name}: unsupported dtype {array.dtype} (use uint8 0-255, uint16 0-65535, bool, "
                     "or float in [0, 1])")


def image_to_uint8(image: np.ndarray, name: str = "image") -> np.ndarray:
    """An image array as ``uint8``, same shape, by the rule of :func:`image_to_float` (so ``uint16``
    becomes ``round(v / 257)`` and floats ``round(v * 255)``)."""
    array = np.asarray(image)
    if array.dtype == np.uint8:
        return array
    return np.round(image_to_float(array, name) * np.float32(255.0)).astype(np.uint8)


def to_rgb_channels(image: np.ndarray, name: str = "image") -> np.ndarray:
    """``(H, W)``, ``(H, W, 1)``, ``(H, W, 3)`` or ``(H, W, 4)`` -> ``(H, W, 3)``: grey is repeated,
    an alpha channel dropped (arrays; files with alpha are composited on black by :func:`load_image`)."""
    array = np.asarray(image)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[2] not in (1, 3, 4):
        raise ValueError(f"{name}: expected an (H, W), (H, W, 3) or (H, W, 4) image, got shape {array.shape}")
    if array.shape[2] == 1:
        return np.repeat(array, 3, axis=2)
    return array[..., :3]


def _decoded_to_uint8(array: np.ndarray) -> np.ndarray:
    """Decoded grey file data (PIL ``1``, ``L``, ``I;16``, ``I``, ``F``) -> ``uint8``: integers as
    16-bit values (clipped to 0..65535), float files by their range ([0, 1] when they fit there,
    else [0, 255], NaN as 0, clipped), then by :func:`image_to_uint8`."""
    if array.dtype in (np.uint8, np.bool_):
        return image_to_uint8(array)
    if np.issubdtype(array.dtype, np.integer):
        return image_to_uint8(np.clip(array, 0, 65535).astype(np.uint16))
    array = np.nan_to_num(array.astype(np.float64))
    if array.max(initial=0.0) > 1.0:
        array = array / 255.0
    return image_to_uint8(np.clip(array, 0.0, 1.0))


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as RGB.

    Conversions: grayscale (``1``, ``L``, 16-bit ``I;16``/``I``, float ``F``) is repeated to three
    channels; 16-bit values are scaled by 1/257 to 8 bit; palette images are expanded through
    their palette; images with alpha (``RGBA``, ``LA``, palette transparency) are composited on
    **black** (colour times alpha), matching the black fill of the augmentation; ``CMYK`` and
    other colour spaces are converted by PIL; EXIF orientation is applied.

    Args:
        path: the image file.

    Returns:
        ``uint8`` array ``(H, W, 3)``, RGB, C-contiguous.

    Raises:
        ImageReadError: missing, unreadable, corrupt or truncated file (the message names it).
    """
    path = Path(path)
    img = _open(path)
    try:
        mode = img.mode
        if mode == "P" or mode == "PA":
            img = img.convert("RGBA" if ("transparency" in img.info or mode == "PA") else "RGB")
            mode = img.mode
        if mode in ("RGBA", "LA", "RGBa", "La"):
            rgba = np.asarray(img.convert("RGBA"), dtype=np.float32)
            rgb = rgba[..., :3] * (rgba[..., 3:] / 255.0)
            out = np.round(rgb).astype(np.uint8)
        elif mode == "RGB":
            out = np.asarray(img)
        elif mode in ("1", "L") or mode.startswith("I") or mode == "F":
            gray = _decoded_to_uint8(np.asarray(img))
            out = np.repeat(gray[..., None], 3, axis=-1)
        else:  # CMYK, YCbCr, LAB, HSV, ...
            out = np.asarray(img.convert("RGB"))
    except (OSError, ValueError) as err:
        raise ImageReadError(path, f"cannot convert mode {img.mode!r} to RGB ({err})") from err
    if out.ndim != 3 or out.shape[2] != 3 or out.size == 0:
        raise ImageReadError(path, f"unexpected decoded shape {out.shape} (mode {img.mode!r})")
    return np.ascontiguousarray(out, dtype=np.uint8)


def _mask_values(array: np.ndarray) -> np.ndarray:
    """One channel of a mask -> bool: 0/1 data (maximum <= 1) is foreground where non-zero;
    otherwise values are brought to 8 bit and foreground is > 127. 16-bit data whose maximum is
    at most 255 holds 8-bit values; above, it is scaled by 1/257 (``_decoded_to_uint8``)."""
    if array.dtype == np.bool_:
        return array.copy()
    if np.issubdtype(array.dtype, np.integer):
        if array.max(initial=0) <= 1:
            return array > 0
        if array.max() <= 255:
            return array > 127
    return _decoded_to_uint8(array) > 127


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a mask file as ``bool (H, W)`` (True = foreground): **the** mask rule of cyclecorr.

    In this order:

    1. An image with a non-trivial alpha channel (``RGBA``, ``LA``, ``PA``, a palette with a
       transparent entry, whose alpha is not the same everywhere): the alpha channel is the mask.
    2. A palette (index) image: any non-zero index is foreground.
    3. Otherwise the grey value: grey images as stored, colour images by luminance (PIL's ``L``,
       ``0.299 R + 0.587 G + 0.114 B``); a constant alpha channel is ignored.

    The channel chosen is then read by one threshold: 0/1-valued masks are foreground where
    non-zero; otherwise foreground is > 127 in 8 bit (16-bit masks: values as 8 bit when their
    maximum is at most 255, else scaled by 1/257, i.e. > 32767).

    Raises:
        ImageReadError: missing, unreadable, corrupt or truncated file (the message names it).
    """
    path = Path(path)
    img = _open(path)
    try:
        if img.mode == "P" and "transparency" in img.info or img.mode == "PA":
            alpha = np.asarray(img.convert("RGBA"))[..., 3]
            if alpha.min() != alpha.max():
                return _mask_values(alpha)
        if img.mode == "P":
            return np.asarray(img) > 0
        if img.mode in ("RGBA", "LA", "RGBa", "La"):
            alpha = np.asarray(img.getchannel("A"))
            if alpha.min() != alpha.max():
                return _mask_values(alpha)
            img = img.convert("RGB" if img.mode.startswith("RGB") else "L")
        if img.mode in ("1", "L") or img.mode.startswith("I") or img.mode == "F":
            return _mask_values(np.asarray(img))
        rgb = np.asarray(img.convert("RGB"))
        if rgb.max(initial=0) <= 1:  # a 0/1 colour mask: any non-zero channel
            return rgb.max(axis=-1) > 0
        return np.asarray(Image.fromarray(rgb).convert("L")) > 127
    except (OSError, ValueError) as err:
        raise ImageReadError(path, f"cannot read mode {img.mode!r} as a mask ({err})") from err


def load_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a mask file as ``float32 (H, W)`` in ``{0, 1}`` by the rule of :func:`read_mask`."""
    return read_mask(path).astype(np.float32)


def read_raw(path: str | os.PathLike, channels: int | None = 1) -> np.ndarray:
    """Read the stored integer values of a label or depth image (16-bit depth, instance ids, masks).

    Nothing is converted: 8-bit files give ``uint8``, 16-bit files ``uint16``, values as stored,
    no EXIF rotation. Files with several channels come in file order (RGB, RGBA); palette images
    come as their colours and grey + alpha as RGBA (the decoder's expansion).

    Args:
        path: the image file.
        channels: the channel count the file must have; 1 (default) gives ``(H, W)``, and
            ``None`` takes what is stored: ``(H, W)`` for one channel, else ``(H, W, C)``.

    Raises:
        ImageReadError: missing, empty, undecodable (corrupt, truncated, not an image) file, a
            channel count other than ``channels``, or values that are not 8- or 16-bit unsigned
            integers; the message names the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(path, "no such file")
    # np.fromfile + imdecode instead of cv2.imread: imread cannot open non-ASCII paths on Windows
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise ImageReadError(path, "empty file")
    raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ImageReadError(path, "corrupt, truncated or not an image (the decoder failed)")
    if raw.dtype not in (np.uint8, np.uint16):
        raise ImageReadError(path, f"expected 8- or 16-bit unsigned integer values, found {raw.dtype}")
    found = 1 if raw.ndim == 2 else raw.shape[2]
    if channels is not None and found != channels:
        raise ImageReadError(path, f"expected {channels} channel{'s' if channels != 1 else ''}, found {found} (shape {raw.shape})")
    if raw.ndim == 3 and found in (3, 4):
        raw = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB if found == 3 else cv2.COLOR_BGRA2RGBA)
    return raw


def read_image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(H, W)`` of an image from its header (no full decode), EXIF rotation applied as
    :func:`load_image` applies it.

    Raises:
        ImageReadError: missing or unreadable file, naming it.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(path, "no such file")
    try:
        with Image.open(path) as pil:
            width, height = pil.size
            if pil.getexif().get(0x0112) in (5, 6, 7, 8):  # EXIF rotation by 90 degrees: loading transposes
                width, height = height, width
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as err:
        raise ImageReadError(path, f"not a readable image ({err})") from err
    return int(height), int(width)


def text_lines(path: Path, what: str = "text file", error: type[Exception] = ValueError):
    """Yield ``(line_number, line)`` of the non-empty lines of a text file, ``#`` comments and
    surrounding blanks removed (1-based numbers); a binary file raises ``error`` naming it."""
    try:
        text = path.read_text()
    except UnicodeDecodeError as err:
        raise error(f"{path}: not a {what} ({err})") from err
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if line:
            yield number, line


def _read_list_file(path: Path) -> list[Path]:
    base = path.parent
    out, missing = [], []
    for number, line in text_lines(path, "text list of image paths"):
        item = Path(line)
        item = item if item.is_absolute() else base / item
        (out if item.is_file() else missing).append(item if item.is_file() else f"{path}:{number}: {item}")
    if missing:
        shown = "\n  ".join(map(str, missing[:10])) + ("\n  ..." if len(missing) > 10 else "")
        raise FileNotFoundError(f"{len(missing)} listed image(s) not found:\n  {shown}")
    if not out:
        raise ValueError(f"found 0 images in list file {path} (no non-comment lines)")
    return out


def find_images(source: str | os.PathLike, pattern: str | None = None) -> list[Path]:
    """The images of a folder (recursive) or of a list file.

    Args:
        source: a folder: every file ending in one of ``IMAGE_EXTENSIONS`` (case-insensitive)
            below it, skipping hidden files and folders (names starting with ``.``), sorted by path
            (deterministic). Or a text file listing one image path per line, relative to the list
            file's folder (absolute paths allowed); blank lines and ``#`` comments are skipped; order
            kept.
        pattern: for folders only, a shell pattern the file *name* must match as well, e.g.
            ``"*.color.jpg"`` to skip the depth maps of an RGB-D folder (``fnmatch``, case-sensitive).

    Raises:
        FileNotFoundError: ``source`` (or a listed file) does not exist.
        ValueError: no images found.
    """
    source = Path(source)
    if not source.exists():
        raise FileNotFoundError(f"image source not found: {source}")
    if source.is_file():
        if source.suffix.lower() in IMAGE_EXTENSIONS:
            raise ValueError(f"{source} is an image, not a folder or a list file of image paths")
        return _read_list_file(source)
    found = []
    for dirpath, dirnames, filenames in os.walk(source, followlinks=True):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        found += [
            Path(dirpath) / f
            for f in filenames
            if not f.startswith(".")
            and f.lower().endswith(IMAGE_EXTENSIONS)
            and (pattern is None or fnmatch.fnmatchcase(f, pattern))
        ]
    if not found:
        matching = f" matching {pattern!r}" if pattern is not None else ""
        raise ValueError(
            f"found 0 images in {source} (looked for {', '.join(IMAGE_EXTENSIONS)}{matching}, recursively)"
        )
    return sorted(found, key=lambda p: p.relative_to(source).as_posix())


# Mask files may be stored in any image format :func:`read_mask` reads (PNG is what cyclecorr writes).
MASK_SUFFIXES = IMAGE_EXTENSIONS


def _mask_files(folder: Path) -> dict[str, list[Path]]:
    """The mask files directly in ``folder`` by file stem (hidden files and other suffixes left out)."""
    by_stem: dict[str, list[Path]] = {}
    if folder.is_dir():
        for p in sorted(folder.iterdir()):
            if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in MASK_SUFFIXES:
                by_stem.setdefault(p.stem, []).append(p)
    return by_stem


def match_masks(
    mask_dir: str | os.PathLike,
    image_paths: Sequence[str | os.PathLike],
    root: str | os.PathLike | None = None,
) -> list[Path]:
    """The mask file of each of ``image_paths`` in ``mask_dir``, by the one mask rule.

    Used by ``train --masks`` (:class:`~cyclecorr.data.folder.UnorderedImageDataset`), the user
    mask folders of :mod:`cyclecorr.foreground` and the collage crop sources. With ``rel`` the
    image's path relative to ``root`` (its file name when ``root`` is None or the image is not
    below it), the mask of an image is

    1. ``mask_dir / rel`` with a mask suffix (``MASK_SUFFIXES``, e.g. ``.png``) in place of the
       image's: a mask folder laid out like the image folder; else
    2. ``mask_dir / <stem><mask suffix>``: a flat mask folder (what ``compute_masks`` writes).

    Hidden files (names starting with ``.``) are not masks; nothing deeper is searched.

    Raises:
        FileNotFoundError: ``mask_dir`` is not a folder, or images have no mask (names them).
        ValueError: one place holds several masks (``a.bmp`` and ``a.png``: names both), or two
            images would share one mask (same stem, flat mask folder: names both images).
    """
    mask_dir = Path(mask_dir)
    if not mask_dir.is_dir():
        raise FileNotFoundError(f"{mask_dir}: mask folder not found")
    root_path = Path(root) if root is not None else None
    listings: dict[Path, dict[str, list[Path]]] = {}

    def listing(folder: Path) -> dict[str, list[Path]]:
        if folder not in listings:
            listings[folder] = _mask_files(folder)
        return listings[folder]

    out: list[Path] = []
    missing: list[str] = []
    owner: dict[Path, tuple[Path, Path]] = {}  # mask -> (image, its rel) that took it
    image_paths = [Path(p) for p in image_paths]
    for image in image_paths:
        rel = Path(image.name)
        if root_path is not None:
            try:
                rel = image.relative_to(root_path)
            except ValueError:
                pass
        found = listing(mask_dir / rel.parent).get(rel.stem, [])
        if not found and rel.parent != Path("."):
            found = listing(mask_dir).get(rel.stem, [])
        if not found:
            missing.append(rel.as_posix())
            continue
        if len(found) > 1:
            names = ", ".join(p.relative_to(mask_dir).as_posix() for p in found)
            raise ValueError(f"{mask_dir}: several masks for {rel.as_posix()}: {names}")
        mask = found[0]
        other = owner.setdefault(mask, (image, rel))
        if other[0] != image:
            raise ValueError(
                f"{mask_dir}: two images share the stem {rel.stem!r} ({other[0]}, {image}) and so the mask "
                f"{mask.relative_to(mask_dir).as_posix()}; give each its mask at its relative path "
                f"({other[1].with_suffix('.png').as_posix()}, {rel.with_suffix('.png').as_posix()}) or rename one"
            )
        out.append(mask)
    if missing:
        shown = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
        raise FileNotFoundError(
            f"{mask_dir}: no mask for {len(missing)} of {len(image_paths)} images: {shown} (a mask is "
            f"<relative path or stem> + one of {', '.join(MASK_SUFFIXES)} in the mask folder)"
        )
    return out


class ResizePlan(NamedTuple):
    """How an image of ``in_size`` becomes ``out_size``: resize to ``scaled_size``, then crop.

    All sizes are ``(H, W)``; ``offset = (top, left)`` of the crop in the scaled image.
    """

    in_size: tuple[int, int]
    scaled_size: tuple[int, int]
    offset: tuple[int, int]
    out_size: tuple[int, int]

    def matrix(self) -> np.ndarray:
        """``3 x 3`` float64 map from original to output pixels (pixel-centre aware)."""
        sy = self.scaled_size[0] / self.in_size[0]
        sx = self.scaled_size[1] / self.in_size[1]
        return np.array(
            [
                [sx, 0.0, 0.5 * sx - 0.5 - self.offset[1]],
                [0.0, sy, 0.5 * sy - 0.5 - self.offset[0]],
                [0.0, 0.0, 1.0],
            ]
        )


def plan_resize(
    in_size: Sequence[int],
    size: Sequence[int],
    mode: str = "crop",
    rng: np.random.Generator | None = None,
) -> ResizePlan:
    """Plan a resize of an image of ``in_size = (h, w)`` to ``size = (H, W)``.

    Modes: ``"crop"``: keep the aspect ratio, scale so the image covers ``H x W`` (smaller images
    are upscaled), crop the centre; ``"random_crop"``: the same with a random crop position drawn
    from ``rng``; ``"stretch"``: resize to ``H x W`` ignoring the aspect ratio.
    """
    if mode not in RESIZE_MODES:
        raise ValueError(f"resize mode must be one of {RESIZE_MODES}, got {mode!r}")
    h, w = int(in_size[0]), int(in_size[1])
    oh, ow = int(size[0]), int(size[1])
    if min(h, w, oh, ow) < 1:
        raise ValueError(f"sizes must be positive, got image {(h, w)} and target {(oh, ow)}")
    if mode == "stretch":
        return ResizePlan((h, w), (oh, ow), (0, 0), (oh, ow))
    scale = max(oh / h, ow / w)
    # round, but never below the target (float error must not leave a row missing)
    sh, sw = max(oh, round(h * scale)), max(ow, round(w * scale))
    if mode == "random_crop":
        rng = rng if rng is not None else np.random.default_rng()
        top, left = int(rng.integers(0, sh - oh + 1)), int(rng.integers(0, sw - ow + 1))
    else:
        top, left = (sh - oh) // 2, (sw - ow) // 2
    return ResizePlan((h, w), (sh, sw), (top, left), (oh, ow))


def apply_resize(image: np.ndarray, plan: ResizePlan, interpolation: str = "auto") -> np.ndarray:
    """Apply a :class:`ResizePlan` to an ``(h, w)`` or ``(h, w, C)`` array.

    ``interpolation``: ``"auto"`` (area averaging when shrinking, bilinear when enlarging) or
    ``"nearest"`` (for label / binary masks).
    """
    if tuple(image.shape[:2]) != plan.in_size:
        raise ValueError(f"image of size {image.shape[:2]} does not match the plan's input size {plan.in_size}")
    sh, sw = plan.scaled_size
    if interpolation == "nearest":
        flag = cv2.INTER_NEAREST_EXACT
    elif interpolation == "auto":
        flag = cv2.INTER_AREA if sh * sw < plan.in_size[0] * plan.in_size[1] else cv2.INTER_LINEAR
    else:
        raise ValueError(f"interpolation must be 'auto' or 'nearest', got {interpolation!r}")
    scaled = image if (sh, sw) == plan.in_size else cv2.resize(image, (sw, sh), interpolation=flag)
    if image.ndim == 3 and scaled.ndim == 2:  # cv2 drops a single channel axis
        scaled = scaled[..., None]
    top, left = plan.offset
    oh, ow = plan.out_size
    return np.ascontiguousarray(scaled[top : top + oh, left : left + ow])


def resize_and_crop(
    image: np.ndarray,
    size: Sequence[int] = (240, 320),
    mode: str = "crop",
    rng: np.random.Generator | None = None,
    return_transform: bool = False,
    interpolation: str = "auto",
):
    """Scale an image so it covers ``size = (H, W)`` keeping its aspect ratio, and crop it to
    ``(H, W)`` (see :func:`plan_resize`).

    Args:
        image: ``(h, w, C)`` or ``(h, w)`` array.
        size: target ``(H, W)``.
        mode: ``"crop"`` (centre crop) or ``"random_crop"`` (crop position from ``rng``);
            ``"stretch"`` (no crop, aspect ratio ignored) is :func:`stretch_to` with the transform.
        return_transform: also return the ``3 x 3`` map from original to output pixels.
        interpolation: ``"auto"`` or ``"nearest"`` (see :func:`apply_resize`).

    Returns:
        The resized array ``(H, W[, C])``, or ``(array, matrix)`` with ``return_transform``.
    """
    plan = plan_resize(image.shape[:2], size, mode, rng)
    out = apply_resize(image, plan, interpolation)
    return (out, plan.matrix()) if return_transform else out


def stretch_to(image: np.ndarray, size: Sequence[int], interpolation: str = "auto") -> np.ndarray:
    """Resize ``image (h, w[, C])`` to ``size = (H, W)`` ignoring the aspect ratio (area averaging
    when shrinking, bilinear when enlarging: :func:`apply_resize`); an image of that size already
    is returned as it is."""
    h, w = int(size[0]), int(size[1])
    if tuple(image.shape[:2]) == (h, w):
        return image
    return apply_resize(image, plan_resize(image.shape[:2], (h, w), "stretch"), interpolation)


def long_side_size(size: Sequence[int], long_side: int) -> tuple[int, int]:
    """``(H', W')`` of an ``(H, W)`` image scaled so its long side is ``long_side`` (aspect kept,
    each side rounded, at least 1)."""
    h, w = int(size[0]), int(size[1])
    s = float(long_side) / max(h, w)
    return max(1, round(h * s)), max(1, round(w * s))


def resize_long_side(image: np.ndarray, long_side: int | None, upscale: bool = True) -> np.ndarray:
    """Resize ``image (h, w[, C])`` so its long side is ``long_side`` (:func:`long_side_size`),
    area averaging when shrinking and bilinear when enlarging (:func:`apply_resize`'s ``"auto"``).

    ``long_side=None`` (or 0) and an image already of that size return ``image`` itself; with
    ``upscale=False`` an image whose long side is already at most ``long_side`` is returned as is.
    """
    if not long_side or (not upscale and max(image.shape[:2]) <= long_side):
        return image
    size = long_side_size(image.shape[:2], long_side)
    if size == tuple(image.shape[:2]):
        return image
    return stretch_to(image, size)


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, C)`` or ``(H, W)`` array -> ``float32 (C, H, W)`` in [0, 1], by the value rule of
    :func:`image_to_float` (``uint8`` / 255, ``uint16`` / 65535, ``bool`` 0 / 1, float in [0, 1])."""
    array = np.asarray(image)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3:
        raise ValueError(f"expected an (H, W, C) or (H, W) array, got shape {array.shape}")
    if array.dtype == np.uint8:  # the data loaders' case: no float copy in numpy
        # a read-only array (an image at its own size, straight from PIL) is copied: torch may write to it
        tensor = torch.from_numpy(np.require(array, requirements=["C", "W"])).permute(2, 0, 1)
        return tensor.float().div_(255.0)
    return torch.from_numpy(np.ascontiguousarray(image_to_float(array))).permute(2, 0, 1)


def tile_images(tiles: Sequence[np.ndarray], cols: int, gap: int = 2, border: int = 0,
                labels: Sequence[str] | None = None) -> np.ndarray:
    """A contact sheet: ``uint8 (H, W, 3)`` RGB tiles in rows of ``cols`` on white, ``gap`` pixels
    after each tile and ``border`` before the first; each cell is as large as the largest tile.
    ``labels``: a short text drawn on a darkened strip at the top of each tile."""
    if not tiles:
        raise ValueError("a contact sheet needs at least one image")
    cols = max(1, min(int(cols), len(tiles)))
    rows = -(-len(tiles) // cols)
    h = max(t.shape[0] for t in tiles)
    w = max(t.shape[1] for t in tiles)
    sheet = np.full((border + rows * (h + gap), border + cols * (w + gap), 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        y, x = border + r * (h + gap), border + c * (w + gap)
        if labels is not None:
            tile = tile.copy()
            tile[:14] = (0.4 * tile[:14]).astype(np.uint8)  # darkened strip behind the label
            cv2.putText(tile, labels[k], (3, 10), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 255), 1, cv2.LINE_AA)
        sheet[y : y + tile.shape[0], x : x + tile.shape[1]] = tile
    return sheet
