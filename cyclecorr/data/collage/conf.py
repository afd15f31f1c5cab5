"""``default_conf`` of the collage scenes: the scene, cross-view and crop-extraction settings
(``CollageDataset(conf=...)``; unknown keys are errors)."""

from __future__ import annotations

from typing import Any

default_conf: dict[str, Any] = {
    "num_objects": (2, 5),  # K per item, inclusive range
    "num_distractors": (0, 2),  # distractor crops per scene (other objects), inclusive range
    "distractor_order": "random",  # "random": anywhere in the depth order; "top": above all objects
    "object_size": (0.12, 0.3),  # sqrt(pasted mask area) / sqrt(H * W), drawn per object and scene
    "max_upscale": 2.5,  # never enlarge a crop more than this (blur)
    "rotation": 180.0,  # degrees, uniform in [-r, r]
    "shear": 0.0,  # degrees, uniform in [-s, s] (0: similarity transforms)
    "aspect": 0.0,  # log aspect-ratio change, uniform in [-a, a]
    "flip": False,  # mirror each paste with probability 0.5 (descriptors would have to be mirror-invariant)
    "margin": 0.1,  # object centres lie at least this fraction of the size inside the image
    "distractor_spread": 0.6,  # distractor centre: an object's centre + this x object size, random
    "visibility_threshold": 0.5,  # a point is visible where its own paste weighs more than this
    "oversample": 2,  # candidate points per wanted point
    # chance of a random texture instead of a background image; None: 1 without backgrounds, else 0
    "texture_probability": None,
    "return_masks": True,  # add mask_a, mask_b (1, H, W): union of everything pasted
    # sim multi-view / RGB-D sources only: scene B pastes a crop of the same object from another
    # frame, correspondences by depth reprojection with the occlusion test (cyclecorr.geometry.reproject)
    "cross_view": False,
    "view_gap": (1, 30),  # frame-number distance of the two crops, inclusive range
    "occlusion_tolerance": 0.01,  # metres (see reproject_points)
    "occlusion_relative": 0.01,
    # crop extraction
    "mask_dir": None,  # masks for a plain image folder (matched by data.images.match_masks)
    "mask_kind": "auto",  # "auto" (16-bit: instance ids, 8-bit: binary), "binary", "instance"
    "split_components": True,  # binary masks: one object per connected component
    "min_area": 100,  # crops with fewer mask pixels are skipped (and counted)
    "padding": 2,  # pixels of context kept around a crop's bounding box
    "sim_distractors": False,  # sim masks: also use distractor instances (ids >= 1000) as objects
    "frame_stride": 1,  # sim multi-view: use every n-th frame
    "max_crops": None,  # keep at most this many crops (evenly spaced), None: all
}

