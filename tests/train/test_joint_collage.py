"""joint_collage.weight: collages of the training frames' objects beside the unordered loss, in
one step: the checks of the option, the frames they are cut from, the term's effect, exact resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from cyclecorr.conf import ConfigValueError
from cyclecorr.train.config import build_config, parse_override
from cyclecorr.train.datasets import JointCollages, build_dataset, with_joint_collages
from cyclecorr.train.run import train

from train_helpers import Crash, conf_for, read_metrics


@pytest.fixture(scope="module")
def masks(photo_set, tmp_path_factory) -> Path:
    """A foreground mask per photo_set image: a centred box of half its size (the "object")."""
    out = tmp_path_factory.mktemp("photo_masks")
    for image in sorted(photo_set.glob("*.png")):
        w, h = Image.open(image).size
        mask = np.zeros((h, w), np.uint8)
        mask[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = 255
        Image.fromarray(mask).save(out / image.name)
    return out


def joint_conf(photo_set: Path, masks: Path, out: Path, *sets: str) -> dict:
    conf = conf_for(photo_set, out, "loss.name=cycle+identical", *sets)
    conf["data"]["masks"] = str(masks)
    return conf


def state(out: Path) -> dict[str, torch.Tensor]:
    return torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]


@pytest.mark.parametrize(("sets", "match"), [
    (["joint_collage.weight=-1"], "joint_collage.weight: -1.0 is out of range"),
    (["joint_collage.weight=1", "data.kind=collage", "loss.name=distributional"], "adds collages to a run on unordered"),
    (["joint_collage.weight=1", "loss.name=distributional"], "adds collages to a run on unordered"),
])
def test_the_option_is_checked_where_the_config_is_built(sets, match):
    with pytest.raises(ConfigValueError, match=match):
        build_config("cpu", [parse_override(s) for s in ["loss.name=cycle", *sets]])


def test_off_the_dataset_is_the_frames_alone_and_on_it_needs_masks(photo_set, masks, tmp_path):
    conf = joint_conf(photo_set, masks, tmp_path / "r")
    dataset = build_dataset(conf)
    assert with_joint_collages(conf, dataset) is dataset
    on = conf_for(photo_set, tmp_path / "r", "loss.name=cycle", "joint_collage.weight=1")  # no data.masks
    with pytest.raises(ValueError, match="set data.masks"):
        with_joint_collages(on, build_dataset(on))


def test_collages_are_cut_only_from_the_frames_the_run_trains_on(photo_set, masks, tmp_path):
    conf = joint_conf(photo_set, masks, tmp_path / "r", "joint_collage.weight=0.5")
    dataset = build_dataset(conf)
    dataset.keep_images(range(8))  # as a validation split (or --val-keypoints) takes 4 of the 12 out
    joint = with_joint_collages(conf, dataset)
    assert isinstance(joint, JointCollages) and len(joint) == len(dataset)
    assert {Path(p).resolve() for p in joint.collages.paths} == {Path(p).resolve() for p in dataset.paths}
    item = joint[3]
    assert item["image_a"].shape == item["collage"]["image_a"].shape == (3, 64, 80)
    assert bool(item["collage"]["valid"].any())
    assert torch.equal(joint[3]["collage"]["points_a"], item["collage"]["points_a"])  # by index: resumable


def test_the_term_trains_and_a_killed_run_resumes_exactly(photo_set, masks, tmp_path):
    sets = ("trainer.max_steps=4", "joint_collage.weight=1.0")
    plain, whole, killed = tmp_path / "plain", tmp_path / "whole", tmp_path / "killed"
    train(joint_conf(photo_set, masks, plain, "trainer.max_steps=4"), resume=None)
    train(joint_conf(photo_set, masks, whole, *sets), resume=None)
    collage = [float(r["train/collage"]) for r in read_metrics(whole) if r.get("train/collage")]
    assert len(collage) == 4 and all(np.isfinite(collage)) and min(collage) > 0
    assert not [r for r in read_metrics(plain) if r.get("train/collage")]
    a, b = state(plain), state(whole)
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the term changes the weights
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(joint_conf(photo_set, masks, killed, *sets), resume=None, extra_callbacks=[Crash(3, "simulated kill")])
    train(joint_conf(photo_set, masks, killed, *sets), resume="auto")
    b, c = state(whole), state(killed)
    assert b.keys() == c.keys()
    for key in b:
        assert torch.equal(b[key], c[key]), key
