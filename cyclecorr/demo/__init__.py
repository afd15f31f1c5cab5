"""The main job on an embedded default: simulate, train identical-view then CCL, evaluate, report.

``run_demo(conf)`` runs five stages and returns the path of ``report.md``. The modules follow
the jobs: ``conf`` (``default_conf``, ``TINY``, ``build_conf``, ``DemoError``), ``pipeline``
(stages 1-4: cache keys and folders, simulation, training, evaluation), ``report`` (stage 5:
query points, heatmaps, statistics, the prose, ``report.md`` and the files beside it) and ``run``
(``run_demo``, which calls them in order and times them).

1. **Data.** The simulator's paper mode (``cyclecorr.sim.generate_paper``): unordered RGB frames
   from one fixed top-down camera, the 12 objects shuffled every frame (true masks beside them, for
   tests only), and a COCO-keypoint test set of other scenes (one image each). Cached under
   ``cache`` in a folder named by its settings and a hash of them, so a changed setting regenerates
   and a second run reuses it. A folder counts as complete only with its ``complete.json`` marker
   (written last, after an atomic rename from a ``.partial`` folder); one without it is removed and
   rendered again. The **recipe** is then chosen as ``cyclecorr train`` chooses it
   (``cyclecorr.train.recipe.detect_recipe``): a fixed camera gives masks computed from the frames
   (into the cache folder) and the ``fixed-camera`` preset under the demo's own settings.
2. **Identical-view training** (``cyclecorr.train``, ``cpu`` + recipe presets, fewer steps, smaller
   images), validated on labelled scenes (or, with ``sim.val_scenes=0``, by ``cycle_fg``); it
   writes the best model, the start included.
3. **CCL + IV training** (``cycle+identical``) from the model IV wrote (weights only, fresh
   optimizer) with the paper's loss settings (q = 0.35, variance scaling 1/(1+X), tau = 0.03).
4. **Evaluation** (``cyclecorr.eval``) on the test set's cross-scene pairs: the ImageNet features,
   the untrained start (PCA head), and each run's written model and last step.
5. **Report**: ``report.md`` (table, paired intervals, what each run selected and why, plot,
   heatmaps, timings), ``pck.png``, ``heatmap-*.png``, ``configs/*.yaml``, ``eval/results.*``,
   ``demo.json``.

Output folder layout (``conf["out"]``)::

    report.md  pck.png  heatmap-<model>-<k>.png  demo.json
    configs/demo.yaml  configs/identical.yaml  configs/ccl.yaml
    eval/results.{json,csv,md} eval/pck.png
    models/identical/  models/ccl/          training runs (model.safetensors, last.safetensors, validation/, logs)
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
