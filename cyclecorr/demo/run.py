"""``run_demo``: the stages in order, each timed (pipeline, then report)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cyclecorr.conf import merge_conf
from cyclecorr.demo.conf import default_conf
from cyclecorr.demo.pipeline import (
    Timer,
    choose_recipe,
    evaluate_methods,
    load_benchmark,
    prepare_out,
    recipe_record,
    run_record,
    simulate,
    train_with_progress,
    training_conf,
)
from cyclecorr.demo.report import (
    TITLE,
    ccl_name,
    model_rows,
    same_weights,
    validation_lines,
    write_configs,
    write_evaluation,
    write_heatmaps,
    write_report,
    write_summary,
)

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
    train_conf = conf["train"]
    ccl = ccl_name(train_conf["ccl_loss"])

    console.rule("[bold]1/6 data: simulator, paper mode (fixed top-down camera)")
    with timer.stage("data (simulator)"):
        data = simulate(conf, console)
    with timer.stage("recipe (camera test, masks)"):
        recipe = choose_recipe(conf, data, console)

    console.rule(f"[bold]2/6 identical-view training ({train_conf['steps_identical']} steps)")
    iv_conf = training_conf(conf, "identical", data["train"], out / "models" / "identical", None, recipe,
                            data["val"])
    with timer.stage("identical-view training"):
        iv = train_with_progress(conf, iv_conf, "identical view", console)
    runs = {"IV": run_record(iv.parent, train_conf["steps_identical"])}
    console.print(f"  IV: {runs['IV']['summary']['sentence']}")

    console.rule(f"[bold]3/6 {ccl} training from IV's written model ({train_conf['steps_cycle']} steps)")
    ccl_conf = training_conf(conf, train_conf["ccl_loss"], data["train"], out / "models" / "ccl", iv, recipe, data["val"])
    with timer.stage("CCL training"):
        ccl_path = train_with_progress(conf, ccl_conf, ccl, console)
    runs[ccl] = run_record(ccl_path.parent, train_conf["steps_cycle"], start_from="IV")
    console.print(f"  {ccl}: {runs[ccl]['summary']['sentence']}")
    confs = {"identical-view training": ("identical", iv_conf), "CCL training": ("ccl", ccl_conf)}

    # the README's fixed-camera step: collage-supervised from IV on crops cut out by the recipe's masks
    if train_conf["steps_collage"] and recipe is not None and recipe.masks:
        console.rule(f"[bold]4/6 collage training from IV's written model ({train_conf['steps_collage']} steps)")
        collage_conf = training_conf(conf, "distributional", data["train"], out / "models" / "collage", iv, recipe,
                                     data["val"] if train_conf["collage_validation"] else None, kind="collage")
        with timer.stage("collage training"):
            collage_path = train_with_progress(conf, collage_conf, "collage", console)
        runs["collage"] = run_record(collage_path.parent, train_conf["steps_collage"], start_from="IV")
        console.print(f"  collage: {runs['collage']['summary']['sentence']}")
        confs["collage training"] = ("collage", collage_conf)
    else:
        console.rule("[bold]4/6 collage training: skipped")
        console.print("  no collage run: " + ("train.steps_collage is 0" if not train_conf["steps_collage"] else
                                              "it needs the recipe's foreground masks (a fixed camera)"))

    console.rule("[bold]5/6 evaluation: the test set's cross-scene keypoint pairs")
    rows = model_rows(runs)  # the start (what --steps 0 writes), then each run's written and last model
    same = same_weights(runs, rows)  # a written model that is its run's start: evaluated once
    with timer.stage("evaluation"):
        dataset = load_benchmark(conf, data["bench"])
        console.print(f"  {dataset!r}")
        unique = {label: path for label, (_, path) in rows.items() if label not in same}
        evaluated = {r.method: r for r in evaluate_methods(conf, dataset, unique, console)}
        for label, twin in same.items():
            console.print(f"  {label}: the weights of {twin} (validation kept its start), not evaluated twice")
        results = [evaluated[label] if label in evaluated else replace(evaluated[same[label]], method=label)
                   for label in [conf["eval"]["baseline"], *rows]]

    console.rule("[bold]6/6 report")
    written = {label: path for label, (role, path) in rows.items() if role.endswith("written")}
    with timer.stage("report (heatmaps, files)"):
        write_evaluation(conf, out, results)
        heat = write_heatmaps(conf, out, data["bench"], dataset, written)
        configs = write_configs(out, conf, confs)
    roles = {"baseline": conf["eval"]["baseline"], **{role: label for label, (role, _) in rows.items()}}
    recipe_info = recipe_record(conf, recipe)
    report = write_report(conf, out, data, dataset, results, heat, timer, configs,
                          validation_lines(runs, results, roles, conf["sim"]["val_scenes"]), roles=roles, recipe=recipe_info, runs=runs)
    write_summary(out, report, conf, timer, data, results, heat, runs, recipe=recipe_info, roles=roles)
    from cyclecorr.eval.report import rich_table

    console.print(rich_table(results, TITLE))
    total = timer.total()
    console.print(f"demo finished in {total['wall_s']:.0f} s ({total['cpu_s']:.0f} s CPU); report: {report}")
    return report
