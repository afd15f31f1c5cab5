"""Cost of the losses next to the backbone, at the paper's settings (batch 4, N=500, D=64).

Prints, per backbone and resolution, the median time of
  * backbone: forward + backward of the descriptor network over the stacked [A, A^, B] batch;
  * loss: forward + backward of each loss on those stride-8 descriptor maps (all N points);
and the ratio loss / backbone. Ratios, not absolute times, are what to compare on a noisy machine.

    python benchmarks/loss_speed.py                       # efficientnet_lite0, 240x320 and 480x640
    python benchmarks/loss_speed.py --backbones resnet50 efficientnet_lite0 --sizes 240x320
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from cyclecorr.losses import create_loss
from cyclecorr.models import create_model


def median_time(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backbones", nargs="+", default=["efficientnet_lite0"])
    p.add_argument("--sizes", nargs="+", default=["240x320", "480x640"])
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--points", type=int, default=500)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args()
    device = torch.device(args.device)
    print(f"device={device} batch={args.batch} N={args.points} D=64 torch threads={torch.get_num_threads()}")
    print(f"{'backbone':<20} {'size':>9} {'backbone s':>10} " + " ".join(f"{n:>16}" for n in ["identical", "cycle", "cycle+identical"]))
    for name in args.backbones:
        model = create_model(name, pretrained=False).to(device).train()
        for size in args.sizes:
            h, w = (int(v) for v in size.split("x"))
            images = torch.rand(3 * args.batch, 3, h, w, device=device)

            def backbone_step():
                model.zero_grad(set_to_none=True)
                model(images).sum().backward()

            t_backbone = median_time(backbone_step, args.repeats)
            with torch.no_grad():
                desc = model(images)
            b = args.batch
            points = torch.rand(b, args.points, 2, device=device) * torch.tensor([w - 1.0, h - 1.0], device=device)
            ratios = []
            for loss_name in ["identical", "cycle", "cycle+identical"]:
                loss = create_loss(loss_name, stride=model.stride)
                leaf = desc.detach().clone().requires_grad_(True)
                data = {
                    "desc_a": leaf[:b], "desc_ahat": leaf[b : 2 * b], "desc_b": leaf[2 * b :],
                    "points_a": points, "points_ahat": points.flip(1),
                    "valid": torch.ones(b, args.points, dtype=torch.bool, device=device),
                }

                def loss_step():
                    leaf.grad = None
                    loss(data).loss.backward()

                t_loss = median_time(loss_step, args.repeats * 3)
                ratios.append(f"{t_loss:7.4f}s {t_loss / t_backbone:6.1%}")
            print(f"{name:<20} {size:>9} {t_backbone:>9.3f}s " + " ".join(f"{r:>16}" for r in ratios))


if __name__ == "__main__":
    main()
