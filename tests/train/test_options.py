"""The training options beyond the paper together: default training unchanged by them, and a
killed run with all of them on resumes exactly."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cyclecorr.train.run import train

from train_helpers import Crash, conf_for, read_metrics


def column(rows, key):
    return [float(r[key]) for r in rows if r.get(key) not in (None, "")]


# -- default training unchanged ----------------------------------------------------------------
# train/loss of the first three steps of conf_for(photo_set, ...) runs, measured on this code base
# before the options existed (CPU, 2 threads). Any change of the default step (an extra random draw,
# another B, another loss term) moves these by far more than the tolerance, which only allows for
# other CPUs' rounding.
BEFORE = {
    "cycle": [4.553023815155029, 3.701150417327881, 9.095041275024414],
    "cycle+identical": [5.614504337310791, 4.638198375701904, 9.761762619018555],
}


@pytest.mark.parametrize("loss, sets", [
    ("cycle", []),
    ("cycle+identical", ["anchor.weight=0", "teacher.ema=0", "pairing.mode=random"]),
])
def test_default_training_is_unchanged_by_the_options(photo_set, tmp_path, loss, sets):
    train(conf_for(photo_set, tmp_path, f"loss.name={loss}", "trainer.max_steps=3", *sets), resume=None)
    losses = column(read_metrics(tmp_path), "train/loss")
    assert losses == pytest.approx(BEFORE[loss], rel=1e-4)
    assert not column(read_metrics(tmp_path), "train/anchor")
    assert not (tmp_path / "neighbours.json").exists()
    state = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    assert all(k.startswith("model.") for k in state)


def run_state(out: Path) -> dict[str, torch.Tensor]:
    return torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]


def test_a_killed_run_with_every_option_resumes_exactly(photo_set, tmp_path, monkeypatch):
    sets = ("loss.name=cycle", "trainer.max_steps=4", "anchor.weight=0.5", "teacher.ema=0.9", "pairing.mode=retrieval",
            "pairing.k=3")
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    train(conf_for(photo_set, whole, *sets), resume=None)
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(conf_for(photo_set, killed, *sets), resume=None, extra_callbacks=[Crash(3, "simulated kill")])
    written = (killed / "neighbours.json").read_text()
    assert written == (whole / "neighbours.json").read_text()
    record = json.loads(written)
    assert record["k"] == 3 and all(len(row) == 3 for row in record["neighbours"])
    split = json.loads((whole / "split.json").read_text())
    assert record["paths"] == split["train"]  # held-out images are never candidates

    def no_describing(*args, **kwargs):
        raise AssertionError("a resumed run must read neighbours.json, not describe the images anew")

    monkeypatch.setattr("cyclecorr.train.pairing.global_descriptors", no_describing)
    train(conf_for(photo_set, killed, *sets), resume="auto")
    a, b = run_state(whole), run_state(killed)
    assert a.keys() == b.keys() and any(k.startswith("teacher_net.") for k in a)
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert (killed / "neighbours.json").read_text() == written
    (killed / "neighbours.json").unlink()
    with pytest.raises(ValueError, match="neighbours.json is missing"):
        train(conf_for(photo_set, killed, *sets, "trainer.max_steps=5"), resume="auto")
