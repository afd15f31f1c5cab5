"""Tabletop scene simulator (pybullet TinyRenderer): unordered RGB training sets, multi-view RGB-D
folders in the 7-Scenes layout and keypoint benchmarks in COCO keypoints JSON. See ``docs/sim.md``.

``pybullet`` is imported only when a simulator is created, so importing this package is cheap.
"""

from cyclecorr.sim.assets import ObjectAsset, builtin_assets, folder_assets, load_obj
from cyclecorr.sim.keypoints import boundary_distance, mesh_keypoints, visibility
from cyclecorr.sim.render import Camera, Light, backproject, intrinsics, intrinsics_from_projection, look_at, project
from cyclecorr.sim.scene import TabletopSim
from cyclecorr.sim.writers import (
    contact_sheet,
    generate_benchmark,
    generate_multiview,
    generate_paper,
    generate_unordered,
    object_correspondences,
    write_paper_pairs,
    write_paper_val,
)

__all__ = [
    "ObjectAsset",
    "builtin_assets",
    "folder_assets",
    "load_obj",
    "mesh_keypoints",
    "visibility",
    "boundary_distance",
    "Camera",
    "Light",
    "intrinsics",
    "intrinsics_from_projection",
    "look_at",
    "project",
    "backproject",
    "TabletopSim",
    "generate_unordered",
    "generate_multiview",
    "generate_benchmark",
    "generate_paper",
    "write_paper_pairs",
    "write_paper_val",
    "object_correspondences",
    "contact_sheet",
]
