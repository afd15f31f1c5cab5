"""Pure tensor operations on descriptor maps (no model, data or training code)."""

from cyclecorr.ops.correspondence import (
    MatchDistribution,
    argmax_match,
    argmax_match_upsampled,
    cell_centers,
    cell_to_pixel,
    expected_descriptor,
    heatmap_softmax,
    match_distribution,
    pixel_to_cell,
    sample_descriptors,
    similarity_heatmap,
    spatial_expectation,
    upsample_bilinear,
    upsampled_inverse_norm,
    variance_in_unit,
)

__all__ = [
    "MatchDistribution",
    "argmax_match",
    "argmax_match_upsampled",
    "cell_centers",
    "cell_to_pixel",
    "expected_descriptor",
    "heatmap_softmax",
    "match_distribution",
    "pixel_to_cell",
    "sample_descriptors",
    "similarity_heatmap",
    "spatial_expectation",
    "upsample_bilinear",
    "upsampled_inverse_norm",
    "variance_in_unit",
]
