"""CPU throughput of one training step under settings that might make it faster.

The real step of ``cyclecorr train`` (``DescriptorTrainer.training_step``: colour jitter,
``PairAugmentation``, point sampling, one forward over ``[A, A^, B]``, the cycle loss), then
backward and the module's AdamW, at the ``cpu`` preset's settings (EfficientNet-Lite0, batch 4,
N = 500), on the same batches for every variant, from the same initial weights. Prints, per
variant, the median step time, the speed-up over fp32, the relative difference of the first
step's loss from fp32's (same weights, same batch: the numerical difference alone) and of the mean
loss over the steps (training diverges chaotically after a few updates even between thread
counts, so step-by-step losses are not comparable).

    python benchmarks/throughput.py                    # 240x320, all variants (~5 min on 2 idle cores)
    python benchmarks/throughput.py --variants fp32 bf16 --steps 6
    python benchmarks/throughput.py --variants channels_last --loss identical --threads 1
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VARIANTS = ("fp32", "channels_last", "bf16", "bf16+channels_last", "threads1", "compile")


def batches(size: tuple[int, int], batch: int, count: int) -> list[dict[str, torch.Tensor]]:
    """``count`` batches of real photos (scikit-image's), cropped to ``size``."""
    from skimage import data as skdata

    from cyclecorr.data.images import apply_resize, plan_resize, to_tensor

    photos = [getattr(skdata, n)() for n in ("astronaut", "coffee", "chelsea", "rocket", "camera")]
    photos = [np.stack([p] * 3, -1) if p.ndim == 2 else p[..., :3] for p in photos]
    rng = np.random.default_rng(0)
    out = []
    for _ in range(count):
        pick = rng.choice(len(photos), size=(batch, 2))
        ims = [[to_tensor(apply_resize(photos[i], plan_resize(photos[i].shape[:2], size, "random_crop", rng)))
                for i in row] for row in pick]
        out.append({"image_a": torch.stack([a for a, _ in ims]), "image_b": torch.stack([b for _, b in ims])})
    return out


def run_variant(name: str, module0, data: list, warmup: int) -> tuple[list[float], list[float]]:
    module = copy.deepcopy(module0)
    threads = torch.get_num_threads()
    if name == "threads1":
        torch.set_num_threads(1)
    if "channels_last" in name:
        module.model.to(memory_format=torch.channels_last)
    if name == "compile":
        module.model = torch.compile(module.model)
    optimizer = module.configure_optimizers()
    autocast = torch.autocast("cpu", dtype=torch.bfloat16) if name.startswith("bf16") else None
    times, losses = [], []
    try:
        for k, batch in enumerate(data):
            start = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            if autocast is not None:
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    loss = module.training_step(batch, k)
            else:
                loss = module.training_step(batch, k)
            loss.backward()
            optimizer.step()
            elapsed = time.perf_counter() - start
            if k >= warmup:
                times.append(elapsed)
            losses.append(float(loss.detach()))
    finally:
        torch.set_num_threads(threads)
    return times, losses


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="240x320")
    p.add_argument("--steps", type=int, default=20, help="steps per variant (the first --warmup are not timed)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--loss", default="cycle", help="training loss of the timed step (cycle, identical, ...)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    a = p.parse_args(argv)
    warnings.filterwarnings("ignore")
    import logging

    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    from cyclecorr.train.config import build_config
    from cyclecorr.train.module import DescriptorTrainer

    if a.threads:
        torch.set_num_threads(a.threads)
    h, w = (int(v) for v in a.size.split("x"))
    conf = build_config("cpu", [{"data": {"size": [h, w]}, "sampling": {"num_points": 500},
                                 "loss": {"name": a.loss}}])
    torch.manual_seed(0)
    module0 = DescriptorTrainer(conf)
    module0.train()
    data = batches((h, w), int(conf["trainer"]["batch_size"]), a.steps)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}; {a.size}, batch {conf['trainer']['batch_size']}, N 500, "
          f"{conf['model']['backbone']}, {a.loss} loss")
    print("| variant | median step [s] | speed-up vs fp32 | first loss vs fp32 | mean loss vs fp32 | load |")
    print("|---|---|---|---|---|---|")
    base_time, base_losses = None, None
    for name in a.variants:
        try:
            times, losses = run_variant(name, module0, data, a.warmup)
        except Exception as err:  # a variant that does not run here is a row, not a crash
            print(f"| {name} | failed: {type(err).__name__}: {str(err).splitlines()[0][:80]} | | | |")
            continue
        median = statistics.median(times)
        if name == "fp32":
            base_time, base_losses = median, losses
        first = abs(losses[0] - base_losses[0]) / abs(base_losses[0]) if base_losses else float("nan")
        mean = (abs(np.mean(losses) - np.mean(base_losses)) / abs(np.mean(base_losses))
                if base_losses else float("nan"))
        speed = base_time / median if base_time else float("nan")
        print(f"| {name} | {median:.2f} | {speed:.2f}x | {first:+.2e} | {mean:+.3f} | {os.getloadavg()[0]:.1f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
