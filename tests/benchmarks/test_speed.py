"""Checks of the benchmark machinery in benchmarks/speed.py (not timings)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))

import speed  # noqa: E402


def tiny_net() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(4, 2, 1))


def test_split_backward_gives_the_gradients_of_one_backward():
    """The timed step runs the backward in two parts (loss, then network): same gradients."""
    x = torch.rand(2, 3, 8, 8)
    reference = tiny_net()
    (reference(x) ** 2).sum().backward()
    split = tiny_net()
    clock = speed.Clock(torch.device("cpu"))
    with speed.forward_timer(split, clock, detach=True) as rec:
        out = split(x)
    assert out.is_leaf and len(rec["times"]) == 1 and rec["times"][0] >= 0
    (out**2).sum().backward()
    assert all(p.grad is None for p in split.parameters())  # the loss part stops at the leaf
    rec["outputs"][0].backward(rec["leaves"][0].grad)
    for a, b in zip(reference.parameters(), split.parameters()):
        torch.testing.assert_close(a.grad, b.grad)


def test_forward_timer_counts_forwards_and_removes_its_hooks():
    net = tiny_net()
    clock = speed.Clock(torch.device("cpu"))
    with speed.forward_timer(net, clock) as rec, torch.no_grad():
        net(torch.rand(1, 3, 4, 4))
        out = net(torch.rand(1, 3, 4, 4))
    assert len(rec["times"]) == 2 and rec["outputs"] == [] and not out.requires_grad
    net(torch.rand(1, 3, 4, 4))
    assert len(rec["times"]) == 2


def test_synthetic_sequence_is_a_valid_homography_sequence(tmp_path):
    from cyclecorr.eval import load_dataset

    photos, pattern, _ = speed.find_photos(None, tmp_path)
    root = speed.synthetic_sequence(tmp_path, photos, pattern)
    dataset = load_dataset("hpatches", str(root))
    assert len(dataset.pairs) == 5 and len(dataset.images) == 6
    h = np.loadtxt(root / "v_synthetic" / "H_1_3")
    assert h.shape == (3, 3) and not np.allclose(h, np.eye(3))


def test_gpu_script_fails_clearly_without_cuda():
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    proc = subprocess.run([sys.executable, str(BENCH / "gpu_speed.py")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no CUDA device" in proc.stderr


@pytest.mark.slow
def test_gpu_script_logic_on_cpu_quick():
    """Every part of the GPU run on tiny inputs on the CPU (a few minutes on a busy 2-core machine)."""
    proc = subprocess.run(
        [sys.executable, str(BENCH / "gpu_speed.py"), "--device", "cpu", "--quick", "--timeout", "900"],
        capture_output=True, text=True, timeout=3000,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    for part in ("train", "eval", "track"):
        line = next(ln for ln in proc.stdout.splitlines() if ln.strip().startswith(part))
        assert "not measured" not in line, line
    assert "loss/backbone" in proc.stdout and "peak RSS" in proc.stdout


def test_a_step_of_identical_view_is_timed_and_the_losses_needing_b_are_not():
    """Identical view describes no third image: the step is measured, cycle alone is ``n/a``."""
    proc = subprocess.run(
        [sys.executable, str(BENCH / "speed.py"), "--quick", "--parts", "train", "--loss", "identical",
         "--backbones", "efficientnet_lite0", "--workers", "0"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    row = next(ln for ln in proc.stdout.splitlines() if ln.startswith("| efficientnet_lite0"))
    assert "not measured" not in row and " / n/a / n/a |" in row, row
