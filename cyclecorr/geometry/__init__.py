"""Geometry: 3x3 pixel maps, paired augmentation with known geometry (and reprojection, see reproject.py)."""

from cyclecorr.geometry.augment import AugmentedView, KeypointSample, PairAugmentation, sample_keypoints
from cyclecorr.geometry.homography import (
    inside_image,
    resize_homography,
    resize_scale_matrix,
    scale_matrix,
    transform_points,
)

__all__ = [
    "AugmentedView",
    "KeypointSample",
    "PairAugmentation",
    "sample_keypoints",
    "inside_image",
    "resize_homography",
    "resize_scale_matrix",
    "scale_matrix",
    "transform_points",
]
