"""Data: robust image loading, unordered image folders, supervised correspondence pairs (and RGB-D, see rgbd/)."""

from cyclecorr.data.folder import UnorderedImageDataset, read_pair_list
from cyclecorr.data.images import (
    IMAGE_EXTENSIONS,
    ImageReadError,
    find_images,
    load_image,
    load_mask,
    plan_resize,
    resize_and_crop,
    to_tensor,
)
from cyclecorr.data.pairs import CorrespondenceDataset, CorrespondenceFormatError, read_correspondences

__all__ = [
    "IMAGE_EXTENSIONS",
    "CorrespondenceDataset",
    "CorrespondenceFormatError",
    "ImageReadError",
    "UnorderedImageDataset",
    "find_images",
    "load_image",
    "load_mask",
    "plan_resize",
    "read_correspondences",
    "read_pair_list",
    "resize_and_crop",
    "to_tensor",
]
