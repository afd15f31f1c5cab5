"""Evaluation datasets: one interface (``EvalDataset``), one loader per format.

``load_dataset(format, path, **options)`` picks the loader; ``FORMATS`` lists the names. The
RGB-D loader lives in ``cyclecorr.eval.datasets.rgbd`` and is imported only when asked for.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from cyclecorr.eval.datasets.base import EvalDataset, ImageReadError, ImageRecord, PairRecord, SkipLog

# format -> (module, class, fixed options)
FORMATS = {
    "coco": ("cyclecorr.eval.datasets.coco", "COCOKeypoints", {}),
    "hpatches": ("cyclecorr.eval.datasets.homography", "HomographySequences", {"layout": "hpatches"}),
    "oxford": ("cyclecorr.eval.datasets.homography", "HomographySequences", {"layout": "oxford"}),
    "pairs": ("cyclecorr.eval.datasets.pairs", "CorrespondencePairs", {}),
    "rgbd": ("cyclecorr.eval.datasets.rgbd", "RGBDPairs", {}),
}


def loader_class(format: str) -> type[EvalDataset]:
    """The loader class of ``format`` (imported on demand; ``ValueError`` when unavailable)."""
    if format not in FORMATS:
        raise ValueError(f"unknown dataset format {format!r}; choose one of {sorted(FORMATS)}")
    module_name, class_name, _ = FORMATS[format]
    try:
        module = importlib.import_module(module_name)
        return getattr(module, class_name)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"dataset format {format!r} is not available: {module_name}.{class_name} ({err})") from err


def load_dataset(format: str, path: str | Path, **options) -> EvalDataset:
    """Build the evaluation dataset of ``format`` (one of ``FORMATS``) at ``path``.

    ``options`` go to the loader's configuration (unknown keys are an error naming the known ones).
    """
    cls = loader_class(format)
    return cls(path, **{**FORMATS[format][2], **options})


__all__ = ["FORMATS", "EvalDataset", "ImageReadError", "ImageRecord", "PairRecord", "SkipLog", "load_dataset", "loader_class"]
