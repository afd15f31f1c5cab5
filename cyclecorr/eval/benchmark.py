"""One evaluation entry point: several methods on one dataset, one row each.

``run_benchmark`` creates each method (a name or model path for ``create_method``, or a describer
object as it is), names the rows uniquely (``report.unique_names``), runs ``matching.evaluate`` on
each with the same options and collects what could not be created or evaluated in ``failed``
(name -> reason) instead of stopping the comparison. The ``cyclecorr evaluate`` command, the demo
and the comparison scripts (``benchmarks/compare.py``, ``fixed_camera_path.py``, ``paper_regime.py``,
``validation_study.py``) go through it; the timing scripts (``benchmarks/speed.py``,
``search_speed.py``) and training's labelled validation score call ``matching.evaluate`` directly
for their one method.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cyclecorr.eval import methods as eval_methods
from cyclecorr.eval.datasets import EvalDataset, load_dataset, loader_class
from cyclecorr.eval.matching import EvalResult, evaluate
from cyclecorr.eval.report import unique_names

__all__ = ["BenchmarkResults", "check_model_files", "load_benchmark_dataset", "run_benchmark"]

logger = logging.getLogger("cyclecorr.eval")

# errors that make one method unusable without stopping the others
CREATE_ERRORS = (ValueError, KeyError, FileNotFoundError, RuntimeError, TypeError)
EVALUATE_ERRORS = (RuntimeError, ValueError)  # e.g. out of memory, a describer returning bad shapes


@dataclass
class BenchmarkResults:
    """The rows of a benchmark: ``results`` (one ``EvalResult`` per evaluated method, in the order
    given) and ``failed`` (row name -> why it has no result). Iterating gives the results."""

    results: list[EvalResult] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)

    def __iter__(self) -> Iterator[EvalResult]:
        return iter(self.results)

    def __len__(self) -> int:
        return len(self.results)

    def __getitem__(self, index: int) -> EvalResult:
        return self.results[index]


def _is_model_file(name) -> bool:
    return isinstance(name, (str, Path)) and (Path(name).exists() or str(name).endswith((".safetensors", ".ckpt")))


def check_model_files(methods: Sequence) -> dict[str, str]:
    """``{method: reason}`` for the model files among ``methods`` that cannot load (cheap: before any
    dataset is read); names and describer objects are not checked."""
    from cyclecorr.models.checkpoint import check_model_file

    failed = {}
    for name in methods:
        if _is_model_file(name):
            try:
                check_model_file(name)
            except (ValueError, FileNotFoundError) as err:
                failed[str(name)] = str(err)
    return failed


def load_benchmark_dataset(format: str, path: str | Path, options: Mapping[str, Any] | None = None,
                           max_pairs: int | None = None, seed: int = 0) -> EvalDataset:
    """``load_dataset(format, path, **options)`` capped at a seeded sample of ``max_pairs`` pairs.

    Loaders that sample (pairs, query points) get ``seed``; those that can cap pairs before the
    expensive part (e.g. RGB-D reprojection) get ``max_pairs``, the others are capped afterwards.
    ``options`` given explicitly win over both."""
    options = {str(key).replace("-", "_"): value for key, value in (options or {}).items()}
    known = getattr(loader_class(format), "default_conf", {})
    if "seed" in known:
        options.setdefault("seed", seed)
    if "max_pairs" in known and max_pairs is not None:
        options.setdefault("max_pairs", max_pairs)
    dataset = load_dataset(format, path, **options)
    dataset.limit_pairs(max_pairs, seed)
    return dataset


def _warn(name: str, message: str) -> None:
    logger.warning("method %s: %s", name, message)


def run_benchmark(
    methods: Sequence,
    dataset: EvalDataset,
    conf: Mapping[str, Any] | None = None,
    names: Sequence[str | None] | None = None,
    progress: bool | None = None,
    device: str = "cpu",
    method_options: Mapping[str, Any] | Callable[[str], Mapping[str, Any]] | None = None,
    strict: bool = False,
    on_result: Callable[[EvalResult], None] | None = None,
    on_failure: Callable[[str, str], None] | None = _warn,
) -> BenchmarkResults:
    """Evaluate ``methods`` on ``dataset``, one result per method.

    Args:
        methods: method names or model paths (``create_method``) or describer objects.
        dataset: an ``EvalDataset``.
        conf: ``matching.evaluate`` options (``resize``, ``search``, ``cache_bytes``, ``progress``,
            ``max_elements``).
        names: row label of the i-th method (``None`` or missing: the method's own name); labels
            that repeat get suffixes (``report.unique_names``).
        progress: the progress bar (overrides ``conf["progress"]``; ``None``: as ``conf`` says).
        device: torch device of the created methods.
        method_options: keyword options of ``create_method``: one mapping for every method, or a
            function ``name -> options``.
        strict: raise the first error instead of collecting it in ``failed``.
        on_result: called with each result as it is done (e.g. to print a line).
        on_failure: called with ``(name, message)`` for each method that fails.

    Returns:
        ``BenchmarkResults``: the results in the order of ``methods`` and ``failed`` (name ->
        reason) for the methods that could not be created (``label or name``) or evaluated.

    Where every row's name is known before the methods are created (a label for each name or
    path), the methods are created one at a time, right before their evaluation, so only one
    model is held at once; otherwise all are created first (a model's name comes from its run
    folder) and then evaluated.
    """
    conf = dict(conf or {})
    if progress is not None:
        conf["progress"] = progress
    names = list(names or [])
    if len(names) > len(methods):
        raise ValueError(f"{len(names)} names for {len(methods)} methods; give at most one per method")
    labels = names + [None] * (len(methods) - len(names))
    out = BenchmarkResults()

    def fail(name: str, reason: str, message: str) -> None:
        out.failed[name] = reason
        if on_failure is not None:
            on_failure(name, message)

    def create(method, label):
        if isinstance(method, (str, Path)):
            name = str(method)
            options = method_options(name) if callable(method_options) else method_options
            try:
                # looked up when called: a replaced ``methods.create_method`` (tests, plugins) is used
                method = eval_methods.create_method(name, device, **dict(options or {}))
            except CREATE_ERRORS as err:
                if strict:
                    raise
                fail(label or name, str(err), f"skipped: {err}")
                return None
        if label is not None:
            method.name = label
        return method

    def run(method) -> None:
        try:
            result = evaluate(method, dataset, conf)
        except EVALUATE_ERRORS as err:
            if strict:
                raise
            fail(method.name, f"failed during the evaluation: {err}", f"failed during the evaluation: {err}")
            return
        out.results.append(result)
        if on_result is not None:
            on_result(result)

    # rows are told apart by name: two models of runs called the same get suffixes
    known = [label if label is not None else None if isinstance(m, (str, Path)) else m.name
             for m, label in zip(methods, labels)]
    if all(name is not None for name in known):
        # every row's name is known up front: create one method at a time (one model in memory)
        for method, label in zip(methods, unique_names(known)):
            method = create(method, label)
            if method is not None:
                run(method)
                del method
        return out
    # a method's own name is only known once it is created: create all, then name and evaluate
    created = [m for m in (create(m, label) for m, label in zip(methods, labels)) if m is not None]
    for method, unique in zip(created, unique_names([m.name for m in created])):
        method.name = unique
    for method in created:
        run(method)
    return out
