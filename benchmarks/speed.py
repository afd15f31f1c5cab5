"""Speed and memory at the paper's settings (batch 4, N = 500, D = 64), as ratios.

For each backbone of the registry and each resolution it runs, each measurement in a fresh
subprocess (clean peak-memory numbers, a crash or out-of-memory stays local):

* **train**: real training steps built from the real pieces -- ``UnorderedImageDataset`` and a
  ``DataLoader`` (workers as in ``cyclecorr train``) over a folder of photos, and
  ``DescriptorTrainer.training_step`` (colour jitter, ``PairAugmentation``, keypoint sampling, one
  forward over ``[A, A^, B]``, the loss and its diagnostics), backward, AdamW. The step is split
  without changing it: forward hooks on the network time its forward and hand the loss a detached
  copy of the descriptors, so that the backward runs in two parts (loss, then network) whose
  gradients are exactly those of one backward. Printed: data wait, augmentation, backbone
  forward + backward, loss forward + backward, optimizer, the ratios loss / backbone and
  full step / backbone, the intrinsic data-loading cost (one process, no workers), and the loss /
  backbone ratio of every unordered loss on the same descriptors.
* **memory** of a training step: CPU -- peak resident memory (``ru_maxrss``) of the process over
  its resident memory after setup; GPU -- ``torch.cuda.max_memory_allocated``.
* **eval**: ``cyclecorr.eval.evaluate`` of the network (saved and loaded as a checkpoint) on one
  HPatches sequence resized to the resolution's long side (or on a synthetic homography sequence
  made from a photo when HPatches is absent): images / s, the share of time outside ``describe()``
  and outside the network forward, and where the rest goes (nearest-neighbour search, loading).
* **track**: ``cyclecorr.api.track`` of 100 points from a reference into one target image at the
  resolution: time / the network forwards it needs (two: reference and target).

Timings are medians over ``--repeats`` runs after ``--warmup`` runs; every result carries
``os.getloadavg()`` at its start and end (the machine may be shared).

    python benchmarks/speed.py                                   # every backbone, 240x320 and 480x640, CPU
    python benchmarks/speed.py --backbones efficientnet_lite0 --sizes 240x320 --parts train
    python benchmarks/speed.py --device cuda --precision 16-mixed --backbones resnet50 --sizes 480x640
    python benchmarks/speed.py --quick                           # tiny smoke run of every part (~1-2 min CPU)

``benchmarks/gpu_speed.py`` is the one-command GPU run (ResNet-50, 480x640, 16-bit).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
TARGETS = {"loss": 0.05, "step": 1.15, "eval_outside": 0.10, "track_overhead": 0.10}
# The unordered losses timed alone on one step's descriptors.
LOSS_ALONE = ("identical", "cycle", "cycle+identical")


def share(value: float | None) -> str:
    """A ratio as a percentage; ``n/a`` for one not measured."""
    return "n/a" if value is None else f"{value:.1%}"


# ---------------------------------------------------------------------------------------------
# helpers


def load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def rss_mb() -> float:
    """Current resident memory of this process in MiB (Linux /proc; ru_maxrss elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return max_rss_mb()


def max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


class Clock:
    """Wall-clock timestamps that wait for the device first (CUDA work is asynchronous)."""

    def __init__(self, device):
        import torch

        self.cuda = device.type == "cuda"
        self.torch = torch

    def now(self) -> float:
        if self.cuda:
            self.torch.cuda.synchronize()
        return time.perf_counter()


@contextmanager
def forward_timer(net, clock: Clock, detach: bool = False):
    """Times every forward of ``net`` (a list of seconds); with ``detach`` the forward returns a
    detached leaf copy and the real outputs are kept, so the backward can be run in two parts."""
    record: dict[str, list] = {"times": [], "starts": [], "ends": [], "outputs": [], "leaves": []}
    start: list[float] = []

    def pre(module, args):
        start.append(clock.now())

    def post(module, args, output):
        end = clock.now()
        record["starts"].append(start[-1])
        record["ends"].append(end)
        record["times"].append(end - start.pop())
        if detach and output.requires_grad:
            leaf = output.detach().requires_grad_(True)
            record["outputs"].append(output)
            record["leaves"].append(leaf)
            return leaf
        return None

    handles = [net.register_forward_pre_hook(pre), net.register_forward_hook(post)]
    try:
        yield record
    finally:
        for h in handles:
            h.remove()


def find_photos(data: str | None, work: Path, need: int = 8) -> tuple[Path, str | None, str]:
    """A folder of real photos: ``--data``, else 7-Scenes colour frames, else scikit-image's
    photos written to ``work``, else procedural textures (no data on the machine at all)."""
    if data:
        return Path(data), None, f"{data}"
    seven = SHARED_DATA / "sevenscenes"
    if seven.is_dir() and len(list(seven.glob("*.color.jpg"))) >= 2:
        return seven, "*.color.jpg", f"{seven} (*.color.jpg)"
    import cv2

    out = work / "photos"
    out.mkdir(parents=True, exist_ok=True)
    written = 0
    try:
        import skimage.data as sk

        for n in ["astronaut", "chelsea", "coffee", "rocket", "immunohistochemistry", "hubble_deep_field"]:
            try:  # the bundled photos (no download)
                img = getattr(sk, n)()
            except Exception:  # noqa: BLE001 - a photo that would need a download
                continue
            cv2.imwrite(str(out / f"{n}.png"), cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2BGR))
            written += 1
    except ImportError:
        pass
    if written >= 2:
        return out, None, f"scikit-image photos ({written})"
    rng = np.random.default_rng(0)
    for i in range(need):
        noise = rng.random((60, 80, 3)).astype(np.float32)
        img = cv2.resize(noise, (640, 480), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(out / f"synthetic{i}.png"), (np.clip(img, 0, 1) * 255).astype(np.uint8))
    return out, None, f"procedural textures ({need}; no 7-Scenes, no scikit-image)"


