"""The GPU run of ``benchmarks/speed.py`` in one command: ResNet-50 (output stride 8) at 480x640,
16-bit mixed precision, batch 4, N = 500, D = 64 -- training step breakdown, images / s, GPU
memory, evaluation and tracking overheads. About 2-4 minutes on one H100; every measurement has
its own time limit (``--timeout``) so the whole run stays under 8 minutes.

    pip install -e .                       # torch with CUDA, cyclecorr's dependencies
    python benchmarks/gpu_speed.py         # needs CUDA; no internet needed (random ResNet-50 weights)
    python benchmarks/gpu_speed.py --device cpu --quick    # checks the logic on a CPU (tiny sizes)

Options not listed here go to ``speed.py`` unchanged (e.g. ``--backbones resnet50
efficientnet_lite0``, ``--sizes 240x320 480x640``, ``--profile``, ``--json out.json``).
No data is needed: without ``../shared/data`` the photos are scikit-image's (or procedural
textures) and evaluation uses a synthetic homography sequence made from one of them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import speed  # noqa: E402  (benchmarks/speed.py, next to this file)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda")
    p.add_argument("--quick", action="store_true", help="tiny sizes and counts (for checking on a CPU)")
    p.add_argument("--timeout", type=float, default=150.0, help="seconds per measurement (train, eval, track)")
    args, rest = p.parse_known_args(argv)
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            print(
                f"gpu_speed.py: no CUDA device (torch {torch.__version__}, CUDA build {torch.version.cuda}). "
                "Run it on a GPU machine, or check the logic here with --device cpu --quick.",
                file=sys.stderr,
            )
            return 2
    defaults = ["--backbones", "resnet50", "--sizes", "480x640", "--repeats", "10", "--warmup", "3"]
    if args.quick:
        defaults = ["--backbones", "resnet50", "--quick"]
    start = time.perf_counter()
    speed.main(defaults + rest + ["--device", args.device, "--timeout", str(args.timeout)])
    print(f"gpu_speed.py: done in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
