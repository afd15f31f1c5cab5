"""Validation during training: the split, the label-free scores, keeping the best model, labels."""

from __future__ import annotations

import json
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from PIL import Image

from cyclecorr.data.folder import UnorderedImageDataset
from cyclecorr.models import load_model
from cyclecorr.train.run import train
from cyclecorr.train.validation import (
    build_triplets,
    build_validation,
    choose_score,
    label_free_scores,
    split_holdout,
    summary_sentence,
)

from train_helpers import Crash, conf_for, read_metrics, start_model


def same_weights(a: Path, b: Path) -> bool:
    sa, sb = load_model(a).state_dict(), load_model(b).state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


# -- the split ----------------------------------------------------------------------------------
@pytest.mark.parametrize("count, fraction, expected", [(100, 0.1, 10), (20, 0.1, 4), (12, 0.1, 3), (7, 0.1, 0),
                                                        (100, 0.0, 0), (40, 0.5, 20)])
def test_split_sizes(count, fraction, expected):
    train_idx, held = split_holdout(count, fraction, minimum=4, seed=0)
    assert len(held) == expected
    assert sorted(train_idx + held) == list(range(count))
    assert split_holdout(count, fraction, 4, seed=0) == (train_idx, held)  # seeded
    if expected:
        assert split_holdout(count, fraction, 4, seed=1)[1] != held


def test_split_rejects_a_bad_fraction():
    with pytest.raises(ValueError, match="validation.fraction"):
        split_holdout(10, 1.0, 4, 0)


def test_held_out_images_are_never_trained_on(photo_set, tmp_path):
    class Seen(pl.Callback):
        paths: set[str] = set()

        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            self.paths.update(batch["path_a"])
            self.paths.update(batch["path_b"])

    seen = Seen()
    train(conf_for(photo_set, tmp_path, "trainer.max_steps=6"), resume=None, extra_callbacks=[seen])
    split = json.loads((tmp_path / "split.json").read_text())
    assert len(split["validation"]) == 3 and len(split["train"]) == 9
    assert not seen.paths & set(split["validation"])
    assert seen.paths <= set(split["train"])
    assert set(split["train"]) | set(split["validation"]) == {str(p) for p in sorted(photo_set.glob("*.png"))}


