"""Short real training runs on real photos (CPU, small images, tens of steps)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch

from cyclecorr.models import load_model
from cyclecorr.train.config import build_config, parse_override
from cyclecorr.train.run import train

from train_helpers import Crash, read_metrics


def tiny_conf(data: Path, out: Path, **sets) -> dict:
    overrides = [
        "data.size=[96, 128]", "data.num_workers=0", "trainer.batch_size=2", "trainer.batches_per_epoch=30",
        "trainer.epochs=1", "trainer.log_every=1", "trainer.progress_bar=false", "sampling.num_points=100",
        "optim.lr=1.0e-3", "loss.name=identical",
    ] + [f"{k}={v}" for k, v in sets.items()]
    conf = build_config("cpu", [parse_override(o) for o in overrides])
    conf["data"]["root"] = str(data)
    conf["out"] = str(out)
    return conf


def column(rows, key):
    return [float(r[key]) for r in rows if r.get(key) not in (None, "")]


@pytest.fixture(scope="module")
def identical_run(photo_folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("identical")
    torch.manual_seed(0)
    model_path = train(tiny_conf(photo_folder, out), resume=None)
    return out, model_path


def test_identical_view_training_lowers_the_loss(identical_run):
    out, model_path = identical_run
    errors = column(read_metrics(out), "train/error")
    assert len(errors) >= 25
    first, last = sum(errors[:5]) / 5, sum(errors[-5:]) / 5
    assert last < 0.7 * first, (first, last)
    model = load_model(model_path)  # the exported network loads without training code
    assert model.dim == 64


def test_cycle_run_from_identical_model_logs_kept_fraction_and_variances(identical_run, photo_folder, tmp_path):
    _, model_path = identical_run
    conf = tiny_conf(photo_folder, tmp_path, **{"loss.name": "cycle", "trainer.batches_per_epoch": 4})
    conf["init"] = str(model_path)
    cycle_path = train(conf, resume=None)
    rows = read_metrics(tmp_path)
    kept = column(rows, "train/kept_fraction")
    assert kept and all(abs(k - 0.35) < 0.02 for k in kept)
    assert all(v > 0 for v in column(rows, "train/variance"))
    assert column(rows, "train/weight")
    # The run learned something: the trained parameters moved away from the identical-view start
    # (a run whose optimizer does nothing would only change BatchNorm's running statistics).
    start, end = load_model(model_path).state_dict(), load_model(cycle_path).state_dict()
    names = [k for k, v in start.items() if v.is_floating_point() and "running_" not in k]
    moved = sum(float((end[k] - start[k]).pow(2).sum()) for k in names) ** 0.5
    size = sum(float(start[k].pow(2).sum()) for k in names) ** 0.5
    assert moved > 1e-3 * size, (moved, size)


class Record(pl.Callback):
    def on_train_start(self, trainer, module):
        self.start_step = trainer.global_step
        self.start_weights = {k: v.clone() for k, v in module.model.state_dict().items()}


def test_killed_run_resumes_at_its_last_checkpoint(photo_folder, tmp_path):
    conf = tiny_conf(photo_folder, tmp_path, **{"trainer.max_steps": 5, "trainer.checkpoint_every": 2})
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(conf, resume=None, extra_callbacks=[Crash(at_step=3)])
    saved = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert saved["global_step"] == 2
    record = Record()
    train(conf, resume="auto", extra_callbacks=[record])
    assert record.start_step == 2
    for key, value in saved["state_dict"].items():
        if key.startswith("model."):
            assert torch.equal(record.start_weights[key[len("model."):]], value), key
    final = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert final["global_step"] == 5
    # The logs of both segments survive the restart.
    assert len(list((tmp_path / "csv").glob("version_*/metrics.csv"))) == 2


def test_non_finite_loss_skips_the_step(photo_folder, tmp_path, monkeypatch):
    from cyclecorr.losses.identical import IdenticalViewLoss

    original = IdenticalViewLoss.forward
    calls = {"n": 0}

    def poisoned(self, data):
        out = original(self, data)
        calls["n"] += 1
        return out._replace(loss=out.loss * float("nan")) if calls["n"] == 2 else out

    monkeypatch.setattr(IdenticalViewLoss, "forward", poisoned)
    conf = tiny_conf(photo_folder, tmp_path, **{"trainer.max_steps": 3})
    train(conf, resume=None)
    model = load_model(tmp_path / "model.safetensors")
    assert all(torch.isfinite(p).all() for p in model.parameters())
    skipped = column(read_metrics(tmp_path), "train/skipped_steps")
    assert max(skipped) == 1


def test_corrupt_images_are_skipped_and_counted(tmp_path, photo_folder, caplog):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(photo_folder, data)
    (data / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    conf = tiny_conf(data, tmp_path / "run", **{"trainer.max_steps": 2})
    with caplog.at_level("WARNING"):
        train(conf, resume=None)
    assert "broken.jpg" in caplog.text
    assert max(column(read_metrics(tmp_path / "run"), "train/skipped_images")) == 1


def test_bad_data_gives_clear_errors(tmp_path, photo_folder):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="0 images"):
        train(tiny_conf(empty, tmp_path / "o1"), resume=None)
    one = tmp_path / "one"
    one.mkdir()
    (one / "a.png").write_bytes((photo_folder / "coffee.png").read_bytes())
    with pytest.raises(ValueError, match="one image|1 image|two"):
        train(tiny_conf(one, tmp_path / "o2"), resume=None)
    with pytest.raises(ValueError, match="does not fit"):
        train(tiny_conf(photo_folder, tmp_path / "o3", **{"loss.name": "distributional"}), resume=None)


def test_ddp_on_cpu_with_two_processes(photo_folder, tmp_path):
    cmd = [
        sys.executable, "-m", "cyclecorr.cli", "train", "--config", "cpu", "--data", str(photo_folder),
        "--out", str(tmp_path), "--loss", "identical", "--size", "64", "96", "--steps", "3", "--batch-size", "2",
        "--accelerator", "cpu", "--devices", "2", "--strategy", "ddp", "--resume", "none",
        "--set", "data.num_workers=0", "--set", "sampling.num_points=50", "--set", "trainer.progress_bar=false",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "model.safetensors").exists()
    final = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert final["global_step"] == 3


def test_foreground_sampling_and_background_randomisation_in_training(photo_folder, tmp_path):
    """With masks: the configured share of points on the foreground, fg diagnostics logged, and the
    foreground cycle restricts the foreground points."""
    import numpy as np
    from PIL import Image

    masks = tmp_path / "masks"
    masks.mkdir()
    for img in photo_folder.glob("*.png"):
        w, h = Image.open(img).size
        m = np.zeros((h, w), np.uint8)
        m[h // 3 : h // 2, w // 3 : w // 2] = 255  # a small foreground region (~3% of the image)
        Image.fromarray(m).save(masks / img.name)
    conf = tiny_conf(photo_folder, tmp_path / "run", **{
        "loss.name": "cycle+identical", "trainer.max_steps": 3, "sampling.foreground_fraction": 0.8,
        "background.randomize": 1.0, "background.foreground_cycle": True,
    })
    conf["data"]["masks"] = str(masks)
    train(conf, resume=None)
    rows = read_metrics(tmp_path / "run")
    sampled = column(rows, "train/fg/sampled_fraction")
    assert sampled and all(s >= 0.75 for s in sampled)  # 80% drawn on foreground (+ a few by chance)
    assert column(rows, "train/fg/kept_fraction") and column(rows, "train/fg/variance_fg")
    assert column(rows, "train/cycle/kept_fraction") and column(rows, "train/identical/error")
    restricted = column(rows, "train/cycle/restricted_fraction")
    assert restricted and all(0.5 <= r <= 1.0 for r in restricted)  # fg points of A whose B shows foreground


def test_foreground_cells_pool_and_dilate():
    from cyclecorr.train.module import foreground_cells

    mask = torch.zeros(1, 1, 48, 64)
    mask[0, 0, 17, 30] = 1.0  # one pixel in cell (row 2, col 3) of a stride-8 map
    cells = foreground_cells(mask, (6, 8), dilation=0)
    assert cells.shape == (1, 6, 8) and cells.dtype == torch.bool
    assert cells.sum() == 1 and cells[0, 2, 3]
    grown = foreground_cells(mask, (6, 8), dilation=1)
    assert grown.sum() == 9 and grown[0, 1:4, 2:5].all()


def test_supervised_training_on_collage_scenes(photo_folder, tmp_path):
    """The collage baseline trains through the same entry point (distributional loss)."""
    import numpy as np
    from PIL import Image

    root = tmp_path / "objects"
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    for img in sorted(photo_folder.glob("*.png"))[:4]:
        w, h = Image.open(img).size
        m = np.zeros((h, w), np.uint8)
        m[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = 255
        Image.open(img).save(root / "images" / img.name)
        Image.fromarray(m).save(root / "masks" / img.name)
    conf = tiny_conf(root, tmp_path / "run", **{"loss.name": "distributional", "data.kind": "collage", "trainer.max_steps": 2})
    train(conf, resume=None)
    errors = column(read_metrics(tmp_path / "run"), "train/error")
    assert errors and all(np.isfinite(errors))


def test_pca_head_and_frozen_batchnorm_in_training(photo_folder, tmp_path, caplog):
    """model.head_init=pca sets the head before step 0; freeze_batchnorm keeps BN statistics."""
    from cyclecorr.models import create_model

    conf = tiny_conf(photo_folder, tmp_path / "run", **{
        "model.head_init": "pca", "model.head_init_batches": 2, "model.freeze_batchnorm": "true",
        "trainer.batches_per_epoch": 3,
    })
    reference = create_model("efficientnet_lite0", pretrained=True).state_dict()
    with caplog.at_level("INFO", logger="cyclecorr.train"):
        model = load_model(train(conf, resume=None))
    assert any("head initialised from PCA" in r.getMessage() for r in caplog.records)
    state = model.state_dict()
    stats = [k for k in reference if k.endswith(("running_mean", "running_var"))]
    assert stats and all(torch.equal(state[k], reference[k]) for k in stats)  # frozen
    weights = [k for k in reference if k.startswith("backbone.") and k.endswith("weight") and "bn" not in k]
    assert any(not torch.equal(state[k], reference[k]) for k in weights)  # the rest trained
    with pytest.raises(ValueError, match="head_init must be random or pca"):
        train(tiny_conf(photo_folder, tmp_path / "bad", **{"model.head_init": "svd"}), resume=None)


def test_frozen_fraction_keeps_early_layers(photo_folder, tmp_path):
    from cyclecorr.models import create_model

    conf = tiny_conf(photo_folder, tmp_path / "run", **{"model.frozen_fraction": 0.6, "trainer.batches_per_epoch": 3})
    reference = create_model("efficientnet_lite0", pretrained=True).state_dict()
    state = load_model(train(conf, resume=None)).state_dict()
    names = [k for k, _ in create_model("efficientnet_lite0", pretrained=True).backbone.named_parameters()]
    count = round(0.6 * len(names))
    early, late = [f"backbone.{k}" for k in names[:count]], [f"backbone.{k}" for k in names[count:]]
    assert all(torch.equal(state[k], reference[k]) for k in early)
    assert any(not torch.equal(state[k], reference[k]) for k in late)


def test_augmentation_settings_reach_the_pair_augmentation():
    """augment.* overrides every PairAugmentation setting (and typos are errors)."""
    from cyclecorr.geometry.augment import PairAugmentation

    conf = build_config("cpu", [parse_override("augment.affine.degrees=180"), parse_override("augment.perspective.p=0")])
    aug = PairAugmentation(conf["augment"])
    assert aug.conf["affine"]["degrees"] == 180 and aug.conf["perspective"]["p"] == 0
    assert aug.conf["affine"]["scale"] == [0.8, 1.2]  # the defaults stay
    with pytest.raises(KeyError, match="degres"):
        build_config("cpu", [parse_override("augment.affine.degres=180")])


def test_presets_layer_in_order():
    """--config cpu --config fixed-camera: the CPU preset with the static-background remedies."""
    conf = build_config(["cpu", "fixed-camera"])
    assert conf["model"]["backbone"] == "efficientnet_lite0" and conf["optim"]["lr"] == 3e-4
    assert conf["background"]["randomize"] == 0.5 and conf["sampling"]["foreground_fraction"] == 0.8
    assert conf["augment"]["affine"]["degrees"] == 180 and conf["model"]["head_init"] == "pca"
    assert build_config(["fixed-camera", "cpu"])["model"]["backbone"] == "efficientnet_lite0"
    assert build_config("cpu") == build_config(["cpu"])
    with pytest.raises(FileNotFoundError, match="presets"):
        build_config(["cpu", "no-such-preset"])
