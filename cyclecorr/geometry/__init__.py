"""Geometry: 3x3 pixel maps, paired augmentation with known geometry (and reprojection, see reproject.py;
numpy image warps, see warp.py)."""

from cyclecorr.geometry.augment import AugmentedView, KeypointSample, PairAugmentation, sample_keypoints
from cyclecorr.geometry.homography import (
    W_EPS,
    inside_image,
    inside_image_np,
    resize_homography,
    resize_scale_matrix,
    scale_matrix,
    transform_points,
    transform_points_np,
)

__all__ = [
    "AugmentedView",
    "KeypointSample",
    "PairAugmentation",
    "sample_keypoints",
    "W_EPS",
    "inside_image",
    "inside_image_np",
    "resize_homography",
    "resize_scale_matrix",
    "scale_matrix",
    "transform_points",
    "transform_points_np",
]
