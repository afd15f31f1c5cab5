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
from cyclecorr.sim.writers.paper import PAPER_TRAIN_CONF, generate_paper, paper_assets  # noqa: E402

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
    summary = generate_paper(out, num=4, test=4, seed=3, assets=_twelve(), scene_conf=SMALL, progress=False, pairs=3,
                             pair_points=200, val=3)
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


def test_paper_validation_scenes_are_labelled_and_never_test_scenes(paper):
    from cyclecorr.eval.datasets.coco import COCOKeypoints

    out, summary = paper
    val = out / "val" / "annotations.json"
    coco = json.loads(val.read_text())
    assert summary["val"] == str(out / "val") and summary["val_annotations"] == len(coco["annotations"]) > 0
    assert len(coco["images"]) == 3 and len({im["scene_id"] for im in coco["images"]}) == 3
    assert len(COCOKeypoints(val).pairs) > 0  # what train --val-keypoints reads
    test = [np.asarray(Image.open(p)) for p in sorted((out / "test" / "images").glob("*.png"))]
    for path in sorted((out / "val" / "images").glob("*.png")):
        image = np.asarray(Image.open(path))
        assert all(image.shape != t.shape or np.abs(image.astype(int) - t).mean() > 5 for t in test)
    with pytest.raises(ValueError, match="val must be 0"):
        generate_paper(out / "x", num=2, test=2, val=1, assets=_twelve(), progress=False)


def test_cli_paper_mode_refuses_scene_flags(tmp_path):
    from cyclecorr.cli import main

    assert main(["sim", "paper", "--out", str(tmp_path / "p"), "--num-objects", "3"]) == 1
    assert main(["sim", "paper", "--out", str(tmp_path / "p"), "--top-down"]) == 1
    assert main(["sim", "unordered", "--out", str(tmp_path / "u"), "--pairs", "3"]) == 1  # paper mode only
    assert main(["sim", "paper", "--out", str(tmp_path / "p"), "--pairs", "-1"]) == 1
    assert main(["sim", "paper", "--out", str(tmp_path / "p"), "--val", "1"]) == 1
    assert main(["sim", "unordered", "--out", str(tmp_path / "u"), "--val", "4"]) == 1
    assert not (tmp_path / "u").exists() and not (tmp_path / "p").exists()


def _geometry(num: int = 2):
    from cyclecorr.sim.writers.paper import PAPER_HEIGHT
    from cyclecorr.sim.writers.unordered import unordered_frames

    frames = unordered_frames(num, 5, _twelve(), {**PAPER_TRAIN_CONF, **SMALL}, top_down=True, top_down_height=PAPER_HEIGHT)
    return [(cam, frame, poses) for _, cam, frame, poses in frames]


def test_object_correspondences_of_a_frame_with_itself_are_the_identity():
    from cyclecorr.sim.writers.paper import object_correspondences

    (g,) = _geometry(1)
    corr = object_correspondences(g, g, 300, np.random.default_rng(0))
    assert len(corr) == 300
    np.testing.assert_allclose(corr[:, 2:], corr[:, :2], atol=1e-6)
    assert (g[1]["instance"][corr[:, 1].astype(int), corr[:, 0].astype(int)] > 0).all()  # on the objects


def test_object_correspondences_follow_each_object():
    """B's rendered surface at each predicted pixel, moved back with the object, is A's point."""
    from cyclecorr.sim.render import backproject
    from cyclecorr.sim.writers.paper import object_correspondences

    a, b = _geometry(2)
    corr = object_correspondences(a, b, 400, np.random.default_rng(1))
    assert len(corr) > 100  # every object is in both frames; some of its points turn away or are hidden
    ra, ca = corr[:, 1].astype(int), corr[:, 0].astype(int)
    rb, cb = np.rint(corr[:, 3]).astype(int), np.rint(corr[:, 2]).astype(int)
    ids = a[1]["instance"][ra, ca]
    assert (b[1]["instance"][rb, cb] == ids).all()  # the same object at the predicted pixel
    wa, wb = backproject(a[1]["depth"], a[0])[ra, ca], backproject(b[1]["depth"], b[0])[rb, cb]
    back = np.stack([(np.linalg.inv(a[2][k]) @ np.append(w, 1.0))[:3] for k, w in zip(ids, wa, strict=True)])
    there = np.stack([(np.linalg.inv(b[2][k]) @ np.append(w, 1.0))[:3] for k, w in zip(ids, wb, strict=True)])
    err = np.linalg.norm(back - there, axis=1)  # object-frame distance, metres (one pixel is about 4 mm)
    assert np.median(err) < 0.004 and np.quantile(err, 0.9) < 0.012, (np.median(err), np.quantile(err, 0.9))
    # the poses matter: with the object left where it was in A, the points land elsewhere
    still = object_correspondences(a, (b[0], b[1], a[2]), 400, np.random.default_rng(1))
    assert len(still) < len(corr) // 2


def test_paper_pairs_are_a_correspondence_training_set(paper):
    from cyclecorr.data.pairs import CorrespondenceDataset, read_correspondences, read_pair_index

    out, summary = paper
    index = out / "train-pairs" / "pairs.txt"
    assert summary["train_pairs"] == str(index)
    entries = read_pair_index(index)
    assert len(entries) == 3
    for first, second, corr_file in entries:
        assert first != second and first.parent.name == "train"
        corr = read_correspondences(corr_file)
        assert 0 < len(corr) <= 200
    item = CorrespondenceDataset(index, size=(H, W), num_points=50, length=3)[0]
    assert item["image_a"].shape == (3, H, W) and item["points_a"].shape == (50, 2)
    info = json.loads((out / "train-pairs" / "pairs.json").read_text())
    assert info["pairs"] == 3 and info["min_correspondences"] > 0


def test_paper_pairs_refuse_frames_of_another_seed(paper, tmp_path):
    import shutil

    from cyclecorr.sim.writers.paper import write_paper_pairs

    out, _ = paper
    shutil.copytree(out / "train", tmp_path / "train")
    shutil.copy(out / "paper.json", tmp_path / "paper.json")
    with pytest.raises(ValueError, match="frame-000000.png: differs"):
        write_paper_pairs(tmp_path, pairs=2, seed=4, assets=_twelve(), progress=False)
    (tmp_path / "train" / "frame-000001.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="frame-000001.png"):  # a corrupt frame is named
        write_paper_pairs(tmp_path, pairs=2, seed=3, assets=_twelve(), progress=False)
    (tmp_path / "train" / "frame-000002.png").unlink()
    with pytest.raises(ValueError, match="without gaps"):
        write_paper_pairs(tmp_path, pairs=2, seed=3, assets=_twelve(), progress=False)
