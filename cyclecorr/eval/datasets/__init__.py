"""Evaluation datasets: one interface (``EvalDataset``), one loader per format.

``load_dataset(format, path, **options)`` picks the loader; ``FORMATS`` lists the names. The
RGB-D loader lives in ``cyclecorr.eval.datasets.rgbd`` and is imported only when asked for.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from cyclecorr.eval.datasets.base import EvalDataset, ImageReadError, ImageRecord, PairRecord, SkipLog
from cyclecorr.names import Registry

# format -> (module, class, fixed options); the classes are imported on demand
FORMATS = Registry("dataset format")
FORMATS.register("coco", ("cyclecorr.eval.datasets.coco", "COCOKeypoints", {}))
FORMATS.register("hpatches", ("cyclecorr.eval.datasets.homography", "HomographySequences", {"layout": "hpatches"}))
FORMATS.register("oxford", ("cyclecorr.eval.datasets.homography", "HomographySequences", {"layout": "oxford"}))
FORMATS.register("pairs", ("cyclecorr.eval.datasets.pairs", "CorrespondencePairs", {}))
FORMATS.register("rgbd", ("cyclecorr.eval.datasets.rgbd", "RGBDPairs", {}))


def register_format(name: str, module: str, class_name: str, options: dict | None = None) -> None:
    """Add a dataset format: ``module.class_name(path, **options, **user_options)`` loads it
    (imported when first asked for); a name that is already registered is a ``ValueError``."""
    FORMATS.register(name, (module, class_name, dict(options or {})))


def loader_class(format: str) -> type[EvalDataset]:
    """The loader class of ``format`` (imported on demand; ``ValueError`` when unknown or unavailable)."""
    module_name, class_name, _ = FORMATS.get(format)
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
    return cls(path, **{**FORMATS.get(format)[2], **options})


__all__ = ["FORMATS", "EvalDataset", "ImageReadError", "ImageRecord", "PairRecord", "SkipLog", "load_dataset", "loader_class",
           "register_format"]
