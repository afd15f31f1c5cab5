"""A killed run resumes exactly: from the newest valid checkpoint, with the same data and draws."""

from __future__ import annotations

import json

import pytest
import torch

from cyclecorr.models import load_model
from cyclecorr.train.run import train

from train_helpers import Crash, conf_for


def weights(path):
    return load_model(path).state_dict()


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def uninterrupted(photo_set, tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    train(conf_for(photo_set, out, "trainer.max_steps=6"), resume=None)
    return out


@pytest.mark.parametrize("position", ["after a checkpoint", "between step=N.ckpt and last.ckpt", "during a write"])
def test_killed_run_ends_with_the_weights_of_an_uninterrupted_one(photo_set, uninterrupted, tmp_path, position,
                                                                 caplog):
    conf = conf_for(photo_set, tmp_path, "trainer.max_steps=6")
    kill_at = 5 if position == "during a write" else 3
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(conf, resume=None, extra_callbacks=[Crash(kill_at, "simulated kill")])
    ckpts = tmp_path / "checkpoints"
    if position == "between step=N.ckpt and last.ckpt":
        (ckpts / "last.ckpt").unlink()  # the kill came before last.ckpt was (first) written
    if position == "during a write":
        data = (ckpts / "last.ckpt").read_bytes()
        (ckpts / "last.ckpt").write_bytes(data[: len(data) // 3])  # half-written file
    (tmp_path / ".model.safetensors.tmp").write_bytes(b"partial")  # an interrupted atomic write
    with caplog.at_level("WARNING"):
        train(conf, resume="auto")
    if position == "during a write":
        assert "skipping checkpoint" in caplog.text and "last.ckpt" in caplog.text
    assert not list(tmp_path.glob(".*.tmp")) and not list(ckpts.glob(".*.tmp"))
    assert_same(weights(tmp_path / "last.safetensors"), weights(uninterrupted / "last.safetensors"))
    resumed = json.loads((tmp_path / "summary.json").read_text())
    whole = json.loads((uninterrupted / "summary.json").read_text())
    assert resumed["history"] == whole["history"]  # validation scores, step by step, as without the kill


def test_a_finished_run_continues_to_a_larger_length_and_refuses_a_smaller(photo_set, uninterrupted, tmp_path):
    train(conf_for(photo_set, tmp_path, "trainer.max_steps=4"), resume=None)
    train(conf_for(photo_set, tmp_path, "trainer.max_steps=6"), resume="auto")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["last"]["step"] == 6
    saved = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert saved["global_step"] == 6
    with pytest.raises(ValueError, match="past the requested 5 steps"):
        train(conf_for(photo_set, tmp_path, "trainer.max_steps=5"), resume="auto")
    with pytest.raises(ValueError, match="already finished"):
        train(conf_for(photo_set, tmp_path, "trainer.max_steps=6"), resume="auto")


def test_a_checkpoint_that_is_not_written_is_an_error(photo_set, tmp_path, monkeypatch):
    """Lightning reports a failed checkpoint write only as a log line; the run must stop instead."""
    from cyclecorr.train.callbacks import RunFolderCheckpointIO

    monkeypatch.setattr(RunFolderCheckpointIO, "save_checkpoint", lambda self, *a, **k: None)  # the write "fails"
    with pytest.raises(OSError, match="could not write the training checkpoint"):
        train(conf_for(photo_set, tmp_path, "trainer.max_steps=4"), resume=None)


class NoCorrespondences(torch.utils.data.Dataset):
    """Supervised items whose points are all invalid (e.g. depth without any valid pixel)."""

    def __len__(self):
        return 64

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(i)
        return {"image_a": torch.rand(3, 64, 80, generator=g), "image_b": torch.rand(3, 64, 80, generator=g),
                "points_a": torch.zeros(16, 2), "points_b": torch.zeros(16, 2), "valid": torch.zeros(16, dtype=torch.bool)}


def test_supervised_training_without_a_single_correspondence_is_an_error(tmp_path):
    conf = conf_for(tmp_path, tmp_path / "run", "loss.name=distributional", "data.kind=correspondences",
                    "trainer.max_steps=30", "trainer.batches_per_epoch=30")
    with pytest.raises(ValueError, match="hold no valid correspondence"):
        train(conf, resume=None, dataset=NoCorrespondences())
