"""Nearest-neighbour search modes of ``cyclecorr.eval``: time and agreement.

Evaluates methods on HPatches sequences once per search mode (``coarse_to_fine``, ``implicit``,
``explicit``: see ``cyclecorr/eval/matching.py``), prints the time of each part and checks that
the modes predict the same points (up to floating-point ties).

    python benchmarks/search_speed.py                                   # ~2-4 min on 2 CPU cores
    python benchmarks/search_speed.py --methods imagenet-efficientnet_lite0 --resize 640
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
HPATCHES = ROOT.parent / "shared" / "data" / "hpatches"


def checkpoint(work: Path) -> str:
    """A D = 64 cyclecorr checkpoint (ImageNet backbone, random head): the cost of a trained model."""
    import torch

    from cyclecorr.models import create_model, save_model

    torch.manual_seed(0)
    path = work / "lite0-d64.safetensors"
    save_model(create_model("efficientnet_lite0", pretrained=True), path)
    return str(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=HPATCHES)
    p.add_argument("--sequences", default=None, help="comma separated (default: all in --data)")
    p.add_argument("--methods", nargs="+", default=["checkpoint", "imagenet-efficientnet_lite0"],
                   help="'checkpoint' = a D=64 Lite0 checkpoint; or any cyclecorr.eval method name")
    p.add_argument("--searches", nargs="+", default=["coarse_to_fine", "implicit", "explicit"])
    p.add_argument("--resize", type=int, default=480)
    p.add_argument("--max-pairs", type=int, default=10)
    a = p.parse_args(argv)
    if not a.data.is_dir():
        print(f"no HPatches data at {a.data}", file=sys.stderr)
        return 2
    from cyclecorr.eval import create_method, evaluate, load_dataset

    kwargs = {"sequences": a.sequences} if a.sequences else {}
    dataset = load_dataset("hpatches", a.data, max_pairs=a.max_pairs, **kwargs)
    points = sum(len(pair.points_source) for pair in dataset.pairs)
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {len(dataset.pairs)} pairs, {points} points, "
          f"long side {a.resize}; load {os.getloadavg()[0]:.1f}")
    print("| method | search | total [s] | describe (forward) | normalize + tables | match | outside forward "
          "| same errors as explicit / implicit | mean error [px] |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.methods:
            method = create_method(checkpoint(Path(tmp)) if name == "checkpoint" else name)
            label = "checkpoint, D = 64 (Lite0)" if name == "checkpoint" else name
            results = {s: evaluate(method, dataset, progress=False, resize=a.resize, search=s) for s in a.searches}
            for search, r in results.items():
                t = r.timing
                errors = np.concatenate(r.errors)
                same = [f"{np.mean(np.isclose(errors, np.concatenate(results[k].errors), atol=1e-6)):.4f}"
                        if k in results else "-" for k in ("explicit", "implicit")]
                print(f"| {label} | {search} | {t['total']:.2f} | {t['describe']:.2f} | {t['normalize']:.2f} | "
                      f"{t['match']:.2f} | {1 - t['describe'] / t['total']:.0%} | {' / '.join(same)} | "
                      f"{errors.mean():.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
