"""The paper's setting on one GPU in one command (at most 10 minutes on one H100 / H200).

Prints, in order:

1. the speed table of ``benchmarks/gpu_speed.py`` (ResNet-50 OS8, 480x640, 16-bit, batch 4), each
   measurement under ``--speed-timeout`` seconds;
2. training at the ``paper`` preset (ResNet-50 output stride 8, AdamW 3e-5, batch 4, N = 500,
   D = 64) in bf16 mixed precision at the prepared set's size (480x640), with the ``fixed-camera``
   recipe (masks estimated from the frames; ``--recipe paper`` drops it), on a paper-mode simulator
   set (``cyclecorr sim paper``: one fixed top-down camera over 12 objects shuffled every frame):
   **IV (S)** identical view for as many steps S as fit in its share of ``--budget`` seconds, then,
   both from IV's weights with a fresh optimizer and for the same S steps, **IV continued (S + S)**
   (the control) and **CCL + IV (S + S)** (``cycle+identical``, lambda = 0.1);
3. per run: steps, steps / s, images / s, the network's training TFLOP/s (3x the forward FLOPs of
   the images of a step, counted by ``torch.utils.flop_counter``; the loss is not counted) and its
   share of the card's dense bf16 peak (``BF16_PEAK_TFLOPS``; an unknown card is named as such);
4. the test table (PCK@3/5/10/25/50, AUC, normalised error) of the three models on the set's
   cross-scene test pairs (``cyclecorr.eval.run_benchmark``, as ``benchmarks/paper_regime.py``), and
   the paired difference CCL + IV - IV continued over the same keypoints.

The data are made on a CPU beforehand (rendering needs no GPU; about 2 s a frame at one thread):

    python benchmarks/gpu_paper.py prepare --out DIR       # 200 frames + 80 test scenes at 480x640, masks
    python benchmarks/gpu_paper.py --data DIR              # on the GPU machine (no internet needed)
    python benchmarks/gpu_paper.py --device cpu --quick    # the whole logic on a CPU, tiny sizes (~1 min)

``prepare`` also tries to save torchvision's ImageNet ResNet-50 weights into DIR (it needs internet
or the torch hub cache for that); without them the GPU run starts from random weights and says so.
Everything is written to ``--out`` (default ``DIR/gpu_paper-<time>``), the numbers also to
``gpu_paper.json`` there.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

import gpu_speed  # noqa: E402  (benchmarks/gpu_speed.py: the speed table)
import paper_regime  # noqa: E402  (benchmarks/paper_regime.py: data, evaluation)
from common import cross_scene_test, paired, verdict  # noqa: E402  (benchmarks/common.py)

log = logging.getLogger("gpu_paper")

# Dense (no sparsity) bf16 tensor-core peaks in TFLOP/s from the vendors' data sheets, by a pattern
# of torch.cuda.get_device_name(); the first match wins.
BF16_PEAK_TFLOPS: list[tuple[str, str, float]] = [
    (r"H100.*NVL", "H100 NVL", 835.0),
    (r"H100.*PCIe", "H100 PCIe", 756.0),
    (r"H200|GH200", "H200 / GH200", 989.0),
    (r"H100", "H100 SXM", 989.0),
    (r"A100", "A100", 312.0),
    (r"L40S", "L40S", 362.0),
    (r"\bL4\b", "L4", 121.0),
]
WEIGHTS_FILE = "resnet50-imagenet1k_v2.safetensors"
# --quick: tiny sizes and counts; a small backbone with offline weights.
QUICK = {"frames": 6, "test": 4, "size": (64, 80), "max_pairs": 6, "max_steps": 2, "budget": 60.0}


def peak_for(name: str) -> tuple[str, float] | None:
    """(card, dense bf16 TFLOP/s) for a device name, ``None`` for a card not in the table."""
    for pattern, card, tflops in BF16_PEAK_TFLOPS:
        if re.search(pattern, name):
            return card, tflops
    return None


# ---------------------------------------------------------------------------------------------
# prepare (CPU)


def prepare(out: Path, frames: int, test: int, size: tuple[int, int], seed: int, weights: bool = True) -> dict:
    """Render the paper-mode set and estimate its masks (``paper_regime.make_data``), and try to
    save the ImageNet ResNet-50 weights next to it; writes and returns ``out/prepared.json``."""
    a = argparse.Namespace(size=size, frames=frames, test=test)
    start = time.perf_counter()
    data = paper_regime.make_data(out, seed, a)
    note = "not asked (--no-weights)"
    if weights and not (out / WEIGHTS_FILE).is_file():
        try:
            from safetensors.torch import save_file
            from torchvision.models import ResNet50_Weights

            sd = ResNet50_Weights.IMAGENET1K_V2.get_state_dict(progress=False, check_hash=True)
            save_file({k: v.contiguous() for k, v in sd.items()}, str(out / WEIGHTS_FILE))
            note = f"saved {WEIGHTS_FILE}"
        except Exception as e:  # noqa: BLE001 - no internet, no cache: the run says so
            note = f"not available here ({type(e).__name__}: {str(e)[:120]})"
    elif (out / WEIGHTS_FILE).is_file():
        note = f"saved {WEIGHTS_FILE}"
    info = {"frames": frames, "test": test, "size": list(size), "seed": seed, "weights": note,
            "masks": data["masks_info"], "seconds": round(time.perf_counter() - start, 1)}
    (out / "prepared.json").write_text(json.dumps(info, indent=1))
    return info


# ---------------------------------------------------------------------------------------------
# training


def step_clock_and_stop(deadline: float):
    """A callback that stops training at ``deadline`` (``time.perf_counter()``) and records the time
    of every finished step."""
    import lightning.pytorch as pl

    class StepClock(pl.Callback):
        def __init__(self) -> None:
            self.times: list[float] = []
            self.stopped_by_time = False

        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
            if module.device.type == "cuda":
                import torch

                torch.cuda.synchronize()
            self.times.append(time.perf_counter())
            if self.times[-1] >= deadline:
                trainer.should_stop = True
                self.stopped_by_time = True

        def steps_per_s(self) -> float:
            """Over the steps after the first 10% (at least 2: start-up, cudnn autotuning; fewer
            when the run is that short)."""
            skip = min(max(2, len(self.times) // 10), max(len(self.times) - 2, 0))
            t = self.times[skip:]
            return (len(t) - 1) / (t[-1] - t[0]) if len(t) >= 2 and t[-1] > t[0] else float("nan")

    return StepClock()


def network_flops_per_image(conf: dict[str, Any], device: str) -> float:
    """Training FLOPs of the network for one image: 3x its forward FLOPs (the backward's two
    products per layer), the forward counted by ``torch.utils.flop_counter`` on a batch of the
    training size and batch size. (Its count of the backward itself is not used: it overcounts
    grouped convolutions such as EfficientNet's depthwise ones.)"""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from cyclecorr.models import create_model

    model_conf = conf["model"]
    model = create_model(model_conf["backbone"], dim=model_conf["dim"], pretrained=False, weights=None).to(device).train()
    batch = int(conf["trainer"]["batch_size"])
    h, w = conf["data"]["size"]
    x = torch.rand(batch, 3, h, w, device=device)
    dtype = torch.bfloat16 if device.startswith("cuda") else None
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        with torch.autocast(device_type="cuda", dtype=dtype, enabled=dtype is not None):
            model(x)
    del model, x
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
    return 3.0 * counter.get_total_flops() / batch


def run_conf(a: argparse.Namespace, data: dict[str, Any], out: Path, loss: str, steps: int,
             init: Path | None, weights: str | None) -> dict[str, Any]:
    from cyclecorr.train.config import build_config, parse_override

    h, w = a.size
    cuda = a.device.startswith("cuda")
    overrides = [
        f"data.size=[{h}, {w}]", f"data.num_workers={a.workers}", f"loss.name={loss}",
        f"trainer.max_steps={steps}", "trainer.epochs=1000", "trainer.checkpoint_every=100000",
        "trainer.log_every=25", "trainer.progress_bar=false", f"trainer.seed={a.seed}",
        f"trainer.precision={'bf16-mixed' if cuda else '32-true'}", f"trainer.accelerator={'gpu' if cuda else 'cpu'}",
        "trainer.devices=1", "validation.fraction=0",
    ]
    if weights:
        overrides.append(f"model.weights={weights}")
    elif not a.quick:
        overrides.append("model.pretrained=false")
    if a.quick:
        overrides += ["model.backbone=efficientnet_lite0", "sampling.num_points=50", "trainer.batch_size=2",
                      "model.head_init_batches=1"]
    conf = build_config(a.recipe, [parse_override(o) for o in overrides])
    conf["data"]["root"], conf["data"]["masks"] = str(data["train"]), str(data["masks"])
    conf["out"] = str(out)
    if init is not None:
        conf["init"] = str(init)
    return conf


def train_one(name: str, conf: dict[str, Any], deadline: float) -> dict[str, Any]:
    from cyclecorr.train.run import train

    clock = step_clock_and_stop(deadline)
    start = time.perf_counter()
    train(conf, resume=None, extra_callbacks=[clock])
    return {"name": name, "steps": len(clock.times), "wall_s": time.perf_counter() - start,
            "steps_per_s": clock.steps_per_s(), "stopped_by_time": clock.stopped_by_time,
            "model": str(Path(conf["out"]) / "last.safetensors")}


def resnet_weights(a: argparse.Namespace, data_dir: Path) -> tuple[str | None, str]:
    """The ResNet-50 start: DIR's saved ImageNet weights, else the torch hub cache, else none."""
    if a.quick:
        return None, "EfficientNet-Lite0 with its packaged ImageNet weights (--quick)"
    if (data_dir / WEIGHTS_FILE).is_file():
        return str(data_dir / WEIGHTS_FILE), f"ImageNet ResNet-50 ({WEIGHTS_FILE} from prepare)"
    try:
        from torchvision.models import ResNet50_Weights

        sd = ResNet50_Weights.IMAGENET1K_V2.get_state_dict(progress=False, check_hash=True)
        path = Path(a.out) / WEIGHTS_FILE
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
        return str(path), "ImageNet ResNet-50 (torch hub cache)"
    except Exception:  # noqa: BLE001
        return None, "RANDOM ResNet-50 weights: no ImageNet weights found (not the paper's start)"


# ---------------------------------------------------------------------------------------------
# the run


def fmt_table(rows: list[dict[str, Any]]) -> str:
    cols = paper_regime.COLUMNS
    lines = ["| model | steps | " + " | ".join("norm. error" if c == "norm_error" else c.upper() for c in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for r in rows:
        lines.append(f"| {r['label']} | {r['steps']} | " + " | ".join(f"{r['metrics'][c]:.3f}" for c in cols) + " |")
    return "\n".join(lines)


def run(a: argparse.Namespace) -> int:
    import torch

    t0 = time.perf_counter()
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"gpu_paper.py: no CUDA device (torch {torch.__version__}, CUDA build {torch.version.cuda}). "
              "Run it on a GPU machine, or check the logic here with --device cpu --quick.", file=sys.stderr)
        return 2
    deadline = t0 + a.total
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = Path(a.data) if a.data else out / "data"
    if not (data_dir / "prepared.json").is_file():
        if not a.quick:
            print(f"gpu_paper.py: {data_dir} holds no prepared set; run `python benchmarks/gpu_paper.py prepare "
                  f"--out {data_dir}` on a CPU first", file=sys.stderr)
            return 2
        prepare(data_dir, a.frames, a.test, a.size, a.seed, weights=False)
    prepared = json.loads((data_dir / "prepared.json").read_text())
    a.size = tuple(prepared["size"])
    data = paper_regime.make_data(data_dir, prepared["seed"], argparse.Namespace(
        size=a.size, frames=prepared["frames"], test=prepared["test"]))
    device_name = torch.cuda.get_device_name(0) if a.device.startswith("cuda") else "cpu"
    peak = peak_for(device_name) if a.device.startswith("cuda") else None
    record: dict[str, Any] = {"device": device_name, "torch": torch.__version__, "prepared": prepared}

    # 1. the speed table
    if not a.skip_speed:
        print("== 1. speed (benchmarks/gpu_speed.py) ==", flush=True)
        extra = ["--parts", "train", "--backbones", "efficientnet_lite0", "--threads", "1"] if a.quick else []
        gpu_speed.main(["--device", a.device, "--timeout", str(a.speed_timeout)] + (["--quick"] if a.quick else [])
                       + extra)

    # 2. training
    print(f"\n== 2. training: presets {' + '.join(a.recipe)}, {a.size[0]}x{a.size[1]}, "
          f"{'bf16-mixed' if a.device.startswith('cuda') else '32-true'}, data {data_dir} ==", flush=True)
    weights, start_note = resnet_weights(a, data_dir)
    print(f"start: {start_note}", flush=True)
    runs = out / "runs"
    iv_conf = run_conf(a, data, runs / "iv", "identical", a.max_steps or 10**7, None, weights)
    per_image = network_flops_per_image(iv_conf, a.device)
    batch = int(iv_conf["trainer"]["batch_size"])
    # The rest of the time: evaluation at the end, then three runs; IV gets a third of the training
    # time less a margin (CCL + IV's step is a little slower: three images per pair instead of two).
    train_time = min(a.budget, deadline - time.perf_counter() - a.eval_reserve)
    if train_time <= 0:
        print("gpu_paper.py: no time left for training (raise --total or lower --speed-timeout)", file=sys.stderr)
        return 3
    now = time.perf_counter()
    iv = train_one("iv", iv_conf, now + train_time / 3.4)
    steps = iv["steps"]
    print(f"IV: {steps} steps in {iv['wall_s']:.0f} s", flush=True)
    init = Path(iv["model"])
    later_deadline = deadline - a.eval_reserve  # a safety stop only: both runs are meant to reach S
    iv2 = train_one("iv2", run_conf(a, data, runs / "iv2", "identical", steps, init, weights), later_deadline)
    cclv = train_one("cclv", run_conf(a, data, runs / "cclv", "cycle+identical", steps, init, weights), later_deadline)
    images = {"iv": 2 * batch, "iv2": 2 * batch, "cclv": 3 * batch}  # network images per step
    labels = {"iv": "IV (S)", "iv2": "IV continued (S + S)", "cclv": "CCL + IV (S + S)"}
    print("\n| run | steps | steps/s | images/s | network TFLOP/s | share of bf16 peak |\n|---|---|---|---|---|---|")
    for r in (iv, iv2, cclv):
        tflops = per_image * images[r["name"]] * r["steps_per_s"] / 1e12
        r.update(images_per_s=images[r["name"]] * r["steps_per_s"], tflops=tflops,
                 peak_share=(tflops / peak[1]) if peak else None)
        share = f"{r['peak_share']:.1%} of {peak[1]:.0f} ({peak[0]})" if peak else (
            f"unknown card {device_name!r}: no peak in the table" if a.device.startswith("cuda") else "n/a (CPU)")
        note = " (stopped by the time limit)" if r["stopped_by_time"] and r["name"] != "iv" else ""
        print(f"| {labels[r['name']]} | {r['steps']}{note} | {r['steps_per_s']:.2f} | {r['images_per_s']:.1f} | "
              f"{tflops:.3g} | {share} |")
    print(f"network training FLOPs: {per_image / 1e9:.2f} GFLOP per image at {a.size[0]}x{a.size[1]} "
          "(3x the counted forward; loss not counted)")
    record.update(start=start_note, flops_per_image=per_image, runs=[iv, iv2, cclv])

    # 3. test
    print(f"\n== 3. test: up to {a.max_pairs} cross-scene pairs of the set's test scenes ==", flush=True)
    test = cross_scene_test(data["test"], a.max_pairs)
    rows = []
    for r in (iv, iv2, cclv):
        e = paper_regime.evaluate(Path(r["model"]), r["name"], out / f"eval-{r['name']}.json", test, r["model"],
                                  device=a.device)
        rows.append({"label": labels[r["name"]], "steps": r["steps"], "metrics": e["metrics"], "eval": e})
    print(fmt_table(rows))
    px, py = (paper_regime.per_keypoint(rows[i]["eval"]) for i in (2, 1))
    if len(px["auc"]) == len(py["auc"]) and len(px["auc"]) > 1:
        diffs = {c: verdict(*paired(px[c], py[c])) for c in ("auc", "pck@5", "pck@50")}
        print("CCL + IV - IV continued (paired over keypoints, 95%): "
              + ", ".join(f"{c.upper()} {v}" for c, v in diffs.items()))
        record["paired_cclv_minus_iv2"] = diffs
    record["test"] = [{k: v for k, v in r.items() if k != "eval"} for r in rows]
    record["seconds"] = time.perf_counter() - t0
    (out / "gpu_paper.json").write_text(json.dumps(record, indent=1, default=str))
    print(f"\ngpu_paper.py: done in {record['seconds']:.0f} s ({out / 'gpu_paper.json'})")
    return 0


def _size(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    from cyclecorr.train.callbacks import quiet_lightning

    quiet_lightning()
    for noisy in ("lightning", "lightning.pytorch", "lightning.fabric"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    warnings.filterwarnings("ignore", ".*LeafSpec.*")
    warnings.filterwarnings("ignore", ".*smaller than the logging interval.*")
    if argv[:1] == ["prepare"]:
        p = argparse.ArgumentParser(prog="gpu_paper.py prepare", description="render the set on a CPU")
        p.add_argument("--out", required=True)
        p.add_argument("--frames", type=int, default=200)
        p.add_argument("--test", type=int, default=80)
        p.add_argument("--size", type=_size, default=(480, 640), help="HxW")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--no-weights", action="store_true", help="do not try to save the ImageNet ResNet-50 weights")
        a = p.parse_args(argv[1:])
        info = prepare(Path(a.out), a.frames, a.test, a.size, a.seed, weights=not a.no_weights)
        print(json.dumps(info, indent=1))
        return 0
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=None, help="folder written by `prepare` (--quick: made if absent)")
    p.add_argument("--out", default=None, help="results folder (default DATA/gpu_paper-<time>)")
    p.add_argument("--device", default="cuda")
    p.add_argument("--quick", action="store_true", help="tiny sizes, a couple of steps, a small backbone (CPU check)")
    p.add_argument("--budget", type=float, default=270.0, help="seconds for the three trainings together")
    p.add_argument("--total", type=float, default=570.0, help="seconds for everything (stops training early)")
    p.add_argument("--eval-reserve", type=float, default=60.0, help="seconds kept for the evaluation")
    p.add_argument("--speed-timeout", type=float, default=60.0, help="seconds per gpu_speed measurement")
    p.add_argument("--skip-speed", action="store_true")
    p.add_argument("--max-steps", type=int, default=None, help="at most this many IV steps (default: the budget)")
    p.add_argument("--recipe", nargs="+", default=["paper", "fixed-camera"], help="presets, in order")
    p.add_argument("--max-pairs", type=int, default=2000, help="test pairs (seeded sample)")
    p.add_argument("--workers", type=int, default=8, help="data.num_workers")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=200, help="--quick without --data: frames to render")
    p.add_argument("--test", type=int, default=80, help="--quick without --data: test scenes to render")
    p.add_argument("--size", type=_size, default=(480, 640), help="--quick without --data: render size")
    a = p.parse_args(argv)
    if a.quick:
        for k, v in QUICK.items():
            if getattr(a, k) == p.get_default(k):
                setattr(a, k, v)
        a.workers = 0 if a.workers == p.get_default("workers") else a.workers
        a.eval_reserve = min(a.eval_reserve, 20.0)
    if a.out is None:
        base = Path(a.data) if a.data else ROOT / "benchmarks" / "results"
        a.out = str(base / time.strftime("gpu_paper-%Y%m%d-%H%M%S"))
    if a.device == "cpu":
        import torch

        torch.set_num_threads(1 if a.quick else torch.get_num_threads())
    return run(a)


if __name__ == "__main__":
    sys.exit(main())
