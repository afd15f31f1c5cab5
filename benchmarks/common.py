"""What the benchmark scripts share: where things are, their sections of benchmarks/README.md, the
cross-scene test set, one training run reused by its settings key, clocks and paired intervals.

Each script keeps only what is its own (its data, its rows, its tables). Keys of settings and the
rules for reusing finished work are in ``reuse.py``; this module uses them.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import shutil
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
from reuse import claim, keyed_conf, matching_record, set_aside, settings_changes

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("CYCLECORR_DATA", ROOT.parent / "shared" / "data"))
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "benchmarks" / "README.md"

log = logging.getLogger("benchmarks.common")


# -- README sections ------------------------------------------------------------------------------
def replace_between(text: str, begin: str, end: str, body: str) -> str:
    """``text`` with what lies between the markers ``begin`` and ``end`` replaced by ``body`` (the
    markers stay); both markers and ``body`` appended at the end when ``text`` lacks them."""
    block = f"{begin}\n{body.strip(chr(10))}\n{end}"
    if begin in text and end in text.split(begin, 1)[1]:
        head, rest = text.split(begin, 1)
        return head + block + rest.split(end, 1)[1]
    return text.rstrip("\n") + "\n\n" + block + "\n"


def update_readme(begin: str, end: str, body: str, readme: Path = README) -> None:
    """Write ``body`` between the markers of ``readme`` (re-read right before the edit: other
    scripts write other sections of the same file)."""
    readme = Path(readme)
    text = readme.read_text() if readme.exists() else ""
    readme.write_text(replace_between(text, begin, end, body))


# -- test sets ----------------------------------------------------------------------------------
def cross_scene_test(path: Path, max_pairs: int | None, seed: int = 0):
    """The COCO keypoint set at ``path`` restricted to pairs whose two images come from different
    scenes (the file says each image's ``scene_id``), then a seeded sample of ``max_pairs``."""
    from cyclecorr.eval.datasets import load_dataset

    data = load_dataset("coco", path)
    data.cross_scene()
    data.limit_pairs(max_pairs, seed)
    return data


# -- time -----------------------------------------------------------------------------------------
def cpu_seconds() -> float:
    """CPU time of this process and its finished children (user + system, all threads)."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


class Clock:
    """Wall and CPU seconds since it was made: ``clock()`` -> ``{"wall_s": ..., "cpu_s": ...}``."""

    def __init__(self) -> None:
        self.wall0, self.cpu0 = time.perf_counter(), cpu_seconds()

    def __call__(self) -> dict[str, float]:
        return {"wall_s": round(time.perf_counter() - self.wall0, 1), "cpu_s": round(cpu_seconds() - self.cpu0, 1)}


# -- training -------------------------------------------------------------------------------------
def train_keyed(conf: dict[str, Any], key: str, *, label: str = "", dataset=None, keep_checkpoints: bool = True,
                keep_steps: Iterable[int] = (), describe: Callable[[Path], dict[str, Any]] | None = None,
                ) -> dict[str, Any]:
    """Train the run ``conf`` describes (its folder: ``conf["out"]``) unless it is done with the
    settings ``key``; returns its record (``done.json``: key, label, steps, model, summary, wall and
    CPU seconds, and what ``describe(run_dir)`` adds).

    A folder of other settings is set aside (``reuse.claim``); one of the same settings that trained
    fewer steps continues from its newest checkpoint (a longer run, a killed one), one that trained
    more is set aside (its kept weights hold no optimizer state). ``keep_steps``: the weights at those
    steps are kept in ``kept/step=N.safetensors``. ``keep_checkpoints=False`` deletes the training
    checkpoints afterwards (weights + AdamW state are large; such a run cannot be continued)."""
    from cyclecorr.train.callbacks import KeepModelsAt
    from cyclecorr.train.run import resolve_resume, train

    run_dir = Path(conf["out"])
    steps = int(conf["trainer"]["max_steps"])
    done = matching_record(run_dir / "done.json", key)
    if done is not None and done.get("steps") == steps and Path(done.get("model", run_dir / "model.safetensors")).exists():
        return done
    if done is not None and done.get("steps", steps) > steps:
        set_aside(run_dir, f"trained for {done['steps']} steps, {steps} asked")
    claim(run_dir, key, changes=_changes(run_dir, conf))  # another key (or none): set aside; then this key
    if resolve_resume(run_dir, "auto")[1] > steps:  # killed in a longer run of the same settings
        set_aside(run_dir, f"has checkpoints past the {steps} steps asked")
        claim(run_dir, key)
    (run_dir / "done.json").unlink(missing_ok=True)
    clock = Clock()
    if steps == 0 or resolve_resume(run_dir, "auto")[1] < steps:  # else: killed after its last checkpoint
        keep = KeepModelsAt([s for s in keep_steps if 0 < s <= steps], run_dir / "kept")
        train(conf, resume="auto", dataset=dataset, extra_callbacks=[keep])
    if not keep_checkpoints:
        for ckpt in (run_dir / "checkpoints").glob("*.ckpt"):
            ckpt.unlink()
    if steps == 0:  # the start: validation writes only model.safetensors
        shutil.copyfile(run_dir / "model.safetensors", run_dir / "last.safetensors")
    summary_file = run_dir / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    record = {"key": key, "label": label, "steps": steps, "model": str(run_dir / "model.safetensors"),
              "summary": summary, **clock(), **(describe(run_dir) if describe else {})}
    (run_dir / "done.json").write_text(json.dumps(record, indent=1, default=str))
    log.info("%s: %d steps in %.0f s wall / %.0f s CPU", run_dir.name, steps, record["wall_s"], record["cpu_s"])
    return record


def _changes(run_dir: Path, conf: dict[str, Any]) -> str:
    """How ``conf`` differs from the configuration the run in ``run_dir`` was trained with (its
    ``config.yaml``), as keys see them; ``""`` when there is none to compare."""
    import yaml

    try:
        old = yaml.safe_load((run_dir / "config.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return ""
    if not isinstance(old, dict):
        return ""
    return settings_changes(keyed_conf({k: v for k, v in old.items() if k != "out"}),
                            keyed_conf({k: v for k, v in conf.items() if k != "out"}))


# -- paired intervals -----------------------------------------------------------------------------
def paired(x: list[float], y: list[float]) -> tuple[float, float]:
    """Mean and 95% half-width of the per-keypoint difference ``x - y`` (same keypoints, normal
    interval)."""
    d = np.asarray(x) - np.asarray(y)
    return float(d.mean()), float(1.96 * d.std(ddof=1) / np.sqrt(len(d)))


def seed_interval(values: list[float]) -> tuple[float, float]:
    """Mean and 95% t half-width over seeds (nan for one seed)."""
    from scipy.stats import t

    v = np.asarray(values, dtype=np.float64)
    if len(v) < 2:
        return float(v.mean()), float("nan")
    return float(v.mean()), float(t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))


def verdict(mean: float, half: float) -> str:
    """``+0.012 ± 0.010 (better)``: better or worse only when the interval excludes zero, else
    "not distinguishable"; the mean alone when there is no interval."""
    if not np.isfinite(half):
        return f"{mean:+.3f}"
    word = ("better" if mean > 0 else "worse") if abs(mean) > half else "not distinguishable"
    return f"{mean:+.3f} ± {half:.3f} ({word})"