def synthetic_sequence(work: Path, photo_dir: Path, pattern: str | None) -> Path:
    """An HPatches-layout sequence (1.ppm .. 6.ppm, H_1_k) made by warping one photo."""
    import cv2

    seq = work / "synthetic_hpatches" / "v_synthetic"
    seq.mkdir(parents=True, exist_ok=True)
    photos = sorted(photo_dir.glob(pattern or "*"))
    img = cv2.imread(str(photos[0]))
    img = cv2.resize(img, (1024, 768), interpolation=cv2.INTER_LINEAR)
    cv2.imwrite(str(seq / "1.ppm"), img)
    rng = np.random.default_rng(0)
    for k in range(2, 7):
        h = np.eye(3) + np.array([[0.05, 0.03, 20.0], [-0.02, 0.05, 10.0], [2e-5, 1e-5, 0.0]]) * rng.uniform(-1, 1, (3, 3)) * k / 3
        cv2.imwrite(str(seq / f"{k}.ppm"), cv2.warpPerspective(img, h, (1024, 768)))
        np.savetxt(seq / f"H_1_{k}", h)
    return seq.parent


# ---------------------------------------------------------------------------------------------
# the measurements (each runs inside its own subprocess)


def setup_torch(spec: dict):
    import torch

    warnings.filterwarnings("ignore", message=".*self.log.*")  # training_step without a Trainer
    warnings.filterwarnings("ignore", message=".*self.trainer.*")
    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    device = torch.device(spec["device"])
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    return torch, device


def autocast(torch, device, precision: str):
    if precision == "16-mixed":
        return torch.autocast(device.type, dtype=torch.float16)
    if precision == "bf16-mixed":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return torch.autocast(device.type, enabled=False)


