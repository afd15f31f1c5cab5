"""Collage scenes: object crops pasted on random backgrounds, with exact correspondences.

The "MO Collage Scenes" baseline of the paper trains a descriptor network with the distributional
loss on synthetic scenes composed from masked object crops. Here each item builds **two** scenes,
A and B, from the same ``K`` objects: every crop is pasted into each scene with its own random
similarity (optionally affine) transform, on a different background, in a random depth order,
with optional distractor crops of *other* objects that may cover them. A point on a crop's mask
moves with the crop's ``3 x 3`` matrices ``M_A`` and ``M_B``, so the correspondence
``M_A p <-> M_B p`` is exact; it is *valid* where the point is visible in both scenes (its own
pasted mask, not covered by a later paste).

Crop sources (see ``docs/collage.md``):

* a folder with ``images/`` and ``masks/`` (same file stems, masks 0/255: what ``cyclecorr
  prepare`` writes); each connected component of a binary mask is one object. 16-bit masks (the
  simulator's ``benchmark`` layout) are instance ids: one object per id, named by the category
  of ``annotations.json`` when the folder has one.
* a simulator multi-view folder (``scene-SSS/frame-NNNNNN.color.png`` + ``frame-NNNNNN.mask.png``
  with 16-bit instance ids, ``docs/sim.md``): one crop per instance id and frame; the object
  identity is its name from ``objects.json`` (else ``(scene folder, id)``), so two crops of the
  same object never meet in one item. With ``conf["cross_view"]`` scene B pastes the object's crop
  from another frame and the correspondences come from depth reprojection.
* a folder of images with ``conf["mask_dir"]`` naming the mask folder (matched by ``cyclecorr.data.images.match_masks``).
* in code: a list of ``(image, mask)`` arrays (or :class:`ObjectCrop`).

Pixel convention: ``(x, y)``, ``(0, 0)`` the centre of the top-left pixel. OpenCV's
``warpAffine`` uses the same convention, so a crop warped with ``M`` puts crop pixel ``p`` at
``M p`` (checked in ``tests/data/test_collage.py``).

Modules by job: ``conf`` (``default_conf``), ``sources`` (crops from folders and arrays; the
simulator's file names come from ``cyclecorr.data.sim_layout``), ``scene`` (pasting, the
:class:`Collage` record) and ``dataset`` (:class:`CollageDataset`). The 2-D maps and warps are
``cyclecorr.geometry.warp``; ``apply_matrix`` is ``cyclecorr.geometry.transform_points_np``.
"""

from cyclecorr.data.collage.conf import default_conf
from cyclecorr.data.collage.dataset import CollageDataset
from cyclecorr.data.collage.scene import Collage, compose
from cyclecorr.data.collage.sources import ObjectCrop, crops_from_arrays, load_crops
from cyclecorr.geometry.homography import transform_points_np as apply_matrix
from cyclecorr.geometry.warp import sample_map, similarity_matrix, warp_crop

__all__ = [
    "ObjectCrop",
    "Collage",
    "CollageDataset",
    "default_conf",
    "load_crops",
    "crops_from_arrays",
    "similarity_matrix",
    "apply_matrix",
    "warp_crop",
    "sample_map",
    "compose",
]
