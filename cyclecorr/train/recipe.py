"""The training recipe chosen from the data: fixed camera -> foreground masks + ``fixed-camera`` preset.

A recording from a fixed camera (a static background in every frame) needs foreground masks and
the static-background settings, or unordered training learns image position instead of the objects
(docs/foreground.md). ``cyclecorr train`` decides this by itself (``--recipe auto``, the default):

* a folder written by ``cyclecorr prepare`` (``prepare.json`` beside ``images/``) carries the
  decision: its camera report and whether it wrote ``masks/``;
* any other folder of images gets the same fixed-camera test (``cyclecorr.foreground.camera_report``)
  and, when the camera is fixed, masks computed from the images into ``OUT/masks``.

A moving camera changes nothing. ``--recipe none`` turns the decision off.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cyclecorr.foreground.background import camera_verdict, describe_camera

log = logging.getLogger("cyclecorr.train")

RECIPES = ("auto", "none")


@dataclass
class Recipe:
    """What the data asked for: ``root`` the image folder, ``masks`` its masks (or None),
    ``presets`` to layer under the user's settings, ``message`` the one line that says why."""

    root: str
    masks: str | None
    presets: list[str]
    message: str


def _prepared(root: Path) -> tuple[Path, dict[str, Any]] | None:
    """``(prepare folder, its prepare.json)`` when ``root`` is a prepare output or its ``images``."""
    for folder in (root, root.parent):
        summary = folder / "prepare.json"
        if summary.is_file() and (folder / "images").is_dir() and (root == folder or root == folder / "images"):
            try:
                return folder, json.loads(summary.read_text())
            except (OSError, json.JSONDecodeError) as err:
                raise ValueError(f"{summary}: unreadable prepare summary ({err}); run cyclecorr prepare again") from None
    return None


def _fixed_camera_line(camera: dict[str, Any], mask_dir: str, why: str) -> str:
    numbers = f" ({describe_camera(camera)})" if "shift_cells" in camera else ""
    return (f"{why}{numbers}: training with the masks in {mask_dir} and --config fixed-camera "
            "(--recipe none turns this off)")


def is_prepared(root: str | Path) -> bool:
    """Whether ``root`` is a ``cyclecorr prepare`` output (or its ``images`` folder): its recipe
    comes from ``prepare.json``, and it trains on the ``images`` folder."""
    root = Path(root)
    return root.is_dir() and _prepared(root) is not None


def detect_recipe(root: str | Path, out: str | Path, masks: str | None = None,
                  long_side: int | None = None, paths: list[Path] | None = None) -> Recipe | None:
    """The recipe for the unordered images at ``root`` (None: the configured settings are right).

    ``masks``: the user's mask folder, if any (kept; the fixed-camera test still decides the preset).
    Masks computed for a plain fixed-camera folder go to ``out/masks`` (reused when present).
    ``long_side``: the training resolution's long side; the camera's motion limit is in descriptor
    cells of it (default: the camera test's own default).

    ``paths``: the readable images of ``root`` (:func:`cyclecorr.data.folder.scan_images`): the
    camera test and the masks use these; without them every file found is read (an unreadable
    one is an error).

    A folder written by ``cyclecorr prepare --masks always`` gets the fixed-camera recipe with the
    masks it wrote whatever the camera test said: the user overrode the test there.
    """
    root = Path(root)
    prepared = _prepared(root) if root.is_dir() else None
    if prepared is not None:
        folder, summary = prepared
        images = folder / "images"
        plain = Recipe(str(images), masks, [], "") if images != root else None
        if not summary.get("camera"):
            return plain
        camera = summary["camera"]
        # re-judged at the training resolution (older summaries without the numbers keep their verdict)
        camera = camera_verdict(camera, long_side) if {"shift", "stability", "threshold"} <= set(camera) else camera
        written = folder / "masks"
        have_masks = bool(summary.get("masks")) and written.is_dir()
        asked = summary.get("masks_mode") == "always"
        if not camera["fixed_camera"] and not (asked and have_masks):
            if have_masks and masks is None:
                log.warning("%s: the masks there are not used: the camera test says the camera moved (%s); "
                            "--masks %s --config fixed-camera uses them anyway", folder,
                            describe_camera(camera) if "shift_cells" in camera else "prepare.json", written)
            return plain
        mask_dir = masks or (str(written) if have_masks else None)
        if mask_dir is None:
            log.warning("%s: cyclecorr prepare found a fixed camera but wrote no masks; the fixed-camera recipe "
                        "needs them: run prepare with --masks always, or give --masks DIR", folder)
            return plain
        why = ("fixed camera (cyclecorr prepare)" if camera["fixed_camera"] else
               "cyclecorr prepare --masks always wrote masks, so the camera is taken as fixed although its test "
               "said moving")
        return Recipe(str(images), mask_dir, ["fixed-camera"], _fixed_camera_line(camera, mask_dir, why))
    from cyclecorr.data.images import find_images
    from cyclecorr.foreground import camera_report

    paths = list(paths) if paths is not None else find_images(root)
    if len(paths) < 3:
        return None
    report = camera_report(paths, **({"long_side": long_side} if long_side else {}))
    if not report["fixed_camera"]:
        return None
    mask_dir = masks
    if mask_dir is None:
        from cyclecorr.foreground import compute_masks

        target = Path(out) / "masks"
        if not (target / "masks.json").is_file():
            log.info("fixed camera: computing foreground masks for %d images into %s", len(paths), target)
            compute_masks(paths, target)
        mask_dir = str(target)
    return Recipe(str(root), mask_dir, ["fixed-camera"], _fixed_camera_line(report, mask_dir, "fixed camera"))
