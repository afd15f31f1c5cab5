"""Evaluation: keypoint-matching benchmarks, metrics, baselines and reports.

Data flows one way::

    eval.datasets  -> images + pairs of corresponding points (original-image pixels)
    eval.methods   -> a describer per method (image -> unit descriptor image)
    eval.matching  -> nearest-neighbour predictions, descriptors computed once per image
    eval.metrics   -> PCK@k, AUC over k = 1..50, normalised pixel error
    eval.report    -> JSON, CSV, markdown table, PNG plot

``evaluate`` (in ``eval.matching``) runs one method on one dataset; ``run_benchmark`` (in
``eval.benchmark``) runs several, names the rows and collects the failures: the ``cyclecorr
evaluate`` command, the demo and the benchmark scripts call it.
"""

from cyclecorr.eval.benchmark import BenchmarkResults, run_benchmark
from cyclecorr.eval.datasets import EvalDataset, ImageRecord, PairRecord, SkipLog, load_dataset
from cyclecorr.eval.matching import EvalResult, evaluate
from cyclecorr.eval.methods import Describer, SparseDescriber, create_method, list_methods

__all__ = [
    "BenchmarkResults",
    "Describer",
    "SparseDescriber",
    "EvalDataset",
    "EvalResult",
    "ImageRecord",
    "PairRecord",
    "SkipLog",
    "create_method",
    "evaluate",
    "list_methods",
    "load_dataset",
    "run_benchmark",
]
