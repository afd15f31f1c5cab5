"""The simulator's folder layouts (``docs/sim.md``): the names ``cyclecorr.sim.writers`` writes and
the readers of those folders (collage crop sources, the demo) look for.

It lives in ``data``, not ``sim``: ``data`` is the lower layer (``docs/architecture.md``) and its
readers must not import the simulator, while ``sim`` may import ``data`` (as it already does for
the RGB-D frame files of ``cyclecorr.data.rgbd``).

Keypoint benchmark (``generate_benchmark``)::

    images/scene-SSSS-view-VV.png   masks/scene-SSSS-view-VV.png (16-bit instance ids)
    annotations.json                COCO keypoints; each annotation's ``mask_value`` is its
                                    instance id in the mask, each image's ``mask_file`` its mask

Unordered frames (``generate_unordered``, the training set of ``generate_paper``)::

    frame-NNNNNN.png                 RGB; true masks of the same name in the mask folder

Multi-view RGB-D (``generate_multiview``): the 7-Scenes frames of ``cyclecorr.data.rgbd`` in one
folder per scene, plus::

    scene-SSS/frame-NNNNNN.mask.png   16-bit instance ids: 0 background, 1.. objects, 1000+k distractors
    scene-SSS/objects.json            {"objects": [{"instance_id", "name", ...}], ...}
"""

from __future__ import annotations

import json
import re
from pathlib import Path

# keypoint benchmark
IMAGES = "images"  # also the image folder of `cyclecorr prepare`
MASKS = "masks"  # also the mask folder of `cyclecorr prepare`
ANNOTATIONS = "annotations.json"
MASK_VALUE = "mask_value"  # annotation key: the object's instance id in the image's mask
MASK_FILE = "mask_file"  # image key: the mask's path relative to the benchmark folder

# multi-view RGB-D
OBJECTS = "objects.json"
MASK_NAME_RE = re.compile(r"^(frame-\d+)\.mask\.png$", re.IGNORECASE)
FIRST_DISTRACTOR_ID = 1000  # instance ids below are objects, from here on distractors


def benchmark_image_name(scene: int, view: int) -> str:
    """``scene-SSSS-view-VV.png``: the file name of a view, the same in ``images/`` and ``masks/``."""
    return f"scene-{scene:04d}-view-{view:02d}.png"


def scene_folder_name(scene: int) -> str:
    """``scene-SSS``: the folder of one multi-view scene."""
    return f"scene-{scene:03d}"


def unordered_frame_name(frame: int) -> str:
    """``frame-NNNNNN.png``: a frame of an unordered set (and its true mask, in the mask folder)."""
    return f"frame-{frame:06d}.png"


def mask_name(frame: int) -> str:
    """``frame-NNNNNN.mask.png``: the instance mask beside an RGB-D frame."""
    return f"frame-{frame:06d}.mask.png"


def multiview_object_names(folder: Path) -> dict[int, str]:
    """``{instance id: object name}`` from a scene folder's ``objects.json``; ``{}`` when it is
    missing or unreadable (the crops are then named by folder and id)."""
    try:
        meta = json.loads((folder / OBJECTS).read_text())
    except (OSError, ValueError):
        return {}
    out = {}
    for item in meta.get("objects", []) if isinstance(meta, dict) else []:
        if isinstance(item, dict) and "instance_id" in item and "name" in item:
            out[int(item["instance_id"])] = str(item["name"])
    return out


def benchmark_object_names(root: Path) -> dict[str, dict[int, str]]:
    """``{image stem: {mask value: category name}}`` from a benchmark's ``annotations.json``;
    ``{}`` when the folder has none or it is not a simulator benchmark file."""
    try:
        meta = json.loads((root / ANNOTATIONS).read_text())
        categories = {c["id"]: str(c["name"]) for c in meta["categories"]}
        stems = {im["id"]: Path(im["file_name"]).stem for im in meta["images"]}
        out: dict[str, dict[int, str]] = {}
        for ann in meta["annotations"]:
            if MASK_VALUE in ann:
                out.setdefault(stems[ann["image_id"]], {})[int(ann[MASK_VALUE])] = categories[ann["category_id"]]
        return out
    except (OSError, ValueError, KeyError, TypeError):
        return {}
