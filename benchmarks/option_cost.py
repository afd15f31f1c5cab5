"""CPU cost per training step of the options beyond the paper (docs/training.md, "Beyond the paper").

The real step (``DescriptorTrainer.training_step``, backward, the module's AdamW, and for the
teacher its update after the optimizer step) at the ``cpu`` preset's settings (EfficientNet-Lite0,
channels-last, batch 4, N = 500, cycle loss), on the same batches for every variant. The variants
take their steps in turn (plain, anchor, teacher, ..., plain, anchor, ...), so a machine whose
load changes during the run slows them alike. Prints the median step time and its ratio to the
plain step's, and the one-time cost of retrieval pairing's neighbour lists per training image.

    python benchmarks/option_cost.py                   # 240x320, 8 timed steps per variant
    python benchmarks/option_cost.py --steps 4 --size 120x160
    python benchmarks/option_cost.py --threads 1       # on a machine shared with other jobs
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

# name -> configuration overrides
VARIANTS: dict[str, dict] = {
    "plain": {},
    "anchor": {"anchor": {"weight": 1.0}},
    "teacher": {"teacher": {"ema": 0.99}},
    "teacher, frozen BatchNorm": {"teacher": {"ema": 0.99}, "model": {"freeze_batchnorm": True}},
    "plain, frozen BatchNorm": {"model": {"freeze_batchnorm": True}},
    "anchor + teacher": {"anchor": {"weight": 1.0}, "teacher": {"ema": 0.99}},
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="240x320")
    p.add_argument("--steps", type=int, default=8, help="timed steps per variant (after --warmup)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads (0: torch's default); 1 is steadier where other jobs share the cores")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    warnings.filterwarnings("ignore")
    import logging

    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    from throughput import batches

    from cyclecorr.train.config import build_config
    from cyclecorr.train.module import DescriptorTrainer
    from cyclecorr.train.pairing import global_descriptors

    h, w = (int(v) for v in a.size.split("x"))
    base = {"data": {"size": [h, w]}, "sampling": {"num_points": 500}, "loss": {"name": "cycle"}}
    modules, optimizers = {}, {}
    for name, over in VARIANTS.items():
        conf = build_config("cpu", [base, copy.deepcopy(over)])
        torch.manual_seed(0)
        modules[name] = DescriptorTrainer(conf).train()
        optimizers[name] = modules[name].configure_optimizers()
    data = batches((h, w), 4, a.warmup + a.steps)
    times: dict[str, list[float]] = {name: [] for name in VARIANTS}
    load_start = os.getloadavg()[0]
    for k, batch in enumerate(data):
        for name, module in modules.items():
            optimizer = optimizers[name]
            start = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            loss = module.training_step(batch, k)
            loss.backward()
            module.optimizer_step(0, k, optimizer, None)  # steps AdamW, then moves the teacher
            if k >= a.warmup:
                times[name].append(time.perf_counter() - start)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, load "
          f"{load_start:.1f} -> {os.getloadavg()[0]:.1f}; {a.size}, batch 4, N 500, efficientnet_lite0, "
          f"channels-last, cycle loss, {a.steps} timed steps per variant")
    print("| variant | median step [s] | vs plain |")
    print("|---|---|---|")
    plain = statistics.median(times["plain"])
    frozen_plain = statistics.median(times["plain, frozen BatchNorm"])
    for name, values in times.items():
        median = statistics.median(values)
        reference = frozen_plain if "frozen" in name else plain
        print(f"| {name} | {median:.2f} | {median / reference:.2f}x |")

    # retrieval pairing: the start network describes every training image once, before step 0
    from PIL import Image
    from skimage import data as skdata

    with tempfile.TemporaryDirectory() as folder:
        paths = []
        for k, n in enumerate(("astronaut", "coffee", "chelsea", "rocket") * 4):
            path = Path(folder) / f"{k}.png"
            Image.fromarray(getattr(skdata, n)()).save(path)
            paths.append(path)
        model = modules["plain"].model
        start = time.perf_counter()
        global_descriptors(model, paths, (h, w))
        per_image = (time.perf_counter() - start) / len(paths)
    print(f"retrieval pairing, once before training: {per_image * 1000:.0f} ms per training image "
          f"(loading included); per step: nothing")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
