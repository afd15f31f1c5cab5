"""``run_demo``: the five stages in order, each timed (pipeline, then report)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from cyclecorr.demo.conf import default_conf
from cyclecorr.demo.pipeline import (
    Timer,
    evaluate_methods,
    load_benchmark,
    prepare_out,
    run_record,
    simulate,
    train_model,
    training_conf,
)
from cyclecorr.demo.report import (
    TITLE,
    validation_lines,
    write_configs,
    write_evaluation,
    write_heatmaps,
    write_report,
    write_summary,
)
from cyclecorr.utils import merge_conf

if TYPE_CHECKING:
    from rich.console import Console


def run_demo(conf: dict[str, Any] | None = None, console: Console | None = None) -> Path:
    """Run the demo as configured (``default_conf`` merged with ``conf``); returns ``report.md``'s path."""
    from rich.console import Console

    conf = merge_conf(default_conf, conf)
    if console is None:
        console = Console()
        if not console.is_terminal:  # pipes and logs: do not squeeze the table to 80 columns
            console = Console(width=160)
    out = Path(conf["out"])
    prepare_out(out)
    timer = Timer()
    t = conf["train"]

    console.rule("[bold]1/5 data: simulator")
    with timer.stage("data (simulator)"):
        data = simulate(conf, console)

    console.rule(f"[bold]2/5 identical-view training ({t['steps_identical']} steps)")
    iv_conf = training_conf(conf, "identical", data["train"], out / "models" / "identical", None)
    with timer.stage("identical-view training"):
        iv = train_model(conf, iv_conf, "identical view", console)

    console.rule(f"[bold]3/5 CCL training from it ({t['steps_cycle']} steps)")
    ccl_conf = training_conf(conf, "cycle", data["train"], out / "models" / "ccl", iv)
    with timer.stage("CCL training"):
        ccl = train_model(conf, ccl_conf, "CCL", console)

    console.rule("[bold]4/5 evaluation: cross-scene keypoint matching")
    runs = {"identical view": run_record(iv.parent, t["steps_identical"]), "CCL": run_record(ccl.parent, t["steps_cycle"])}
    models = {f"identical-view (kept of {t['steps_identical']} steps)": iv,
              f"CCL (kept of +{t['steps_cycle']} steps)": ccl}
    # the rows of the validation table: the start (PCA head), and each run's last model
    extra = {"start (untrained, PCA head)": runs["identical view"]["start_model"],
             "identical-view, last step": iv.parent / "last.safetensors",
             "CCL, last step": ccl.parent / "last.safetensors"}
    with timer.stage("evaluation"):
        dataset = load_benchmark(conf, data["bench"])
        console.print(f"  {dataset!r}")
        results = evaluate_methods(conf, dataset, models, console)
        others = evaluate_methods(conf, dataset, {k: v for k, v in extra.items() if v is not None}, console,
                                  baseline=False)

    console.rule("[bold]5/5 report")
    with timer.stage("report (heatmaps, files)"):
        write_evaluation(conf, out, results)
        heat = write_heatmaps(conf, out, data["bench"], dataset, models)
        configs = write_configs(out, conf, iv_conf, ccl_conf)
    report = write_report(conf, out, data, dataset, results, heat, timer, configs, validation_lines(runs, results, others))
    write_summary(out, report, conf, timer, data, results + others, heat, runs)
    from cyclecorr.eval.report import rich_table

    console.print(rich_table(results, TITLE))
    total = timer.total()
    console.print(f"demo finished in {total['wall_s']:.0f} s ({total['cpu_s']:.0f} s CPU); report: {report}")
    return report