# -- the scores ---------------------------------------------------------------------------------
class PositionCode(torch.nn.Module):
    """Descriptors that encode the cell's position in the image, smoothly (nearest neighbours of
    interpolated descriptors are neighbouring cells): the static-scene shortcut, made exact."""

    stride = 8

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))  # the scorer reads the device from a parameter

    def forward(self, images):
        b, _, h, w = images.shape
        ys, xs = torch.meshgrid(torch.arange(h // 8.0), torch.arange(w // 8.0), indexing="ij")
        a, c = 2.5 / (w // 8), 2.5 / (h // 8)  # less than a full turn over the image: unique codes
        code = torch.stack([torch.cos(a * xs), torch.sin(a * xs), torch.cos(c * ys), torch.sin(c * ys)])
        return torch.nn.functional.normalize(code, dim=0).expand(b, -1, -1, -1)


def test_scores_of_a_position_code_with_and_without_a_warp():
    torch.manual_seed(0)
    images = torch.rand(3, 3, 64, 96)
    off = {"affine": {"enabled": False}, "perspective": {"enabled": False}, "color": {"enabled": False}}
    scores = label_free_scores(PositionCode(), build_triplets(images, None, off, 60, seed=0), radius=8.0)
    # No augmentation: A^ = A and every image has the same codes, so every cycle closes.
    assert scores == {"cycle": 1.0, "mutual": 1.0, "identical": 1.0}  # no masks: no foreground scores
    turn = {"affine": {"degrees": 180.0, "translate": 0.0, "scale": [1.0, 1.0]}, "perspective": {"enabled": False},
            "color": {"enabled": False}}
    warped = label_free_scores(PositionCode(), build_triplets(images, None, turn, 60, seed=0), radius=8.0)
    # Rotated copies: position is no longer the content, and the scores that use A^ see it.
    assert warped["mutual"] == 1.0
    assert warped["identical"] < 0.5 and warped["cycle"] < 0.5


def test_fg_to_fg_detects_the_static_shortcut():
    """A position code sends A's object points to the same place in B: on B's object when the
    objects stand at the same place, on B's background when they moved."""
    torch.manual_seed(0)
    images = torch.rand(2, 3, 64, 64)
    off = {"affine": {"enabled": False}, "perspective": {"enabled": False}, "color": {"enabled": False}}
    same = torch.zeros(2, 1, 64, 64)
    same[:, :, :24] = 1.0  # both objects in the top rows
    moved = same.clone()
    moved[1] = moved[1].flip(1)  # B's object in the bottom rows
    stayed = label_free_scores(PositionCode(), build_triplets(images, same, off, 60, seed=0), radius=8.0)
    shortcut = label_free_scores(PositionCode(), build_triplets(images, moved, off, 60, seed=0), radius=8.0)
    assert {"fg_to_fg", "cycle_fg", "mutual_fg", "identical_fg"} <= set(stayed)
    assert stayed["fg_to_fg"] == 1.0 and shortcut["fg_to_fg"] == 0.0
    assert shortcut["cycle_fg"] == 1.0  # the cycle itself is closed all the same


# -- keeping the best ---------------------------------------------------------------------------
def test_step_zero_validation_equals_scoring_the_start(photo_set, tmp_path):
    start = start_model(tmp_path / "start.safetensors")
    conf = conf_for(photo_set, tmp_path / "run", "trainer.max_steps=2", f"init={start}")
    train(conf, resume=None)
    history = json.loads((tmp_path / "run" / "summary.json").read_text())["history"]
    assert history[0]["step"] == 0
    # The same validation built anew (it reads the run's split back) scores the start model.
    dataset = UnorderedImageDataset(photo_set, size=(64, 80))
    validation = build_validation(conf, dataset, tmp_path / "run")
    expected = label_free_scores(load_model(start), validation.triplets, validation.radius)
    for key, value in expected.items():
        assert history[0][key] == pytest.approx(value, abs=1e-6), key
    assert len(dataset.paths) == 9  # build_validation held the same three images out again


def test_a_run_made_worse_writes_the_start_and_says_so(photo_set, tmp_path):
    start = start_model(tmp_path / "start.safetensors")
    # A destructive learning rate: augmentation invariance (the identical score) falls at once.
    conf = conf_for(photo_set, tmp_path / "run", "trainer.max_steps=4", "optim.lr=0.5", f"init={start}",
                    "validation.score=identical")
    train(conf, resume=None)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["written"] == "start"
    assert summary["sentence"].startswith("training did not improve on the start")
    assert summary["last"]["value"] < summary["start"]
    assert same_weights(tmp_path / "run" / "model.safetensors", start)
    assert not same_weights(tmp_path / "run" / "last.safetensors", start)
    logged = [float(r["val/identical"]) for r in read_metrics(tmp_path / "run") if r.get("val/identical")]
    assert len(logged) == 3  # steps 0, 2, 4, in the CSV log


def test_an_improving_run_writes_a_later_step(photo_set, tmp_path):
    # A random network is far from invariant to the augmentation: identical-view training fixes that.
    conf = conf_for(photo_set, tmp_path, "trainer.max_steps=12", "trainer.batches_per_epoch=12",
                    "trainer.checkpoint_every=6", "model.pretrained=false", "validation.score=identical")
    train(conf, resume=None)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["best"]["step"] > 0 and summary["written"] == f"step {summary['best']['step']}"
    assert summary["best"]["value"] > summary["start"]
    assert "improved the identical score" in summary["sentence"]
    best = next(h for h in summary["history"] if h["step"] == summary["best"]["step"])
    assert best["identical"] == max(h["identical"] for h in summary["history"])


def test_early_stop_after_patience(photo_set, tmp_path):
    start = start_model(tmp_path / "start.safetensors")
    conf = conf_for(photo_set, tmp_path / "run", "trainer.max_steps=6", "optim.lr=0.5", "validation.patience=1",
                    f"init={start}", "validation.score=identical")
    train(conf, resume=None)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["last"]["step"] == 2  # the first validation without improvement stopped it


def test_resume_keeps_the_best_so_far(photo_set, tmp_path):
    start = start_model(tmp_path / "start.safetensors")
    conf = conf_for(photo_set, tmp_path / "run", "trainer.max_steps=6", "optim.lr=0.5", f"init={start}",
                    "validation.score=identical")
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(conf, resume=None, extra_callbacks=[Crash(3)])
    train(conf, resume="auto")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert [h["step"] for h in summary["history"]] == [0, 2, 4, 6]  # nothing scored twice, nothing lost
    assert summary["written"] == "start" and same_weights(tmp_path / "run" / "model.safetensors", start)


def test_zero_steps_writes_the_untrained_start(photo_set, tmp_path):
    """``--steps 0 --set model.head_init=pca``: the baseline to compare trained models with."""
    train(conf_for(photo_set, tmp_path, "trainer.max_steps=0", "model.head_init=pca", "model.head_init_batches=2"),
          resume=None)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["written"] == "start" and summary["sentence"].startswith("no training steps")
    assert [h["step"] for h in summary["history"]] == [0]
    assert (tmp_path / "model.safetensors").is_file()


def test_validation_off_writes_the_last_model(photo_set, tmp_path):
    train(conf_for(photo_set, tmp_path, "trainer.max_steps=2", "validation.fraction=0"), resume=None)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["written"] == "last" and not (tmp_path / "split.json").exists()
    assert same_weights(tmp_path / "model.safetensors", tmp_path / "last.safetensors")


def test_a_separate_validation_folder(photo_set, photo_folder, tmp_path):
    conf = conf_for(photo_set, tmp_path, "trainer.max_steps=2", f"validation.root={photo_folder}")
    train(conf, resume=None)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["held_out_images"] == len(list(photo_folder.glob("*.png")))
    assert not (tmp_path / "split.json").exists()  # nothing held out of the training set


def test_bad_score_names_are_errors(photo_set, tmp_path):
    with pytest.raises(ValueError, match="validation.score"):
        train(conf_for(photo_set, tmp_path, "trainer.max_steps=1", "validation.score=nope"), resume=None)
    with pytest.raises(ValueError, match="needs foreground masks"):
        train(conf_for(photo_set, tmp_path / "b", "trainer.max_steps=1", "validation.score=fg_to_fg"), resume=None)


@pytest.mark.parametrize("has_masks, labelled, expected", [
    (False, False, "start"),  # no label-free score predicted accuracy there: keep the start
    (True, False, "cycle_fg"),  # a fixed camera's masks: its selection kept better models
    (False, True, "auc"),  # labels
    (True, True, "auc"),  # labels win over masks
])
def test_auto_chooses_the_score_by_the_data_it_has(has_masks, labelled, expected):
    conf = conf_for(Path("unused"), Path("unused"), "validation.score=auto")
    assert choose_score(conf, has_masks=has_masks, labelled=labelled) == expected


def test_a_named_score_is_kept_when_its_data_are_there():
    for name, has_masks, labelled in [("cycle", False, False), ("start", False, False), ("cycle_fg", True, False),
                                      ("fg_to_fg", True, True), ("pck@10", False, True), ("auc", True, True)]:
        conf = conf_for(Path("unused"), Path("unused"), f"validation.score={name}")
        assert choose_score(conf, has_masks=has_masks, labelled=labelled) == name
    with pytest.raises(ValueError, match="'pck@10' needs labelled keypoints"):
        choose_score(conf_for(Path("u"), Path("u"), "validation.score=pck@10"), has_masks=True, labelled=False)
    with pytest.raises(ValueError, match="'identical_fg' needs foreground masks"):
        choose_score(conf_for(Path("u"), Path("u"), "validation.score=identical_fg"), has_masks=False, labelled=True)


def test_a_run_with_masks_selects_and_logs_by_cycle_fg(photo_set, tmp_path, caplog):
    masks = tmp_path / "masks"
    masks.mkdir()
    for img in photo_set.glob("*.png"):
        w, h = Image.open(img).size
        m = np.zeros((h, w), np.uint8)
        m[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = 255
        Image.fromarray(m).save(masks / img.name)
    conf = conf_for(photo_set, tmp_path / "run", "trainer.max_steps=2", "validation.score=auto")
    conf["data"]["masks"] = str(masks)
    with caplog.at_level("INFO", logger="cyclecorr.train"):
        train(conf, resume=None)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["score"] == "cycle_fg"
    assert summary["start"] == summary["history"][0]["cycle_fg"]
    assert any(r.getMessage().endswith("selecting by cycle_fg") for r in caplog.records)
    assert [h["step"] for h in summary["history"]] == [0, 2]
    assert [float(r["val/cycle_fg"]) for r in read_metrics(tmp_path / "run") if r.get("val/cycle_fg")] == \
        pytest.approx([h["cycle_fg"] for h in summary["history"]])


# -- labelled validation ------------------------------------------------------------------------
def shifted_coco(photo_folder: Path, out: Path) -> Path:
    """Two images, the second the first shifted by (12, 8) pixels, with 16 keypoints of one object."""
    out.mkdir(parents=True, exist_ok=True)
    image = np.asarray(Image.open(photo_folder / "astronaut.png").convert("RGB"))[:200, :240]
    Image.fromarray(image[8:, 12:]).save(out / "a.png")  # a = image shifted: a(x, y) = image(x + 12, y + 8)
    Image.fromarray(image[:-8, :-12]).save(out / "b.png")  # b(x, y) = image(x, y)
    xs, ys = np.meshgrid(np.linspace(30, 190, 4), np.linspace(30, 150, 4))
    pts_a = np.stack([xs.ravel(), ys.ravel()], -1)
    pts_b = pts_a + [12, 8]

    def kps(points):
        return [float(v) for x, y in points + 0.5 for v in (x, y, 2)]  # COCO: corner origin

    coco = {
        "images": [{"id": 1, "file_name": "a.png", "width": 228, "height": 192},
                   {"id": 2, "file_name": "b.png", "width": 228, "height": 192}],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "keypoints": kps(pts_a)},
                        {"id": 2, "image_id": 2, "category_id": 1, "keypoints": kps(pts_b)}],
        "categories": [{"id": 1, "name": "poster", "keypoints": [f"k{i}" for i in range(16)]}],
    }
    path = out / "annotations.json"
    path.write_text(json.dumps(coco))
    return path


def test_val_keypoints_selects_by_auc_and_logs_it(photo_set, photo_folder, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    coco = shifted_coco(photo_folder, tmp_path / "coco")
    conf = conf_for(photo_set, tmp_path / "run", "trainer.max_steps=2", f"validation.keypoints={coco}",
                    "validation.fraction=0")
    train(conf, resume=None)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["score"] == "auc"  # auto with labels: AUC over PCK@1..50
    assert all(0.0 <= h["pck@10"] <= 1.0 and 0.0 <= h["auc"] <= 1.0 for h in summary["history"])
    assert summary["start"] > 0.5  # ImageNet features find a pure shift
    logged = [float(r["val/pck@10"]) for r in read_metrics(tmp_path / "run") if r.get("val/pck@10")]
    assert logged == pytest.approx([h["pck@10"] for h in summary["history"]])
    events = EventAccumulator(str(tmp_path / "run" / "tb"), size_guidance={"images": 0})
    events.Reload()
    assert "val/heatmap" in events.Tags()["images"]


def test_summary_sentences():
    assert summary_sentence("cycle", 0.5, 0.5, 0, 0.4, 100) == (
        "training did not improve on the start by the cycle score (0.500) (last: 0.400 at step 100, in "
        "last.safetensors); wrote the start")
    assert summary_sentence("cycle", 0.5, 0.6, 50, 0.6, 50) == (
        "training improved the cycle score from 0.500 to 0.600 at step 50; wrote that model")


# -- the selection rule inside the callback ----------------------------------------------------
class ScriptedValidation:
    """A Validation whose scores come from a script (per step), on a real tiny model file."""

    @staticmethod
    def make(tmp_path, script: dict, confidence: float = 0.95):
        from types import SimpleNamespace

        from cyclecorr.models import create_model
        from cyclecorr.train.selection import PointScores
        from cyclecorr.train.validation import Validation

        class Scripted(Validation):
            def point_scores(self, model):
                values = script[self._step]
                return {"cycle": PointScores(np.asarray(values, float), np.repeat(np.arange(10), len(values) // 10))}

            def validate(self, trainer, module):
                self._step = int(trainer.global_step)
                super().validate(trainer, module)

        torch.manual_seed(0)
        module = SimpleNamespace(model=create_model("efficientnet_lite0", dim=16, pretrained=False))
        trainer = SimpleNamespace(global_step=0, loggers=[], is_global_zero=True, should_stop=False)
        return Scripted(tmp_path, "cycle", every=1, confidence=confidence), trainer, module


def test_the_kept_model_changes_only_on_a_gain_beyond_its_noise(tmp_path):
    rng = np.random.default_rng(1)
    base = rng.integers(0, 2, 200).astype(float)
    slightly = base.copy()
    slightly[np.flatnonzero(base == 0)[:2]] = 1  # +0.01: two points of 200
    much = np.maximum(base, rng.integers(0, 2, 200))  # about +0.25
    v, trainer, module = ScriptedValidation.make(tmp_path, {0: base, 1: slightly, 2: much, 3: base})
    for step in range(4):
        trainer.global_step = step
        v.validate(trainer, module)
    decisions = [h["decision"] for h in v.history]
    assert [d["replace"] for d in decisions] == [True, False, True, False]
    assert "within the noise" in decisions[1]["reason"] and decisions[1]["gain"] == pytest.approx(0.01)
    assert decisions[2]["interval"][0] > 0 and v.best["step"] == 2
    summary = v.make_summary()
    assert summary["written"] == "step 2" and summary["confidence"] == 0.95
    assert summary["validations"] == 4 and summary["seconds_per_validation"] is not None
    # with confidence 0 the first, tiny gain would have won
    v0, trainer, module = ScriptedValidation.make(tmp_path / "zero", {0: base, 1: slightly}, confidence=0.0)
    for step in range(2):
        trainer.global_step = step
        v0.validate(trainer, module)
    assert v0.best["step"] == 1


def test_a_nan_start_is_replaced_and_a_nan_candidate_never_wins(tmp_path):
    nan = np.full(100, np.nan)
    ok = np.r_[np.ones(50), np.zeros(50)]
    v, trainer, module = ScriptedValidation.make(tmp_path, {0: nan, 1: ok, 2: nan})
    for step in range(3):
        trainer.global_step = step
        v.validate(trainer, module)
    assert [h["decision"]["replace"] for h in v.history] == [True, True, False]
    assert v.best["step"] == 1


def test_a_changed_score_on_resume_rescores_the_kept_model(photo_set, tmp_path, caplog):
    import logging

    start = start_model(tmp_path / "start.safetensors")
    conf = conf_for(photo_set, tmp_path / "run", "trainer.max_steps=6", "optim.lr=0.5", f"init={start}",
                    "validation.score=identical")
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(conf, resume=None, extra_callbacks=[Crash(3)])
    conf["validation"]["score"] = "cycle"
    with caplog.at_level(logging.INFO, logger="cyclecorr.train"):
        train(conf, resume="auto")
    messages = [r.getMessage() for r in caplog.records]
    line = next(m for m in messages if m.startswith("re-scored the kept model"))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["score"] == "cycle" and "by cycle" in line
    # every decision after the resume was made against the re-scored kept model, by cycle
    later = [h for h in summary["history"] if h["step"] > 2]
    assert later and all("decision" in h and "cycle" in h for h in later)
    # the kept model re-scored is the same model on the same triplets: its cycle score then
    import re

    step, value = re.search(r"\(step (\d+)\) by cycle: ([0-9.]+)", line).groups()
    before = next(h for h in summary["history"] if h["step"] == int(step))
    assert float(value) == pytest.approx(before["cycle"], abs=1e-4)


def test_labelled_images_are_never_trained_on(photo_set, tmp_path):
    """A labels file elsewhere names three training images: by a bare name (its copy lies beside
    the file, as a CVAT export's does), by a relative and by an absolute path. All three are taken
    out of training and named in split.json; the held-out split comes from the rest."""
    import os
    import shutil

    from cyclecorr.train.validation import annotated_images

    class Seen(pl.Callback):
        paths: set[str] = set()

        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            self.paths.update(batch["path_a"])
            self.paths.update(batch["path_b"])

    labels = tmp_path / "labels"
    (labels / "images").mkdir(parents=True)
    shutil.copy(photo_set / "astronaut-0.png", labels / "images" / "astronaut-0.png")
    names = ["astronaut-0.png", os.path.relpath(photo_set / "coffee-1.png", labels), str(photo_set / "chelsea-2.png")]
    coco = {"images": [{"id": i, "file_name": n} for i, n in enumerate(names)],
            "annotations": [{"id": i, "image_id": i, "category_id": 1, "keypoints": [20.5, 30.5, 2, 60.5, 40.5, 2]}
                            for i in range(3)],
            "categories": [{"id": 1, "name": "object", "keypoints": ["a", "b"]}]}
    (labels / "labels.json").write_text(json.dumps(coco))
    expected = {str(photo_set / n) for n in ("astronaut-0.png", "coffee-1.png", "chelsea-2.png")}
    paths = sorted(photo_set.glob("*.png"))
    assert {str(paths[i]) for i in annotated_images(paths, labels / "labels.json")} == expected

    seen = Seen()
    conf = conf_for(photo_set, tmp_path / "run", "trainer.max_steps=2", f"validation.keypoints={labels / 'labels.json'}")
    train(conf, resume=None, extra_callbacks=[seen])
    split = json.loads((tmp_path / "run" / "split.json").read_text())
    assert set(split["annotated"]) == expected
    assert not set(split["train"]) & expected and not set(split["validation"]) & expected
    assert len(split["train"]) + len(split["validation"]) == 9
    assert seen.paths and not seen.paths & expected


def test_labelled_images_are_never_pasted_into_collages(photo_set, tmp_path):
    """Collage training (crops cut from an image folder by its masks) with labelled validation:
    the crops of the labelled images are left out of training and the images named in split.json;
    the run selects by the labels (AUC)."""
    from cyclecorr.data.collage import CollageDataset
    from cyclecorr.train.validation import build_validation

    images, masks = tmp_path / "frames" / "images", tmp_path / "frames" / "masks"
    images.mkdir(parents=True)
    masks.mkdir()
    for path in sorted(photo_set.glob("*.png")):
        image = Image.open(path)
        image.save(images / path.name)
        mask = np.zeros((image.height, image.width), np.uint8)
        mask[image.height // 4: image.height // 2, image.width // 4: image.width // 2] = 255
        Image.fromarray(mask).save(masks / path.name)
    labelled = ["coffee-1.png", "chelsea-2.png"]
    coco = {"images": [{"id": i, "file_name": str(images / n)} for i, n in enumerate(labelled)],
            "annotations": [{"id": i, "image_id": i, "category_id": 1, "keypoints": [20.5, 30.5, 2, 60.5, 40.5, 2]}
                            for i in range(2)],
            "categories": [{"id": 1, "name": "object", "keypoints": ["a", "b"]}]}
    (tmp_path / "labels.json").write_text(json.dumps(coco))
    conf = conf_for(images, tmp_path / "run", "data.kind=collage", f"data.collage.conf.mask_dir={masks}",
                    "loss.name=distributional", f"validation.keypoints={tmp_path / 'labels.json'}")
    dataset = CollageDataset(images, size=(64, 80), num_points=16, length=4, conf={"mask_dir": str(masks)})
    assert len(dataset.paths) == 12 and len(dataset.crops) == 12
    validation = build_validation(conf, dataset, tmp_path / "run")
    assert validation is not None and validation.score == "auc"
    assert {p.name for p in dataset.paths} == {p.name for p in photo_set.glob("*.png")} - set(labelled)
    assert len(dataset.crops) == 10 and not {c.image_path.name for c in dataset.crops} & set(labelled)
    assert dataset[0]["valid"].any()  # still draws items (the object index was rebuilt)
    split = json.loads((tmp_path / "run" / "split.json").read_text())
    assert {Path(p).name for p in split["annotated"]} == set(labelled)


def test_validation_keeps_frozen_batchnorm_frozen(photo_set, tmp_path):
    """model.freeze_batchnorm with a validation after every step: the BatchNorm statistics of the
    last model are the start's (a validation that restored the network with ``train()`` would put
    the BatchNorm layers back in training mode, and the next steps would move their statistics)."""
    from safetensors.torch import load_file

    conf = conf_for(photo_set, tmp_path / "run", "trainer.max_steps=3", "validation.every=1",
                    "validation.save_models=true", "model.freeze_batchnorm=true", "model.head_init=pca")
    train(conf, resume=None)
    start = load_file(tmp_path / "run" / "validation" / "step=0.safetensors")
    last = load_file(tmp_path / "run" / "last.safetensors")
    stats = [k for k in start if k.endswith(("running_mean", "running_var"))]
    assert stats and all(torch.equal(start[k], last[k]) for k in stats)
    assert any(not torch.equal(start[k], last[k]) for k in start if k.endswith("weight"))  # it did train