def job_train(spec: dict) -> dict:
    torch, device = setup_torch(spec)
    from torch.utils.data import DataLoader

    from cyclecorr.data.folder import UnorderedImageDataset
    from cyclecorr.losses import create_loss, uses_image_b
    from cyclecorr.train.config import build_config
    from cyclecorr.train.module import DescriptorTrainer, loss_conf

    h, w = spec["size"]
    b = spec["batch"]
    steps = spec["warmup"] + spec["repeats"]
    conf = build_config(
        None,
        [
            {"model": {"backbone": spec["backbone"], "pretrained": False}},
            {"loss": {"name": spec["loss"]}},
            {"sampling": {"num_points": spec["points"]}},
            {"data": {"size": [h, w], "num_workers": spec["workers"]}},
            {"trainer": {"batch_size": b}},
        ],
    )
    module = DescriptorTrainer(conf).to(device).train()
    net = module.model
    optimizer = module.configure_optimizers()
    scaler = torch.amp.GradScaler(device.type, enabled=spec["precision"] == "16-mixed")
    clock = Clock(device)

    needed = steps + spec["repeats"] + (spec.get("unsplit") or 0) + 4  # batches this job draws
    dataset = UnorderedImageDataset(spec["photos"], size=(h, w), length=b * needed, seed=0, pattern=spec["pattern"])
    # Intrinsic cost of loading + resizing one batch, in this process (no workers).
    t_intrinsic = []
    for k in range(min(3, steps)):
        t0 = time.perf_counter()
        items = [dataset[(k * b + i) % len(dataset)] for i in range(b)]
        torch.utils.data.default_collate(items)
        t_intrinsic.append(time.perf_counter() - t0)
    loader = DataLoader(
        dataset, batch_size=b, shuffle=True, num_workers=spec["workers"], drop_last=True,
        persistent_workers=spec["workers"] > 0, pin_memory=device.type == "cuda",
    )
    it = iter(loader)
    first = next(it)  # workers started and one batch ready before any timing
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    rss_setup = rss_mb()

    rows = []
    batch = first
    for step in range(steps):
        t0 = clock.now()
        if batch is None:
            batch = next(it)
        batch = {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
        t1 = clock.now()
        with forward_timer(net, clock, detach=True) as rec:
            with autocast(torch, device, spec["precision"]):
                loss = module.training_step(batch, step)
            t2 = clock.now()
        assert loss is not None and len(rec["times"]) == 1, "expected one finite loss and one network forward"
        t_fwd = rec["times"][0]
        scaler.scale(loss).backward()  # loss part: stops at the detached descriptors
        t3 = clock.now()
        rec["outputs"][0].backward(rec["leaves"][0].grad)  # network part, same gradients as one backward
        t4 = clock.now()
        scaler.step(optimizer)
        scaler.update()
        optimizer.zero_grad(set_to_none=True)
        t5 = clock.now()
        rows.append(
            {
                "data": t1 - t0,
                # training_step = augmentation + sampling, network forward, loss forward + diagnostics
                "augment": rec["starts"][0] - t1,
                "forward": t_fwd,
                "loss_forward": t2 - rec["ends"][0],
                "loss_backward": t3 - t2,
                "backbone_backward": t4 - t3,
                "optimizer": t5 - t4,
                "total": t5 - t0,
            }
        )
        batch = None
    rss_peak = max_rss_mb()
    gpu = {}
    if device.type == "cuda":
        gpu = {
            "max_allocated_mb": torch.cuda.max_memory_allocated() / 2**20,
            "max_reserved_mb": torch.cuda.max_memory_reserved() / 2**20,
        }

    # Each unordered loss alone (forward + backward) on the same descriptors, as loss_speed.py did.
    batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in next(it).items()}
    with forward_timer(net, clock, detach=True) as rec, autocast(torch, device, spec["precision"]):
        data = module.unordered_inputs(batch)
    # A step whose loss needs no third image (identical view) describes none: the losses that
    # need one are not timed (None).
    names = [n for n in LOSS_ALONE if data.get("desc_b") is not None or not uses_image_b(n)]
    losses = {name: create_loss(name, loss_conf(build_config(None, [{"loss": {"name": name}}])), stride=net.stride)
              for name in names}
    per_loss = {name: [] for name in losses}
    leaf = rec["leaves"][0]
    for _ in range(max(spec["repeats"], 3)):
        for name, fn in losses.items():
            leaf.grad = None
            s0 = clock.now()
            with autocast(torch, device, spec["precision"]):
                value = fn(data).loss
            scaler.scale(value).backward()
            per_loss[name].append(clock.now() - s0)
    del rec, data, leaf

    timed = rows[spec["warmup"]:] or rows
    med = {k: median([r[k] for r in timed]) for k in timed[0]}
    med["intrinsic_data"] = median(t_intrinsic)
    backbone = [r["forward"] + r["backbone_backward"] for r in timed]
    med["backbone"] = median(backbone)

    def ratio(key) -> float:  # per step, then the median: pairs numbers measured in the same step
        return median([(sum(r[k] for k in key) if isinstance(key, tuple) else r[key]) / bb for r, bb in zip(timed, backbone)])

    result = {
        "median_s": med,
        "all_steps": rows,
        "backbone_s": med["backbone"],
        "loss_s": median([r["loss_forward"] + r["loss_backward"] for r in timed]),
        "ratio_loss": ratio(("loss_forward", "loss_backward")),
        "ratio_step": ratio("total"),
        "ratio_data_stall": ratio("data"),
        "ratio_augment": ratio("augment"),
        "ratio_optimizer": ratio("optimizer"),
        "ratio_intrinsic_data": med["intrinsic_data"] / med["backbone"],
        "loss_only_ratio": {name: median(per_loss[name]) / med["backbone"] if name in per_loss else None
                            for name in LOSS_ALONE},
        "images_per_s": b / med["total"],
        "rss_setup_mb": rss_setup,
        "rss_peak_mb": rss_peak,
        "rss_step_mb": rss_peak - rss_setup,
        **gpu,
    }
    if spec.get("unsplit"):
        # The same step without hooks or split backward: what Lightning runs.
        plain = []
        for step in range(spec["unsplit"] + 1):
            b_ = {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in next(it).items()}
            t0 = clock.now()
            with autocast(torch, device, spec["precision"]):
                loss = module.training_step(b_, step)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            optimizer.zero_grad(set_to_none=True)
            plain.append(clock.now() - t0)
        result["unsplit_step_s"] = median(plain[1:])
    if spec.get("profile"):
        result["profile"] = profile_step(module, optimizer, scaler, next(it), device, spec["precision"])
    return result


