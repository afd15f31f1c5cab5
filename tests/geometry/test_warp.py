"""``cyclecorr.geometry.warp``: bilinear map samples, and warps that keep the geometry of their map."""

from __future__ import annotations

import numpy as np

from cyclecorr.geometry.homography import transform_points_np
from cyclecorr.geometry.warp import sample_map, similarity_matrix, warp_crop


def test_sample_map_at_and_between_pixel_centres_and_outside():
    values = np.arange(12, dtype=np.float32).reshape(3, 4)
    points = np.array([[0.0, 0.0], [3.0, 2.0], [0.5, 0.0], [1.5, 1.5], [-2.0, 1.0], [9.0, 1.0]])
    np.testing.assert_allclose(sample_map(values, points), [0.0, 11.0, 0.5, 7.5, 0.0, 0.0], atol=1e-5)
    assert sample_map(values, np.zeros((0, 2))).shape == (0,)


def test_shrinking_warp_keeps_the_mapped_centre():
    """A warp that shrinks (and so pre-scales the image with area averaging) still sends the crop's
    bright centre pixel to ``M p``."""
    image = np.zeros((41, 41), np.float32)
    image[18:23, 18:23] = 1.0  # a 5x5 block around (20, 20)
    M = similarity_matrix((20.0, 20.0), (12.3, 9.7), angle=30.0, scale=0.4)
    out = warp_crop(image, M, (24, 28))
    ys, xs = np.mgrid[:24, :28]
    centre = np.array([(xs * out).sum(), (ys * out).sum()]) / out.sum()
    np.testing.assert_allclose(centre, transform_points_np(M, np.array([[20.0, 20.0]]))[0], atol=0.05)
