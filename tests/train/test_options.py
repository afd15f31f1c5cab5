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
# The options at their neutral values must leave the default step exactly as it is: a run with them
# and a run without them, in the same process from the same seed, give the same losses and weights.
# (Compared within one process, not against recorded numbers: those differ between CPUs by rounding.)
NEUTRAL = ["anchor.weight=0", "teacher.ema=0", "pairing.mode=random"]


@pytest.mark.parametrize("loss", ["cycle", "cycle+identical"])
def test_default_training_is_unchanged_by_the_options(photo_set, tmp_path, loss):
    plain, neutral = tmp_path / "plain", tmp_path / "neutral"
    train(conf_for(photo_set, plain, f"loss.name={loss}", "trainer.max_steps=3"), resume=None)
    train(conf_for(photo_set, neutral, f"loss.name={loss}", "trainer.max_steps=3", *NEUTRAL), resume=None)
    losses = column(read_metrics(plain), "train/loss")
    assert len(losses) == 3
    assert column(read_metrics(neutral), "train/loss") == pytest.approx(losses, rel=1e-6)
    for out in (plain, neutral):
        assert not column(read_metrics(out), "train/anchor")
        assert not (out / "neighbours.json").exists()
    a, b = run_state(plain), run_state(neutral)
    assert a.keys() == b.keys() and all(k.startswith("model.") for k in a)
    for key in a:
        assert torch.allclose(a[key], b[key], rtol=1e-5, atol=1e-7), key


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
