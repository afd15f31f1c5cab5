"""Reports of evaluations: JSON (everything), CSV, a markdown table, a PCK-vs-threshold plot.

The table has one row per method in the paper's column order, each cell ``mean±std`` over
keypoints with three decimals and no leading zero (``.100±.300``)::

    | Method | PCK@3 | PCK@5 | PCK@10 | PCK@25 | PCK@50 | AUC@[1..50] | Norm. mean pixel error |
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path

from cyclecorr.eval.matching import EvalResult
from cyclecorr.eval.metrics import AUC_THRESHOLDS, COLUMNS, PCK_THRESHOLDS

HEADERS = tuple(f"PCK@{k}" for k in PCK_THRESHOLDS) + ("AUC@[1..50]", "Norm. mean pixel error")
FILES = {"json": "results.json", "csv": "results.csv", "markdown": "results.md", "plot": "pck.png"}


def format_number(value: float) -> str:
    """Three decimals without the leading zero: ``0.1 -> '.100'``, ``1 -> '1.000'``."""
    if value is None or not math.isfinite(value):
        return "n/a"
    text = f"{value:.3f}"
    if text.startswith("0."):
        return text[1:]
    if text.startswith("-0."):
        return "-" + text[2:]
    return text


def format_cell(stats: dict) -> str:
    """``{"mean": m, "std": s}`` as ``.mmm±.sss``."""
    return f"{format_number(stats['mean'])}±{format_number(stats['std'])}"


def table_rows(results: Sequence[EvalResult], level: str = "keypoints") -> list[list[str]]:
    """``[[method, cell, ...], ...]`` in ``HEADERS`` order; ``level`` is ``keypoints`` or ``per_pair``."""
    return [[r.method] + [format_cell(r.metrics[level][c]) for c in COLUMNS] for r in results]


def markdown_table(results: Sequence[EvalResult], level: str = "keypoints") -> str:
    """The comparison table in markdown (one row per method)."""
    lines = ["| Method | " + " | ".join(HEADERS) + " |", "|---" * (len(HEADERS) + 1) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in table_rows(results, level)]
    return "\n".join(lines) + "\n"


def markdown_report(results: Sequence[EvalResult], title: str = "Keypoint matching", failed: dict | None = None) -> str:
    """Markdown with the keypoint-level table (paper style), the per-pair table, counts, timing and
    the methods that could not be evaluated (``failed``: name -> reason)."""
    parts = [f"# {title}\n", "Mean ± std over keypoints:\n", markdown_table(results, "keypoints")]
    parts += ["\nMean ± std over pairs (each pair's mean first):\n", markdown_table(results, "per_pair")]
    parts.append("\n| Method | pairs | keypoints | skipped | time [s] | in describe [s] | outside describe |")
    parts.append("|---|---|---|---|---|---|---|")
    for r in results:
        t = r.timing
        parts.append(
            f"| {r.method} | {r.metrics['num_pairs']} | {r.metrics['num_keypoints']} | {len(r.skipped)} | "
            f"{t['total']:.1f} | {t['describe']:.1f} | {100 * t['fraction_outside_describe']:.0f}% |"
        )
    skipped = {}
    for r in results:
        for reason, count in r.skipped.counts.items():
            skipped[reason] = max(skipped.get(reason, 0), count)
    if skipped:
        parts.append("\nSkipped items: " + ", ".join(f"{reason}: {count}" for reason, count in sorted(skipped.items())))
    for name, reason in (failed or {}).items():
        parts.append(f"\nNot evaluated: `{name}`: {reason}")
    return "\n".join(parts) + "\n"


def write_json(results: Sequence[EvalResult], path: str | Path, extra: dict | None = None) -> Path:
    """All numbers of all methods: ``{"methods": [EvalResult.to_dict(), ...], **extra}``."""
    path = Path(path)
    payload = {**(extra or {}), "definitions": DEFINITIONS, "methods": [r.to_dict() for r in results]}
    # NaN (e.g. a method with no evaluated pair) becomes null: strict JSON for other tools.
    path.write_text(json.dumps(_finite(payload), indent=2, default=_json_default, allow_nan=False))
    return path


def write_csv(results: Sequence[EvalResult], path: str | Path) -> Path:
    """One row per method and level (``keypoints``, ``per_pair``): mean and std of each column."""
    path = Path(path)
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(
            ["method", "level", *[f"{c}_{s}" for c in COLUMNS for s in ("mean", "std")], "pairs", "keypoints", "skipped",
             "time_total_s", "time_describe_s"]
        )
        for r in results:
            for level in ("keypoints", "per_pair"):
                values = [f"{r.metrics[level][c][s]:.6g}" for c in COLUMNS for s in ("mean", "std")]
                writer.writerow(
                    [r.method, level, *values, r.metrics["num_pairs"], r.metrics["num_keypoints"], len(r.skipped),
                     f"{r.timing['total']:.3f}", f"{r.timing['describe']:.3f}"]
                )
    return path


def plot_pck(results: Sequence[EvalResult], path: str | Path, title: str | None = None) -> Path:
    """PNG of PCK@k against k = 1..50 pixels, one line per method (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for r in results:
        ax.plot(AUC_THRESHOLDS, r.metrics["pck_curve"], label=f"{r.method} (AUC {format_number(r.metrics['keypoints']['auc']['mean'])})")
    ax.set_xlabel("threshold k [pixels]")
    ax.set_ylabel("PCK@k")
    ax.set_xlim(1, AUC_THRESHOLDS[-1])
    ax.set_ylim(0, 1)
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def unique_names(names: Sequence[str]) -> list[str]:
    """``names`` with repeats made unique by suffixes: ``["ccl", "ccl", "iv"]`` -> ``["ccl",
    "ccl-2", "iv"]`` (a suffix that is another given name is skipped: ``["a", "a", "a-2"]`` ->
    ``["a", "a-3", "a-2"]``)."""
    given = set(names)
    seen: set[str] = set()
    out = []
    for name in names:
        label, k = name, 1
        while label in seen or (label != name and label in given):
            k += 1
            label = f"{name}-{k}"
        seen.add(label)
        out.append(label)
    return out


def with_unique_names(results: Sequence[EvalResult]) -> list[EvalResult]:
    """The results, renamed with :func:`unique_names` where two share a method name."""
    import dataclasses

    names = unique_names([r.method for r in results])
    return [r if r.method == n else dataclasses.replace(r, method=n) for r, n in zip(results, names)]


def write_report(results: Sequence[EvalResult], out_dir: str | Path, title: str = "Keypoint matching",
                 extra: dict | None = None, failed: dict | None = None) -> dict[str, Path]:
    """Write ``results.json``, ``results.csv``, ``results.md`` and ``pck.png`` into ``out_dir``.

    Rows are named by ``EvalResult.method``, made unique with :func:`unique_names`."""
    results = with_unique_names(results)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": write_json(results, out / FILES["json"], extra),
        "csv": write_csv(results, out / FILES["csv"]),
        "markdown": out / FILES["markdown"],
        "plot": plot_pck(results, out / FILES["plot"], title),
    }
    paths["markdown"].write_text(markdown_report(results, title, failed))
    return paths


def rich_table(results: Sequence[EvalResult], title: str = "Keypoint matching"):
    """The comparison table as a ``rich.table.Table`` for the terminal."""
    from rich.table import Table

    results = with_unique_names(results)
    table = Table(title=title)
    table.add_column("Method")
    for header in HEADERS:
        table.add_column(header, justify="right")
    for row in table_rows(results):
        table.add_row(*row)
    return table


DEFINITIONS = {
    "pck@k": "fraction of keypoints whose predicted location is within k pixels (original target image) of the truth",
    "auc": "mean of PCK@k over the integer thresholds k = 1..50; std over keypoints of mean_k [e_i <= k]",
    "norm_error": "pixel error divided by the target image diagonal",
    "std": "population standard deviation over keypoints (level 'keypoints') or over pair means ('per_pair')",
}


def _finite(value):
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _json_default(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return str(value)
