"""The main job on an embedded default: simulate, train identical-view then CCL, evaluate, report.

``run_demo(conf)`` runs five stages and returns the path of ``report.md``. The modules follow
the jobs: ``conf`` (``default_conf``, ``TINY``, ``build_conf``, ``DemoError``), ``pipeline``
(stages 1-4: cache keys and folders, simulation, training, evaluation), ``report`` (stage 5:
query points, heatmaps, statistics, the prose, ``report.md`` and the files beside it) and ``run``
(``run_demo``, which calls them in order and times them).

1. **Data.** The tabletop simulator (``cyclecorr.sim``) renders an unordered-RGB training set
   (one camera, objects re-arranged every frame) and a keypoint benchmark (many scenes, COCO
   keypoints). Both are cached under ``cache`` in folders named by their settings and a hash of
   them, so a changed setting regenerates and a second run reuses them. A folder counts as
   complete only with its ``complete.json`` marker (written last, after an atomic rename from a
   ``.partial`` folder); one without it is removed and rendered again.
2. **Identical-view training** (``cyclecorr.train``, ``cpu`` preset, fewer steps, smaller images).
3. **CCL training** from the identical-view weights (weights only, fresh optimizer) with the paper's
   loss settings (q = 0.35, variance scaling 1/(1+X), tau = 0.03).
4. **Evaluation** (``cyclecorr.eval``) of the untrained ImageNet features, the identical-view model
   and the CCL model on cross-scene pairs of the benchmark (object-pose and background changes).
5. **Report**: ``report.md`` (table, plot, heatmaps, statement of what the numbers show, timings),
   ``pck.png``, ``heatmap-*.png``, ``configs/*.yaml``, ``eval/results.*``, ``demo.json``.

Output folder layout (``conf["out"]``)::

    report.md  pck.png  heatmap-<model>-<k>.png  demo.json
    configs/demo.yaml  configs/identical.yaml  configs/ccl.yaml
    eval/results.{json,csv,md} eval/pck.png
    models/identical/  models/ccl/          training runs (model.safetensors, logs, checkpoints)
"""

from cyclecorr.demo.conf import TINY, DemoError, build_conf, default_conf, tiny_conf
from cyclecorr.demo.pipeline import (
    CACHE_VERSION,
    MARKER,
    OUT_MARKER,
    PAPER_CCL,
    Timer,
    cache_key,
    cached,
    choose_recipe,
    default_cache,
    prepare_out,
    simulate,
    training_conf,
)
from cyclecorr.demo.report import compare, findings, model_rows, pick_queries, validation_lines, write_report
from cyclecorr.demo.run import run_demo

__all__ = [
    "CACHE_VERSION",
    "MARKER",
    "OUT_MARKER",
    "PAPER_CCL",
    "TINY",
    "DemoError",
    "Timer",
    "build_conf",
    "cache_key",
    "cached",
    "choose_recipe",
    "default_cache",
    "default_conf",
    "compare",
    "findings",
    "model_rows",
    "pick_queries",
    "prepare_out",
    "run_demo",
    "simulate",
    "tiny_conf",
    "training_conf",
    "validation_lines",
    "write_report",
]
