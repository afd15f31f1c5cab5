"""Fixture writers and fake describers shared by the evaluation tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image


def texture(h: int, w: int, seed: int = 0, blur: float = 0.0) -> np.ndarray:
    """Random colour noise ``uint8 (h, w, 3)``: every 3x3 patch is unique. ``blur > 0`` smooths it
    (Gaussian sigma in pixels, contrast stretched again) for methods that need gradients."""
    noise = np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    if blur <= 0:
        return noise
    import cv2

    smooth = cv2.GaussianBlur(noise.astype(np.float32), (0, 0), blur)
    smooth = (smooth - smooth.min()) / max(float(smooth.max() - smooth.min()), 1e-6)
    return np.round(smooth * 255).astype(np.uint8)


def write_image(path: Path, image: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path)
    return path


class PatchDescriber:
    """Dense fake method: a fixed random projection of each pixel's 3x3 colour patch, unit length.

    Descriptors move with the image content, so a pure shift of a noise texture is matched exactly
    wherever the patch is inside both images. Counts its calls.
    """

    name = "patch"

    def __init__(self, dim: int = 16, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.weight = torch.randn(dim, 3, 3, 3, generator=g)
        self.device = torch.device("cpu")
        self.calls: list[tuple[int, int]] = []

    def describe(self, image: torch.Tensor) -> torch.Tensor:
        self.calls.append(tuple(image.shape[-2:]))
        x = F.pad(image, (1, 1, 1, 1), mode="replicate")
        return F.normalize(F.conv2d(x - 0.5, self.weight), dim=1)


class CountingSparse:
    """Sparse fake method built on ``PatchDescriber``: grid every ``step`` pixels, counts calls."""

    name = "patch-sparse"

    def __init__(self, step: int = 1) -> None:
        self.dense = PatchDescriber()
        self.step = step
        self.device = torch.device("cpu")
        self.grid_calls = 0
        self.at_calls = 0

    def describe_grid(self, image):
        self.grid_calls += 1
        desc = self.dense.describe(image)[0]
        h, w = image.shape[-2:]
        ys, xs = torch.meshgrid(torch.arange(0, h, self.step), torch.arange(0, w, self.step), indexing="ij")
        points = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).float()
        return points, desc[:, ys.reshape(-1), xs.reshape(-1)].t()

    def describe_at(self, image, points):
        self.at_calls += 1
        desc = self.dense.describe(image)[0]
        idx = points.round().long()
        return desc[:, idx[:, 1], idx[:, 0]].t()


def write_shift_sequence(
    folder: Path, shift=(5, 3), size=(60, 80), layout: str = "hpatches", steps: int = 2, blur: float = 0.0
) -> Path:
    """A homography sequence whose image k is image 1 shifted by ``(k - 1) * shift`` pixels
    (content moves right / down, shift components >= 0), cut from one larger noise texture."""
    h, w = size
    dx, dy = shift
    big = texture(h + steps * dy + 2, w + steps * dx + 2, seed=1, blur=blur)
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(1, steps + 2):
        ox, oy = (k - 1) * dx, (k - 1) * dy
        # image k at pixel p shows big[p - offset]: crop starting at -offset of a padded canvas
        canvas = big[steps * dy - oy : steps * dy - oy + h, steps * dx - ox : steps * dx - ox + w]
        name = f"{k}.ppm" if layout == "hpatches" else f"img{k}.png"
        write_image(folder / name, np.ascontiguousarray(canvas))
        if k > 1:
            matrix = np.array([[1.0, 0, ox], [0, 1.0, oy], [0, 0, 1.0]])
            h_name = f"H_1_{k}" if layout == "hpatches" else f"H1to{k}p"
            np.savetxt(folder / h_name, matrix)
    return folder


def write_coco(folder: Path, images: dict[str, np.ndarray], annotations: list[dict], categories=None,
               declared_sizes: dict | None = None) -> Path:
    """A COCO keypoints JSON (``annotations.json``) with the given images written as PNG."""
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for index, (name, image) in enumerate(images.items(), start=1):
        if image is not None:
            write_image(folder / name, image)
        h, w = (declared_sizes or {}).get(name, image.shape[:2] if image is not None else (10, 10))
        entries.append({"id": index, "file_name": name, "width": int(w), "height": int(h)})
    categories = categories or [{"id": 1, "name": "mug", "keypoints": ["a", "b", "c", "d"]}]
    path = folder / "annotations.json"
    path.write_text(json.dumps({"images": entries, "annotations": annotations, "categories": categories}))
    return path
