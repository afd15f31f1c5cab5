"""The recipe from the data: fixed-camera folders train with masks and the fixed-camera preset."""

from __future__ import annotations

import json

import cv2
import pytest
import yaml
from PIL import Image
from skimage import data as skdata

from cyclecorr.cli import main
from cyclecorr.foreground.synthetic import moving_camera_sequence, pasted_object_sequence
from cyclecorr.train.recipe import detect_recipe


def write_frames(folder, frames):
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        Image.fromarray(frame).save(folder / f"frame-{i:03d}.png")
    return folder


@pytest.fixture(scope="module")
def fixed_folder(tmp_path_factory):
    background = cv2.resize(skdata.coffee(), (160, 120), interpolation=cv2.INTER_AREA)
    cat = skdata.chelsea()
    objects = [cv2.resize(cat[40:260, 90:360], (40, 32)), cv2.resize(cat[0:200, 150:451], (30, 20))]
    frames, _, _ = pasted_object_sequence(background, objects, num_frames=12, seed=3)
    return write_frames(tmp_path_factory.mktemp("fixed") / "images", frames)


@pytest.fixture(scope="module")
def moving_folder(tmp_path_factory):
    photo = cv2.resize(skdata.astronaut(), (200, 200), interpolation=cv2.INTER_AREA)
    frames, _ = moving_camera_sequence(photo, num_frames=12, seed=1)
    return write_frames(tmp_path_factory.mktemp("moving") / "images", frames)


def test_plain_fixed_camera_folder_gets_masks_and_the_preset(fixed_folder, tmp_path):
    recipe = detect_recipe(fixed_folder, tmp_path / "run")
    assert recipe is not None and recipe.presets == ["fixed-camera"]
    assert recipe.masks == str(tmp_path / "run" / "masks")
    assert len(list((tmp_path / "run" / "masks").glob("frame-*.png"))) == 12
    assert "fixed camera" in recipe.message and "--recipe none" in recipe.message


def test_moving_camera_changes_nothing(moving_folder, tmp_path):
    assert detect_recipe(moving_folder, tmp_path / "run") is None
    assert not (tmp_path / "run").exists()


def test_prepare_folder_carries_the_decision(fixed_folder, tmp_path):
    prepared = tmp_path / "prepared"
    (prepared / "masks").mkdir(parents=True)
    (prepared / "images").symlink_to(fixed_folder, target_is_directory=True)
    (prepared / "prepare.json").write_text(json.dumps({"camera": {"fixed_camera": True, "stability": 0.9},
                                                       "masks": True}))
    for root in (prepared, prepared / "images"):  # the prepare folder or its images/
        recipe = detect_recipe(root, tmp_path / "run")
        assert recipe.root == str(prepared / "images") and recipe.masks == str(prepared / "masks")
        assert recipe.presets == ["fixed-camera"]
    (prepared / "prepare.json").write_text(json.dumps({"camera": {"fixed_camera": False}, "masks": False}))
    moving = detect_recipe(prepared, tmp_path / "run")
    assert moving.presets == [] and moving.root == str(prepared / "images")  # never the masks/ folder


@pytest.mark.parametrize("camera", ["fixed", "moving"])
@pytest.mark.parametrize("mode", ["auto", "always", "none"])
def test_prepare_masks_choice_carries_through_to_train(fixed_folder, moving_folder, tmp_path, caplog, camera, mode):
    """``prepare --masks MODE`` then the recipe on its folder: masks written because the user asked
    for them are used with the fixed-camera recipe whatever the camera test said; masks that are
    not used are named with the way to use them."""
    import logging

    folder = fixed_folder if camera == "fixed" else moving_folder
    out = tmp_path / "prep"
    assert main(["prepare", str(folder), str(out), "--masks", mode]) == 0
    summary = json.loads((out / "prepare.json").read_text())
    assert summary["masks_mode"] == mode and summary["camera"]["fixed_camera"] == (camera == "fixed")
    written = (out / "masks").is_dir()
    assert written == (mode == "always" or (mode == "auto" and camera == "fixed"))
    with caplog.at_level(logging.INFO, logger="cyclecorr.train"):
        recipe = detect_recipe(out, tmp_path / "run", long_side=320)
    if written:
        assert recipe.presets == ["fixed-camera"] and recipe.masks == str(out / "masks")
        assert "--recipe none" in recipe.message and "cells" in recipe.message
        if camera == "moving":  # the user's override, said with the test's numbers
            assert "--masks always" in recipe.message and "said moving" in recipe.message
    else:
        assert recipe.presets == [] and recipe.masks is None
        if camera == "fixed":  # a fixed camera without masks: say how to get the recipe
            assert any("--masks always" in r.getMessage() for r in caplog.records)


def test_unused_masks_are_named(moving_folder, tmp_path, caplog):
    """Masks in a prepare folder that the recipe leaves out (the camera test said moving and the
    user did not ask for them) are named, with the flags that use them."""
    import logging

    out = tmp_path / "prep"
    assert main(["prepare", str(moving_folder), str(out), "--masks", "always"]) == 0
    summary = json.loads((out / "prepare.json").read_text())
    del summary["masks_mode"]  # as an older prepare wrote it
    (out / "prepare.json").write_text(json.dumps(summary))
    with caplog.at_level(logging.INFO, logger="cyclecorr.train"):
        recipe = detect_recipe(out, tmp_path / "run", long_side=320)
    assert recipe.presets == []
    line = next(r.getMessage() for r in caplog.records if "not used" in r.getMessage())
    assert str(out / "masks") in line and "--config fixed-camera" in line


def train_cli(data, out, *extra):
    return main(["train", "--config", "cpu", "--data", str(data), "--out", str(out), "--loss", "identical",
                 "--size", "64", "80", "--steps", "2", "--batch-size", "2", "--set", "data.num_workers=0",
                 "--set", "sampling.num_points=32", "--set", "trainer.progress_bar=false",
                 "--set", "trainer.checkpoint_every=2", *extra])


def test_cli_applies_the_recipe_and_says_so(fixed_folder, tmp_path, capsys, caplog):
    with caplog.at_level("INFO"):
        assert train_cli(fixed_folder, tmp_path / "run") == 0
    conf = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert conf["data"]["masks"] == str(tmp_path / "run" / "masks")
    assert conf["background"]["randomize"] == 0.5 and conf["augment"]["affine"]["degrees"] == 180
    assert sum("fixed camera" in r.getMessage() and "--recipe none" in r.getMessage() for r in caplog.records) == 1
    out = capsys.readouterr().out
    assert "model written to" in out and ("did not improve" in out or "improved" in out)


def test_cli_recipe_none_keeps_the_settings(fixed_folder, tmp_path):
    assert train_cli(fixed_folder, tmp_path / "run", "--recipe", "none") == 0
    conf = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert conf["data"]["masks"] is None and conf["background"]["randomize"] == 0.0


def test_cli_prints_no_lightning_noise_and_each_line_once(moving_folder, tmp_path, capfd):
    import logging

    root = logging.getLogger()
    handler = logging.StreamHandler()  # as logging.basicConfig in the command sets it up
    root.addHandler(handler)
    old = root.level
    root.setLevel(logging.INFO)
    try:
        assert train_cli(moving_folder, tmp_path / "run") == 0
    finally:
        root.removeHandler(handler)
        root.setLevel(old)
    text = capfd.readouterr()
    both = text.out + text.err
    for noise in ("litlogger", "GPU available", "`weights_only` was not set", "Trainer.fit` stopped"):
        assert noise not in both, noise
    lines = [line for line in both.splitlines() if "validation at step 0" in line]
    assert len(lines) == 1, lines