def profile_step(module, optimizer, scaler, batch, device, precision: str) -> str:
    """torch.profiler table of one training step (top operators by self time)."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities, record_shapes=False) as prof:
        with autocast(torch, device, precision):
            loss = module.training_step(batch, 0)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        optimizer.zero_grad(set_to_none=True)
    key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    return prof.key_averages().table(sort_by=key, row_limit=15)


def make_net(torch, device, backbone: str):
    from cyclecorr.models import create_model

    torch.manual_seed(0)
    return create_model(backbone, pretrained=False).to(device).eval()


def job_eval(spec: dict) -> dict:
    torch, device = setup_torch(spec)
    from cyclecorr.eval import create_method, evaluate, load_dataset
    from cyclecorr.models import save_model

    net = make_net(torch, device, spec["backbone"])
    path = save_model(net, Path(spec["work"]) / f"{spec['backbone']}-eval" / "model.safetensors")
    method = create_method(str(path), device=str(device))
    clock = Clock(device)
    dataset = load_dataset("hpatches", spec["eval_data"], sequences=spec["eval_sequences"])
    runs = []
    for _ in range(spec["warmup"] + spec["repeats"]):
        with forward_timer(method.model, clock) as rec:
            res = evaluate(method, dataset, resize=spec["size"][1], progress=False)
        t = dict(res.timing)
        t["forward"] = sum(rec["times"])
        t["forwards"] = len(rec["times"])
        runs.append(t)
    timed = runs[spec["warmup"]:] or runs
    # every seconds entry evaluate() reports (describe, load, match, normalize, ...) plus ours
    keys = [k for k, v in timed[0].items() if isinstance(v, float) and k != "fraction_outside_describe"]
    med = {k: median([r[k] for r in timed]) for k in keys}
    parts = {k: med[k] / med["total"] for k in keys if k not in ("total", "describe", "forward")}
    parts["describe_minus_forward"] = (med["describe"] - med["forward"]) / med["total"]
    return {
        "dataset": f"{dataset.name}: {len(dataset.images)} images, {len(dataset.pairs)} pairs, {dataset.num_points} points",
        "images": len(dataset.images),
        "median_s": med,
        "images_per_s": len(dataset.images) / med["total"],
        "outside_describe": 1 - med["describe"] / med["total"],
        "outside_forward": 1 - med["forward"] / med["total"],
        "shares": parts,
        "forwards": timed[0]["forwards"],
        "describe_calls": timed[0].get("describe_calls"),
    }


def job_track(spec: dict) -> dict:
    torch, device = setup_torch(spec)
    import cv2

    from cyclecorr.api import DescriptorModel, track

    h, w = spec["size"]
    net = make_net(torch, device, spec["backbone"])
    model = DescriptorModel(net, device=device, precision="fp16" if spec["precision"] == "16-mixed" else "fp32")
    photos = sorted(Path(spec["photos"]).glob(spec["pattern"] or "*"))
    ref, tgt = (cv2.cvtColor(cv2.resize(cv2.imread(str(p)), (w, h)), cv2.COLOR_BGR2RGB) for p in photos[:2])
    rng = np.random.default_rng(0)
    points = rng.uniform([0, 0], [w - 1, h - 1], size=(100, 2))
    clock = Clock(device)
    total, forward = [], []
    for _ in range(spec["warmup"] + spec["repeats"]):
        with forward_timer(model.net, clock) as rec:
            t0 = clock.now()
            result = track(model, ref, points, [tgt])
            total.append(clock.now() - t0)
        forward.append(sum(rec["times"]))
        assert result.points.shape == (1, 100, 2) and len(rec["times"]) == 2
    total, forward = total[spec["warmup"]:], forward[spec["warmup"]:]
    t, f = median(total), median(forward)
    return {"track_s": t, "forward_s": f, "forwards": 2, "ratio": t / f, "overhead": 1 - f / t}


JOBS = {"train": job_train, "eval": job_eval, "track": job_track}


def run_job(spec: dict, timeout: float) -> dict:
    """Run one measurement in a fresh Python process; its last stdout line is the JSON result."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    before = load()
    start = time.perf_counter()
    try:
        proc = subprocess.run(
            [sys.executable, __file__, "--job", json.dumps(spec)], capture_output=True, text=True, timeout=timeout, env=env
        )
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s", "load_before": before, "load_after": load()}
    out = {"load_before": before, "load_after": load(), "wall_s": time.perf_counter() - start}
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-6:]
        reason = "killed (out of memory?)" if proc.returncode in (-9, 137) else f"exit code {proc.returncode}"
        out["error"] = f"{reason}: " + " | ".join(tail)
        return out
    out.update(json.loads(lines[-1]))
    return out


