"""``cyclecorr evaluate``: keypoint-matching benchmark of one or more methods on one dataset."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

HELP = "evaluate descriptor methods on annotated keypoints (PCK, AUC, normalised error; json/csv/md/png report)"


def _key_values(items: list[str], option: str) -> list[tuple[str, object]]:
    """``KEY=VALUE`` items parsed like ``cyclecorr train --set`` (values by the config's YAML loader)."""
    from cyclecorr.conf import parse_key_value

    return [parse_key_value(item, option) for item in items]


def _method_options(pairs: list[tuple[str, object]], method: str) -> dict:
    """Options for ``method``: plain ``KEY`` ones apply to every method, ``METHOD.KEY`` to one."""
    out = {}
    for key, value in pairs:
        target, dot, name = key.rpartition(".")
        if not dot:
            out[key.replace("-", "_")] = value
        elif target == method:
            out[name.replace("-", "_")] = value
    return out


def split_set(items: list[tuple[str, object]]) -> tuple[list[tuple[str, object]], list[tuple[str, object]]]:
    """``--set`` items -> (dataset options, method options) in the ``--data-opt`` / ``--method-opt`` form.

    ``data.KEY=V`` is a dataset loader option, ``method.KEY=V`` an option of every method and
    ``method.METHOD.KEY=V`` one of ``METHOD`` only (which may hold dots itself, e.g. ``timm:`` names).
    """
    data, method = [], []
    for key, value in items:
        section, dot, rest = key.partition(".")
        if not dot or not rest.strip(".") or section not in ("data", "method"):
            raise ValueError(
                f"--set {key}={value!r}: the key must be data.KEY, method.KEY or method.METHOD.KEY "
                "(e.g. data.max_pairs=100, method.sift.grid_step=2)"
            )
        (data if section == "data" else method).append((rest, value))
    for key, value in data:
        if "." in key:
            raise ValueError(f"--set data.{key}={value!r}: dataset options have no sub-keys")
    return data, method


def format_names() -> list[str]:
    """The registered dataset formats (``cyclecorr.eval.datasets.register_format`` adds to them)."""
    from cyclecorr.registry import list_formats

    return list(list_formats())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cyclecorr.commands import MODEL_HELP as MODEL_PATH_HELP
    from cyclecorr.commands import registered

    parser.add_argument("--data", type=Path, help="dataset file or folder (required)")
    parser.add_argument(
        "--format", type=registered(format_names, "dataset format"), metavar="FORMAT",
        # the names are not in the help text: listing them would import the evaluation package
        help="dataset format (required): a registered one, e.g. coco, hpatches, rgbd (--list names them all)",
    )
    parser.add_argument(
        "--method", action="append", metavar="NAME_OR_MODEL",
        help=f"method name (sift, xfeat, imagenet-<backbone>, dinov2-vits14, ...) or a model: {MODEL_PATH_HELP}; "
             "repeatable (required)",
    )
    parser.add_argument(
        "--name", action="append", default=[], metavar="LABEL",
        help="row label of the i-th --method (default: the method name, or a model's run folder); repeatable",
    )
    parser.add_argument("--out", type=Path, help="output folder for results.{json,csv,md} and pck.png (required)")
    parser.add_argument("--list", action="store_true", help="list the methods and dataset formats and exit")
    parser.add_argument("--resize", type=int, default=None, metavar="N",
                        help="run methods on images with long side N (errors stay in dataset pixels)")
    parser.add_argument("--max-pairs", type=int, default=None, metavar="N", help="seeded random sample of N pairs")
    parser.add_argument("--seed", type=int, default=0, help="seed for pair sampling and random query points")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    parser.add_argument("--data-opt", action="append", default=[], metavar="KEY=VALUE",
                        help="dataset loader option, e.g. grid_step=16, resize=640, min_visibility=1; repeatable")
    parser.add_argument("--method-opt", action="append", default=[], metavar="KEY=VALUE",
                        help="method option: KEY=VALUE for every --method, METHOD.KEY=VALUE for one "
                             "(e.g. sift.grid_step=2, dinov2-vitb14.weights=/models/dinov2-base); repeatable")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set",
                        help="data.KEY=VALUE: a dataset option (like --data-opt), method.KEY=VALUE: an option of "
                             "every method, method.METHOD.KEY=VALUE: of one (like --method-opt); repeatable")
    parser.add_argument("--cache-mb", type=int, default=2048, help="memory budget of the descriptor cache")
    parser.add_argument("--search", default="coarse_to_fine", choices=["coarse_to_fine", "implicit", "explicit"],
                        help="nearest-neighbour search of strided methods (same matches; docs/evaluation.md)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--quiet", action="store_true", help="do not print each skipped item")


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from cyclecorr.checks import check_output_dir
    from cyclecorr.commands import check_device
    from cyclecorr.eval.benchmark import check_model_files, load_benchmark_dataset, run_benchmark
    from cyclecorr.eval.report import FILES, rich_table, write_report

    if args.list:
        from cyclecorr.registry import format_listing

        print(format_listing(["methods", "formats"]))
        return 0
    set_data, set_method = split_set(_key_values(args.set, "--set"))
    data_opt = _key_values(args.data_opt, "--data-opt") + set_data
    method_opt = _key_values(args.method_opt, "--method-opt") + set_method
    missing = [f"--{k}" for k in ("data", "format", "method", "out") if not getattr(args, k)]
    if missing:
        raise ValueError(f"{', '.join(missing)} required (or --list)")
    if len(args.name) > len(args.method):
        raise ValueError(f"{len(args.name)} --name for {len(args.method)} --method; give at most one per method")
    console = Console()
    if not console.is_terminal:  # pipes and logs: do not squeeze the table to 80 columns
        console = Console(width=160)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING, format="%(message)s", stream=sys.stderr)

    def skipped(name: str, message: str) -> None:
        console.print(f"[red]method {name}: {message}[/red]")

    # before any work: an unusable --out, or checkpoint files that cannot load (those are skipped
    # like any failing method, but known before the dataset is read)
    check_device(args.device)
    check_output_dir(args.out, "output folder (--out)")
    failed = check_model_files(args.method)
    for name, reason in failed.items():
        skipped(name, f"skipped: {reason}")
    if len(failed) == len(args.method):
        raise ValueError(f"no method can be evaluated: {'; '.join(failed.values())}")
    dataset = load_benchmark_dataset(args.format, args.data, dict(data_opt), args.max_pairs, args.seed)
    console.print(f"{dataset!r}")
    if not dataset.pairs:
        raise ValueError(f"{args.data}: no usable pair: {dataset.why_no_pairs()}")

    def done(result) -> None:
        t = result.timing
        console.print(
            f"{result.method}: {result.metrics['num_pairs']} pairs, {result.metrics['num_keypoints']} keypoints, "
            f"{t['total']:.1f} s ({t['describe']:.1f} s in {t['describe_calls']} describe calls, "
            f"{100 * t['fraction_outside_describe']:.0f}% outside)"
        )

    labels = args.name + [None] * (len(args.method) - len(args.name))
    todo = [(name, label) for name, label in zip(args.method, labels) if name not in failed]
    bench = run_benchmark(
        [name for name, _ in todo], dataset, names=[label for _, label in todo], device=args.device,
        conf={"resize": args.resize, "cache_bytes": args.cache_mb * 1024**2, "search": args.search},
        progress=not args.no_progress, method_options=lambda name: _method_options(method_opt, name),
        on_result=done, on_failure=skipped,
    )
    failed.update(bench.failed)
    results = bench.results
    if not results:
        raise ValueError(f"no method could be evaluated: {failed}")
    title = f"{dataset.name} ({args.format})"
    paths = write_report(
        results, args.out, title=title, failed=failed,
        extra={"data": str(args.data), "format": args.format, "failed_methods": failed,
               "command": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if not k.startswith("_")}},
    )
    console.print(rich_table(results, title))
    if len(dataset.skipped) or any(len(r.skipped) for r in results):
        counts = {}
        for r in results:
            counts.update({k: max(v, counts.get(k, 0)) for k, v in r.skipped.counts.items()})
        console.print("skipped: " + ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())))
    console.print("wrote " + ", ".join(str(paths[k]) for k in FILES))
    return 0 if not failed else 3
