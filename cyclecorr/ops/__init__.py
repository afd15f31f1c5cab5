"""Pure tensor operations on descriptor maps (no model, data or training code)."""

from cyclecorr.ops.correspondence import (
    MatchDistribution,
    argmax_match,
    cell_centers,
    cell_to_pixel,
    expected_descriptor,
    heatmap_softmax,
    match_distribution,
    pixel_to_cell,
    sample_descriptors,
    similarity_heatmap,
    spatial_expectation,
    variance_in_unit,
)

__all__ = [
    "MatchDistribution",
    "argmax_match",
    "cell_centers",
    "cell_to_pixel",
    "expected_descriptor",
    "heatmap_softmax",
    "match_distribution",
    "pixel_to_cell",
    "sample_descriptors",
    "similarity_heatmap",
    "spatial_expectation",
    "variance_in_unit",
]
