"""benchmarks/gpu_paper.py: its whole logic on a CPU (--device cpu --quick), and its peak table."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))
spec = importlib.util.spec_from_file_location("gpu_paper", BENCH / "gpu_paper.py")
gpu_paper = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gpu_paper)


@pytest.mark.parametrize("name,card", [
    ("NVIDIA H100 80GB HBM3", "H100 SXM"),
    ("NVIDIA H100 PCIe", "H100 PCIe"),
    ("NVIDIA H100 NVL", "H100 NVL"),
    ("NVIDIA H200", "H200 / GH200"),
    ("NVIDIA A100-SXM4-80GB", "A100"),
    ("NVIDIA L40S", "L40S"),
    ("NVIDIA L4", "L4"),
])
def test_peak_table_names_the_card(name, card):
    assert gpu_paper.peak_for(name)[0] == card


def test_an_unknown_card_has_no_peak():
    assert gpu_paper.peak_for("NVIDIA GeForce RTX 4090") is None
    assert gpu_paper.peak_for("NVIDIA L40") is None  # not the L4's peak


def test_without_cuda_or_data_it_says_what_to_do(tmp_path, capsys, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert gpu_paper.main(["--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no CUDA device" in capsys.readouterr().err
    assert gpu_paper.main(["--device", "cpu", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "gpu_paper.py prepare" in capsys.readouterr().err


def test_quick_run_on_a_cpu_prints_every_part(tmp_path, capsys):
    out = tmp_path / "run"
    assert gpu_paper.main(["--device", "cpu", "--quick", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "== 1. speed" in text and "| backbone | size | step [s]" in text  # gpu_speed.py's table
    assert "== 2. training" in text and "share of bf16 peak" in text and "n/a (CPU)" in text
    assert "== 3. test" in text and "| CCL + IV (S + S) |" in text and "CCL + IV - IV continued" in text
    record = json.loads((out / "gpu_paper.json").read_text())
    iv, iv2, cclv = record["runs"]
    assert iv["steps"] == 2 and iv2["steps"] == cclv["steps"] == iv["steps"]  # the control: same steps
    assert record["flops_per_image"] > 0 and all(r["steps_per_s"] > 0 for r in record["runs"])
    assert [r["label"] for r in record["test"]] == ["IV (S)", "IV continued (S + S)", "CCL + IV (S + S)"]
    assert set(record["test"][0]["metrics"]) >= {"pck@3", "pck@5", "pck@10", "pck@25", "pck@50", "auc"}
    for name in ("iv2", "cclv"):
        conf = (out / "runs" / name / "config.yaml").read_text()
        assert str(out / "runs" / "iv" / "last.safetensors") in conf  # both from IV's weights
    assert "cycle+identical" in (out / "runs" / "cclv" / "config.yaml").read_text()
