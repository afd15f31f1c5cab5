"""The paper's recording regime: all 12 objects in every fixed-camera frame, a test set of other scenes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("pybullet")

from cyclecorr.sim.assets import builtin_assets  # noqa: E402
from cyclecorr.sim.scene import TabletopSim  # noqa: E402
from cyclecorr.sim.writers import PAPER_TRAIN_CONF, generate_paper, paper_assets  # noqa: E402

H, W = 120, 160
SMALL = {"height": H, "width": W}


def _twelve():
    assets = builtin_assets()
    if len([a for a in assets if a.name != "tray"]) < 12:
        pytest.skip("the paper mode's 12 objects need robosuite's meshes (pip install --no-deps robosuite==1.5.2)")
    return paper_assets(assets)


@pytest.fixture(scope="module")
def paper(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("paper")
    summary = generate_paper(out, num=4, test=4, seed=3, assets=_twelve(), scene_conf=SMALL, progress=False)
    return out, summary


def test_all_objects_on_the_table_in_every_arrangement():
    with TabletopSim(_twelve(), {**PAPER_TRAIN_CONF, **SMALL}) as sim:
        sim.new_scene(np.random.default_rng(0))
        positions = []
        for i in range(6):
            sim.rearrange(np.random.default_rng([1, i]))
            assert all(inst.visible for inst in sim.instances)
            xy = np.array([inst.position[:2] for inst in sim.instances])
            assert (np.abs(xy) < 0.35).all()  # inside the camera's view of the table (0.32 x 0.24 half-extents)
            positions.append(xy)
        assert not np.allclose(positions[0], positions[1])  # shuffled between frames


def test_objects_that_do_not_fit_are_an_error():
    with TabletopSim(_twelve(), {**PAPER_TRAIN_CONF, **SMALL, "object_scale": 4.0, "arrange_tries": 3}) as sim:
        with pytest.raises(ValueError, match="do not fit"):
            sim.new_scene(np.random.default_rng(0))


def test_paper_assets_needs_twelve_objects():
    with pytest.raises(ValueError, match="needs 12 objects"):
        paper_assets(builtin_assets()[:3])


def test_paper_training_frames(paper):
    out, summary = paper
    frames = sorted((out / "train").iterdir())
    assert [f.name for f in frames] == [f"frame-{i:06d}.png" for i in range(4)]
    masks = [np.asarray(Image.open(out / "train-masks" / f.name)) > 0 for f in frames]
    coverage = [m.mean() for m in masks]
    assert all(0.15 < c < 0.5 for c in coverage), coverage  # objects fill a large part of every frame
    assert summary["objects"] == [a.name for a in _twelve()] and len(summary["objects"]) == 12
    # one fixed camera over a static table: wherever no frame has an object, the pixels agree
    imgs = np.stack([np.asarray(Image.open(f)).astype(int) for f in frames])
    free = ~np.any(masks, axis=0)
    assert free.mean() > 0.05
    assert np.abs(imgs[1:][:, free] - imgs[0][free]).max() <= 2
    assert json.loads((out / "paper.json").read_text())["train_frames"] == 4
    assert Path(summary["train_contact_sheet"]).is_file()


def test_paper_test_set_is_other_scenes_with_keypoints(paper):
    from cyclecorr.eval.datasets.coco import COCOKeypoints

    out, _ = paper
    coco = json.loads((out / "test" / "annotations.json").read_text())
    assert len(coco["images"]) == 4 and len({im["scene_id"] for im in coco["images"]}) == 4
    assert len(coco["categories"]) == 12
    for cat in coco["categories"]:  # half of each object's keypoints near its boundary, half inside
        assert sum(cat["keypoint_is_boundary"]) == len(cat["keypoints"]) // 2
    # the test scenes are not the training scene: their backgrounds differ from the training table
    train0 = np.asarray(Image.open(out / "train" / "frame-000000.png")).astype(float)
    for im in coco["images"]:
        test = np.asarray(Image.open(out / "test" / im["file_name"])).astype(float)
        assert np.abs(test - train0).mean() > 10
    dataset = COCOKeypoints(out / "test" / "annotations.json")
    pairs = len(dataset.pairs)
    assert pairs > 0 and len(dataset.cross_scene().pairs) == pairs  # one view per scene: all cross-scene


def test_cli_paper_mode_refuses_scene_flags(tmp_path):
    from cyclecorr.cli import main

    assert main(["sim", "paper", "--out", str(tmp_path / "p"), "--num-objects", "3"]) == 1
    assert main(["sim", "paper", "--out", str(tmp_path / "p"), "--top-down"]) == 1
