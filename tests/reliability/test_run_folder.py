"""What a run folder holds must be true: a validation folder that is the training folder, a
``split.json`` of other data or cut short, a deleted ``model.safetensors``, a fresh start over an
earlier run's checkpoints and the temporary files of a killed write each end in one line naming
the file or option (or are cleaned), never in a silently wrong run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_hostile_inputs import one_error

TINY = ["--recipe", "none", "--backbone", "timm:mobilenetv3_small_050", "--set", "model.pretrained=false",
        "--set", "model.head.hidden_dim=8", "--size", "32", "32", "--batch-size", "2", "--batches-per-epoch", "2",
        "--set", "data.num_workers=0", "--set", "trainer.checkpoint_every=1", "--set", "trainer.progress_bar=false",
        "--set", "validation.points=16"]


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("photos")
    rng = np.random.default_rng(3)
    for i in range(12):
        small = rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)
        big = np.asarray(Image.fromarray(small).resize((64, 48), Image.BILINEAR)).astype(np.int16)
        big += rng.integers(-40, 40, big.shape, dtype=np.int16)
        Image.fromarray(big.clip(0, 255).astype(np.uint8)).save(folder / f"p{i:02d}.png")
    return folder


@pytest.fixture(scope="module")
def finished(photos, tmp_path_factory):
    """A finished 2-step run, and where its training checkpoints were staged while being written."""
    import torch

    from cyclecorr.cli import main

    run = tmp_path_factory.mktemp("finished") / "run"
    (run / "validation").mkdir(parents=True)
    stale = [run / "checkpoints" / ".step=7.ckpt.tmp", run / ".split.json.tmp", run / "validation" / ".x.safetensors.tmp"]
    for path in stale:  # left behind by a killed write of an earlier start
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"partial")
    staged = []
    real = torch.save

    def save(obj, f, *args, **kwargs):
        staged.append(getattr(f, "name", type(f).__name__))
        return real(obj, f, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(torch, "save", save)
        assert main(["train", "--data", str(photos), "--out", str(run), "--steps", "2", *TINY]) == 0
    return run, staged, stale


def test_checkpoints_are_staged_in_the_run_folder_and_stale_temporaries_removed(finished):
    run, staged, stale = finished
    assert staged and all(Path(name).parent == run / "checkpoints" and Path(name).name.startswith(".")
                          and name.endswith(".ckpt.tmp") for name in staged), staged
    assert not any(path.exists() for path in stale)
    assert not list(run.rglob("*.tmp"))


def test_a_deleted_model_is_named_not_reported_written(finished, cli, photos, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(finished[0], run)
    (run / "model.safetensors").unlink()
    code, out, err = cli("train", "--data", photos, "--out", run, "--steps", "3", *TINY)
    assert "model written" not in out
    if code == 0:  # written again
        assert (run / "model.safetensors").is_file()
    else:
        assert code == 1
        one_error(err, "train", str(run / "model.safetensors"), "is missing", "last.safetensors", "another --out")


def test_a_missing_best_model_is_written_again_from_its_copy(finished, cli, photos, tmp_path):
    from cyclecorr.train.run import restore_missing_model

    run = tmp_path / "run"
    shutil.copytree(finished[0], run)
    (run / "validation" / "step=0.safetensors").write_bytes((run / "model.safetensors").read_bytes())
    (run / "model.safetensors").unlink()
    assert json.loads((run / "summary.json").read_text())["best"]["step"] == 0
    assert restore_missing_model(run) == run / "model.safetensors" and (run / "model.safetensors").is_file()


def test_resume_none_over_an_earlier_run_is_refused(finished, cli, photos, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(finished[0], run)
    code, _, err = cli("train", "--data", tmp_path / "not-scanned", "--out", run, "--resume", "none", *TINY)
    assert code == 1
    one_error(err, "train", "--out", str(run), "checkpoints of an earlier run", "last.ckpt", "another --out",
              "--resume auto")


@pytest.mark.parametrize("where", ["same", "inside"])
def test_a_validation_folder_that_is_the_training_folder(cli, photos, tmp_path, where):
    val = photos if where == "same" else photos / "sub"
    code, _, err = cli("train", "--data", photos, "--val", val, "--out", tmp_path / "run", *TINY)
    assert code == 1
    one_error(err, "train", "--val", str(val), "training folder", "--val-fraction")


def test_a_split_file_of_other_images_is_named(cli, photos, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "split.json").write_text(json.dumps({"validation": ["/elsewhere/a.png", "/elsewhere/b.png"]}))
    code, _, err = cli("train", "--data", photos, "--out", run, *TINY)
    assert code == 1
    one_error(err, "train", str(run / "split.json"), "not in the training data", "/elsewhere/a.png", "delete")


def test_a_truncated_split_file_is_named(finished, cli, photos, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(finished[0], run)
    text = (run / "split.json").read_text()
    (run / "split.json").write_text(text[: len(text) // 2])
    code, _, err = cli("train", "--data", photos, "--out", run, "--steps", "3", *TINY)
    assert code == 1
    one_error(err, "train", str(run / "split.json"), "cannot read", "delete it")