# ---------------------------------------------------------------------------------------------
# printing


def flag(value: float, target: float) -> str:
    return "ok" if value <= target else "MISSED"


def print_train(name: str, size: str, r: dict) -> None:
    if "error" in r:
        print(f"  train  {name:<18} {size:>8}  not measured: {r['error']}")
        return
    m = r["median_s"]
    print(
        f"  train  {name:<18} {size:>8}  step {m['total']:7.2f}s (medians) data wait {m['data']:.3f}, augment {m['augment']:.3f},"
        f" backbone fwd {m['forward']:.2f} + bwd {m['backbone_backward']:.2f} = {m['backbone']:.2f}, loss fwd {m['loss_forward']:.3f}"
        f" + bwd {m['loss_backward']:.3f}, optimizer {m['optimizer']:.3f}"
    )
    mem = f"peak RSS +{r['rss_step_mb']:.0f} MiB over setup ({r['rss_peak_mb']:.0f} MiB)"
    if "max_allocated_mb" in r:
        mem = f"GPU max allocated {r['max_allocated_mb']:.0f} MiB (reserved {r['max_reserved_mb']:.0f} MiB)"
    print(
        "         per-step ratios (median):"
        f" loss/backbone {r['ratio_loss']:6.1%} [{flag(r['ratio_loss'], TARGETS['loss'])}]"
        f"  step/backbone {r['ratio_step']:.3f} [{flag(r['ratio_step'], TARGETS['step'])}]"
        f"  data stall {r['ratio_data_stall']:.1%}  augment {r['ratio_augment']:.1%}  optimizer {r['ratio_optimizer']:.1%}"
        f"  data cost without workers {r['ratio_intrinsic_data']:.1%}  {r['images_per_s']:.2f} img/s"
    )
    print(
        "         loss alone / backbone: "
        + ", ".join(f"{k} {share(v)}" for k, v in r["loss_only_ratio"].items())
        + f"   memory: {mem}   load {r['load_before']} -> {r['load_after']}"
    )
    if "unsplit_step_s" in r:
        print(f"         unsplit step (no hooks) {r['unsplit_step_s']:.3f}s = {r['unsplit_step_s'] / r['backbone_s']:.3f} x backbone")
    if "profile" in r:
        print(r["profile"])


