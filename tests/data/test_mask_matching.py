"""One mask-matching rule for ``train --masks``, the foreground user masks and the collage sources.

Each layout below is given to the three entry points; they must find the same mask files, or
raise the same kind of error naming the problem.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cyclecorr.data.collage import sources
from cyclecorr.data.folder import UnorderedImageDataset
from cyclecorr.data.images import find_images
from cyclecorr.foreground.masks import find_user_masks

H, W = 24, 32

# layout: (image files, mask files, expected: mask per image in image order | (error type, regex))
LAYOUTS = {
    "flat": (["a.jpg", "b.jpg"], ["a.png", "b.png"], ["a.png", "b.png"]),
    "other_suffix": (["a.jpg", "b.jpg"], ["a.bmp", "b.tif"], ["a.bmp", "b.tif"]),
    "hidden_file_is_not_a_mask": (["a.jpg", "b.jpg"], ["a.png", ".b.png", "b.png"], ["a.png", "b.png"]),
    "duplicate_stem": (["a.jpg", "b.jpg"], ["a.png", "a.bmp", "b.png"],
                       (ValueError, r"several masks for a.jpg: a.bmp, a.png")),
    "nested_mirrored": (["x/a.jpg", "y/a.jpg"], ["x/a.png", "y/a.png"], ["x/a.png", "y/a.png"]),
    "nested_flat_masks": (["x/a.jpg", "y/b.jpg"], ["a.png", "b.png"], ["a.png", "b.png"]),
    "nested_shared_flat_mask": (["x/a.jpg", "y/a.jpg"], ["a.png"],
                                (ValueError, r"two images share the stem 'a' .*x/a.jpg.*y/a.jpg.* the mask a.png")),
    "missing": (["a.jpg", "b.jpg"], ["a.png"], (FileNotFoundError, r"no mask for 1 of 2 images: b.jpg")),
    "mask_deeper_than_image": (["a.jpg", "b.jpg"], ["a.png", "sub/b.png"],
                               (FileNotFoundError, r"no mask for 1 of 2 images: b.jpg")),
}


def _write_layout(tmp_path: Path, images: list[str], masks: list[str]) -> tuple[Path, Path]:
    image_dir, mask_dir = tmp_path / "images", tmp_path / "masks"
    rng = np.random.default_rng(0)
    for name in images:
        (image_dir / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(image_dir / name), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    mask = np.zeros((H, W), np.uint8)
    mask[4:18, 6:20] = 255
    for name in masks:
        (mask_dir / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(mask_dir / name), mask)
    return image_dir, mask_dir


def _dataset(image_dir: Path, mask_dir: Path) -> list[Path]:
    return UnorderedImageDataset(image_dir, size=(16, 16), masks=mask_dir).mask_paths


def _foreground(image_dir: Path, mask_dir: Path) -> list[Path]:
    return find_user_masks(mask_dir, find_images(image_dir), root=image_dir)


def _collage(image_dir: Path, mask_dir: Path, monkeypatch) -> list[Path]:
    seen: list[Path] = []
    add_image = sources._Loader.add_image

    def recording(self, image, mask, *args, **kwargs):
        seen.append(mask)
        return add_image(self, image, mask, *args, **kwargs)

    monkeypatch.setattr(sources._Loader, "add_image", recording)
    sources.load_crops(image_dir, conf={"mask_dir": str(mask_dir)})
    return seen


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_every_entry_point_matches_masks_by_one_rule(tmp_path, monkeypatch, layout):
    images, masks, expected = LAYOUTS[layout]
    image_dir, mask_dir = _write_layout(tmp_path, images, masks)
    entry_points = {
        "train --masks": lambda: _dataset(image_dir, mask_dir),
        "find_user_masks": lambda: _foreground(image_dir, mask_dir),
        "collage": lambda: _collage(image_dir, mask_dir, monkeypatch),
    }
    for name, call in entry_points.items():
        if isinstance(expected, tuple):
            error, pattern = expected
            with pytest.raises(error, match=pattern):
                call()
        else:
            found = call()
            assert [p.relative_to(mask_dir).as_posix() for p in found] == expected, name


def test_image_paths_without_a_root_match_by_name(tmp_path):
    """Without a root (a list of paths) the relative path is the file name: masks sit at the top."""
    from cyclecorr.data.images import match_masks

    image_dir, mask_dir = _write_layout(tmp_path, ["x/a.jpg", "y/b.jpg"], ["a.png", "b.png"])
    paths = [image_dir / "x/a.jpg", image_dir / "y/b.jpg"]
    assert [p.name for p in find_user_masks(mask_dir, paths)] == ["a.png", "b.png"]
    with pytest.raises(FileNotFoundError, match="mask folder not found"):
        match_masks(tmp_path / "nowhere", paths)
