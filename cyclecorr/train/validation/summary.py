"""What a run wrote, in words and in ``summary.json``: the one sentence, the one writer of the
summary, the summary of a run without validation."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from cyclecorr.files import atomic_write_text


def summary_sentence(score: str, start: float | None, best: float, best_step: int, last: float, last_step: int,
                     confidence: float = 0.0) -> str:
    """One sentence a user understands about what the run wrote as ``model.safetensors``."""
    fmt = lambda v: "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"  # noqa: E731
    if last_step == 0:
        return f"no training steps: wrote the start (the {score} score {fmt(start)})"
    if score == "start":
        return ("without labels or foreground masks no validation score tells whether training helped "
                f"(docs/validation.md), so the start was kept; the network after step {last_step} is in "
                "last.safetensors (--val-keypoints selects by labelled keypoints)")
    if best_step == 0:
        tail = "" if last_step == 0 else f" (last: {fmt(last)} at step {last_step}, in last.safetensors)"
        noise = f" beyond its {confidence:.0%} interval" if confidence > 0 else ""
        return f"training did not improve on the start by the {score} score ({fmt(start)}){noise}{tail}; wrote the start"
    tail = "" if best_step == last_step else f" (last: {fmt(last)} at step {last_step}, in last.safetensors)"
    return f"training improved the {score} score from {fmt(start)} to {fmt(best)} at step {best_step}{tail}; wrote that model"


def write_summary(out: Path, summary: dict[str, Any]) -> None:
    """``out/summary.json``, atomically: the one writer of a run's summary (a validated run's
    :meth:`Validation.make_summary`, else :func:`unvalidated_summary`)."""
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))


def unvalidated_summary(out: Path, steps: int) -> dict[str, Any]:
    """The summary of a run without validation: no score, the last model written."""
    return {"score": None, "written": "last", "model": str(out / "model.safetensors"), "steps": int(steps),
            "sentence": f"no validation (nothing held out: validation.fraction 0, a set too small to split or "
                        f"not an unordered set, and no --val / --val-keypoints); wrote the last model (step {steps})"}