def print_eval(name: str, size: str, r: dict) -> None:
    if "error" in r:
        print(f"  eval   {name:<18} {size:>8}  not measured: {r['error']}")
        return
    m = r["median_s"]
    print(
        f"  eval   {name:<18} {size:>8}  {r['images_per_s']:.2f} img/s ({m['total']:.1f}s, {r['dataset']});"
        f" outside describe() {r['outside_describe']:.0%}, outside network forward {r['outside_forward']:.0%}"
        f" [{flag(r['outside_forward'], TARGETS['eval_outside'])}]: "
        + ", ".join(f"{k} {v:.0%}" for k, v in r["shares"].items())
        + f"   load {r['load_before']} -> {r['load_after']}"
    )


def print_track(name: str, size: str, r: dict) -> None:
    if "error" in r:
        print(f"  track  {name:<18} {size:>8}  not measured: {r['error']}")
        return
    print(
        f"  track  {name:<18} {size:>8}  100 points, 1 target: {r['track_s']:.3f}s = {r['ratio']:.3f} x its 2 network"
        f" forwards ({r['forward_s']:.3f}s), overhead {r['overhead']:.1%} [{flag(r['overhead'], TARGETS['track_overhead'])}]"
        f"   load {r['load_before']} -> {r['load_after']}"
    )


def short(error: str) -> str:
    return error.replace("|", "/")[:160]


def markdown_summary(results: dict) -> str:
    """The results as markdown tables (what benchmarks/README.md shows)."""
    h = results["header"]
    lines = [f"{h['date']}, {h['device']}; {h['settings']}; photos: {h['data']}; evaluation: {h['eval_data']}", ""]
    rows = [r for r in results["results"] if r["part"] == "train"]
    if rows:
        lines += [
            "| backbone | size | step [s] | backbone fwd+bwd [s] | loss / backbone | step / backbone | data wait | augment | optimizer | loss alone: identical / cycle / cycle+identical | images/s | peak memory of a step | load (1-min avg) before -> after |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            load_s = f"{r['load_before'][0]:.1f} -> {r['load_after'][0]:.1f}"
            if "error" in r:
                lines.append(f"| {r['backbone']} | {r['size']} | not measured: {short(r['error'])} |||||||||| {load_s} |")
                continue
            mem = (f"{r['max_allocated_mb']:.0f} MiB GPU (max allocated)" if "max_allocated_mb" in r
                   else f"+{r['rss_step_mb']:.0f} MiB RSS")
            lo = r["loss_only_ratio"]
            lines.append(
                f"| {r['backbone']} | {r['size']} | {r['median_s']['total']:.2f} | {r['backbone_s']:.2f} | {r['ratio_loss']:.1%} | "
                f"{r['ratio_step']:.3f} | {r['ratio_data_stall']:.1%} | {r['ratio_augment']:.1%} | {r['ratio_optimizer']:.1%} | "
                f"{' / '.join(share(lo.get(n)) for n in LOSS_ALONE)} | {r['images_per_s']:.2f} | {mem} | {load_s} |"
            )
        lines.append("")
    rows = [r for r in results["results"] if r["part"] == "eval"]
    if rows:
        lines += [
            "| backbone | long side | images/s | outside describe() | outside network forward | where the rest goes (share of the total) | load before -> after |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            load_s = f"{r['load_before'][0]:.1f} -> {r['load_after'][0]:.1f}"
            if "error" in r:
                lines.append(f"| {r['backbone']} | {r['size']} | not measured: {short(r['error'])} ||||| {load_s} |")
                continue
            shares = ", ".join(f"{ {'match': 'nn search', 'load': 'image loading'}.get(k, k)} {v:.0%}" for k, v in r["shares"].items() if v >= 0.005)
            lines.append(
                f"| {r['backbone']} | {r['size'].split('x')[1]} | {r['images_per_s']:.2f} | {r['outside_describe']:.0%} | "
                f"{r['outside_forward']:.0%} | {shares} | {load_s} |"
            )
        lines.append("")
    rows = [r for r in results["results"] if r["part"] == "track"]
    if rows:
        lines += ["| backbone | size | track (100 points, 1 target) [s] | its 2 network forwards [s] | ratio | overhead | load before -> after |",
                  "|---|---|---|---|---|---|---|"]
        for r in rows:
            load_s = f"{r['load_before'][0]:.1f} -> {r['load_after'][0]:.1f}"
            if "error" in r:
                lines.append(f"| {r['backbone']} | {r['size']} | not measured: {short(r['error'])} |||| {load_s} |")
                continue
            lines.append(f"| {r['backbone']} | {r['size']} | {r['track_s']:.3f} | {r['forward_s']:.3f} | {r['ratio']:.3f} | {r['overhead']:.1%} | {load_s} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backbones", nargs="+", default=None, help="default: every registered backbone")
    p.add_argument("--sizes", nargs="+", default=["240x320", "480x640"], help="HxW")
    p.add_argument("--parts", nargs="+", default=["train", "eval", "track"], choices=["train", "eval", "track"])
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--points", type=int, default=500)
    p.add_argument("--loss", default="cycle", help="loss of the training step (cycle, identical, cycle+identical)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--workers", type=int, default=2, help="DataLoader workers (cyclecorr train's default: 2)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default=None, choices=["32-true", "16-mixed", "bf16-mixed"],
                   help="default: 16-mixed on CUDA, 32-true on CPU (as cyclecorr train)")
    p.add_argument("--data", default=None, help="folder of photos (default: 7-Scenes colour frames, else scikit-image photos)")
    p.add_argument("--eval-data", default=None, help="HPatches root (default ../shared/data/hpatches, else a synthetic sequence)")
    p.add_argument("--eval-sequences", default="v_churchill", help="HPatches sequences to evaluate (comma separated)")
    p.add_argument("--unsplit", type=int, default=None, help="also time N plain steps (default: repeats on CUDA, 0 on CPU)")
    p.add_argument("--profile", action="store_true", help="print a torch.profiler table of one training step")
    p.add_argument("--max-memory-fraction", type=float, default=0.8,
                   help="skip a CPU training run whose estimated peak exceeds this fraction of available memory")
    p.add_argument("--timeout", type=float, default=3600, help="seconds per measurement")
    p.add_argument("--threads", type=int, default=None, help="torch threads in each measurement")
    p.add_argument("--quick", action="store_true", help="tiny sizes and counts: checks that every part runs")
    p.add_argument("--json", default=None, help="write all results to this JSON file")
    p.add_argument("--summarize", default=None, metavar="JSON", help="print the markdown tables of a --json file and exit")
    p.add_argument("--job", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.sizes = ["64x96"] if args.sizes == ["240x320", "480x640"] else args.sizes
        args.batch, args.points, args.repeats, args.warmup = min(args.batch, 2), min(args.points, 50), 1, 1
    if args.precision is None:
        args.precision = "16-mixed" if args.device.startswith("cuda") else "32-true"
    if args.unsplit is None:
        args.unsplit = args.repeats if args.device.startswith("cuda") else 0
    return args


def available_mb() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("inf")


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.job:
        spec = json.loads(args.job)
        print(json.dumps(JOBS[spec["part"]](spec)))
        return {}
    if args.summarize:
        print(markdown_summary(json.loads(Path(args.summarize).read_text())))
        return {}
    import torch

    from cyclecorr.models import list_backbones

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        sys.exit(f"--device {args.device}: CUDA is not available (torch {torch.__version__}, built for CUDA {torch.version.cuda})")
    backbones = args.backbones or list_backbones()
    work = Path(tempfile.mkdtemp(prefix="cyclecorr-speed-"))
    photos, pattern, photo_note = find_photos(args.data, work)
    eval_root = Path(args.eval_data) if args.eval_data else SHARED_DATA / "hpatches"
    eval_sequences = args.eval_sequences
    if not eval_root.is_dir():
        eval_root, eval_sequences = synthetic_sequence(work, photos, pattern), None
    device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else (
        next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "cpu")
        if os.path.exists("/proc/cpuinfo") else "cpu")
    header = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "device": f"{args.device} ({device_name}), {os.cpu_count()} CPU cores, torch {torch.__version__}, "
                  f"{torch.get_num_threads()} threads",
        "settings": f"batch {args.batch}, N={args.points}, D=64, loss {args.loss}, precision {args.precision}, "
                    f"median of {args.repeats} after {args.warmup} warm-up, {args.workers} loader workers",
        "data": photo_note,
        "eval_data": f"{eval_root} {eval_sequences or ''}".strip(),
        "load": load(),
    }
    for k, v in header.items():
        print(f"{k}: {v}")
    print(f"targets: loss/backbone < {TARGETS['loss']:.0%}, step/backbone < {TARGETS['step']}, eval and track overhead < {TARGETS['eval_outside']:.0%}")
    results: dict[str, Any] = {"header": header, "results": []}
    base = {
        "device": args.device, "precision": args.precision, "batch": args.batch, "points": args.points,
        "loss": args.loss, "repeats": args.repeats, "warmup": args.warmup, "workers": args.workers,
        "photos": str(photos), "pattern": pattern, "work": str(work), "threads": args.threads,
        "eval_data": str(eval_root), "eval_sequences": eval_sequences, "unsplit": args.unsplit, "profile": args.profile,
    }
    printers = {"train": print_train, "eval": print_eval, "track": print_track}
    for name in backbones:
        step_mb: dict[int, float] = {}
        for size in args.sizes:
            h, w = (int(v) for v in size.lower().split("x"))
            for part in args.parts:
                spec = dict(base, part=part, backbone=name, size=[h, w])
                if part == "train" and not args.device.startswith("cuda") and step_mb:
                    # Activation memory grows with the pixel count: skip what would not fit.
                    pixels, mb = max(step_mb.items())
                    estimate = mb * h * w / pixels
                    if estimate > args.max_memory_fraction * available_mb():
                        r = {"error": f"skipped: estimated peak {estimate / 1024:.1f} GiB (from {mb / 1024:.1f} GiB at "
                                      f"{pixels} pixels) > {args.max_memory_fraction:.0%} of the "
                                      f"{available_mb() / 1024:.1f} GiB available", "load_before": load(), "load_after": load()}
                        printers[part](name, size, r)
                        results["results"].append({"part": part, "backbone": name, "size": size, **r})
                        continue
                r = run_job(spec, args.timeout)
                if part == "train" and "rss_step_mb" in r:
                    step_mb[h * w] = r["rss_step_mb"]
                printers[part](name, size, r)
                sys.stdout.flush()
                results["results"].append({"part": part, "backbone": name, "size": size, **r})
    print(f"load at the end: {load()}")
    print()
    print(markdown_summary(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
