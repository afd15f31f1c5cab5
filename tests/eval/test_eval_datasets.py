"""Loaders on fixtures the tests write: COCO keypoints, HPatches / Oxford sequences, pair lists,
and their bad-input cases (skipped, counted, named)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cyclecorr.eval.datasets import load_dataset
from cyclecorr.eval.datasets.coco import COCOFormatError, COCOKeypoints
from cyclecorr.eval.datasets.homography import HomographySequences
from cyclecorr.geometry.homography import scale_matrix
from cyclecorr.geometry.homography import transform_points_np as apply_homography

from eval_helpers import texture, write_coco, write_image, write_shift_sequence


def kp(*triples):
    return [float(v) for t in triples for v in t]


# ---------------------------------------------------------------------------------------------- COCO


@pytest.fixture
def coco_file(tmp_path):
    images = {"a.png": texture(40, 50, 1), "b.png": texture(40, 50, 2), "c.png": texture(40, 50, 3)}
    anns = [
        # image 1 (a): keypoints a, b visible, c occluded (v=1), d unlabelled
        {"id": 10, "image_id": 1, "category_id": 1, "keypoints": kp((10.5, 20.5, 2), (30.5, 5.5, 2), (1.5, 1.5, 1), (0, 0, 0))},
        # image 2 (b): a, c visible, b unlabelled, d outside the 50x40 image
        {"id": 11, "image_id": 2, "category_id": 1, "keypoints": kp((12.5, 22.5, 2), (0, 0, 0), (3.5, 3.5, 2), (70.0, 5.0, 2))},
        # image 3 (c): only d visible -> no common visible keypoint with a or b
        {"id": 12, "image_id": 3, "category_id": 1, "keypoints": kp((0, 0, 0), (0, 0, 0), (0, 0, 0), (5.5, 5.5, 2))},
        {"id": 13, "image_id": 2, "category_id": 1, "keypoints": "oops"},  # malformed
    ]
    return write_coco(tmp_path, images, anns)


def test_coco_pairs_keypoints_and_skips(coco_file):
    ds = COCOKeypoints(coco_file)
    assert sorted((p.source, p.target) for p in ds.pairs) == [("1", "2"), ("2", "1")]
    pair = next(p for p in ds.pairs if p.source == "1")
    # only keypoint "a" is visible (v=2) in both; COCO corner origin -> minus 0.5
    assert np.allclose(pair.points_source, [[10.0, 20.0]])
    assert np.allclose(pair.points_target, [[12.0, 22.0]])
    assert pair.object_id == "1" and "mug" in pair.label
    reverse = next(p for p in ds.pairs if p.source == "2")
    assert np.allclose(reverse.points_source, pair.points_target)
    counts = ds.skipped.counts
    assert counts["malformed keypoints"] == 1
    assert counts["keypoint outside the image"] == 1
    assert counts["no common visible keypoint"] == 4  # 1<->3 and 2<->3, both directions
    assert any("annotation 13" in item["item"] for item in ds.skipped.items)
    assert {r.id for r in ds.images} == {"1", "2"}


def test_coco_min_visibility_and_center_origin(coco_file):
    ds = COCOKeypoints(coco_file, min_visibility=1, pixel_origin="center")
    pair = next(p for p in ds.pairs if p.source == "1")
    # keypoint c (v=1 in a, v=2 in b) now counts as well
    assert np.allclose(pair.points_source, [[10.5, 20.5], [1.5, 1.5]])
    assert np.allclose(pair.points_target, [[12.5, 22.5], [3.5, 3.5]])


def test_coco_track_identity_objects_filter_and_max_pairs(tmp_path):
    images = {f"{i}.png": texture(30, 30, i) for i in range(4)}
    anns = []
    for image_id in range(1, 5):
        for track, category in ((7, 1), (8, 1), (9, 2)):  # two mugs (tracks 7, 8) and a plate
            anns.append({"image_id": image_id, "category_id": category, "attributes": {"track_id": track},
                         "keypoints": kp((5 + track, 5, 2), (10, 10 + image_id, 2))})
    cats = [{"id": 1, "name": "mug", "keypoints": ["x", "y"]}, {"id": 2, "name": "plate", "keypoints": ["x", "y"]}]
    path = write_coco(tmp_path, images, anns, cats)
    ds = COCOKeypoints(path)
    assert len(ds.pairs) == 3 * 4 * 3  # three objects, 4 * 3 ordered image pairs each
    assert {p.object_id for p in ds.pairs} == {"1/track_id=7", "1/track_id=8", "2/track_id=9"}
    assert len(ds.skipped) == 0
    plates = COCOKeypoints(path, objects=["plate"])
    assert {p.object_id for p in plates.pairs} == {"2/track_id=9"}
    # by category, the two mugs in one image are ambiguous and skipped (counted per image)
    by_cat = COCOKeypoints(path, identity="category")
    assert by_cat.skipped.counts["ambiguous object"] == 4
    assert {p.object_id for p in by_cat.pairs} == {"2"}
    sample = COCOKeypoints(path, max_pairs=5, seed=3)
    again = COCOKeypoints(path, max_pairs=5, seed=3)
    assert len(sample.pairs) == 5
    assert [p.label for p in sample.pairs] == [p.label for p in again.pairs]


def test_coco_missing_image_and_size_mismatch(tmp_path):
    images = {"a.png": texture(20, 20, 1), "gone.png": None, "b.png": texture(20, 30, 2)}
    anns = [{"image_id": i, "category_id": 1, "keypoints": kp((5, 5, 2), (6, 6, 2), (7, 7, 2), (8, 8, 2))} for i in (1, 2, 3)]
    path = write_coco(tmp_path, images, anns, declared_sizes={"b.png": (20, 20)})
    ds = COCOKeypoints(path)
    assert ds.skipped.counts["missing image file"] == 1
    assert ds.skipped.counts["image size mismatch"] == 1
    assert ds.skipped.counts["annotation of a skipped or unknown image"] == 2
    assert any("gone.png" in item["item"] for item in ds.skipped.items)
    assert ds.pairs == []


def test_coco_malformed_json(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(COCOFormatError, match="bad.json: malformed JSON"):
        COCOKeypoints(bad)
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"images": []}))
    with pytest.raises(COCOFormatError, match="annotations"):
        COCOKeypoints(wrong)
    with pytest.raises(KeyError, match="unknown configuration key"):
        COCOKeypoints(bad, min_vis=1)


# ---------------------------------------------------------------------------------------------- homographies


def test_hpatches_known_homography(tmp_path):
    seq = tmp_path / "v_test"
    write_image(seq / "1.ppm", texture(60, 80, 0))
    write_image(seq / "2.ppm", texture(50, 70, 1))
    H = np.array([[0.9, 0.05, 4.0], [-0.03, 1.1, -2.0], [1e-4, 2e-4, 1.0]])
    np.savetxt(seq / "H_1_2", H)
    ds = load_dataset("hpatches", tmp_path, grid_step=10)
    assert [r.id for r in ds.images] == ["v_test/1.ppm", "v_test/2.ppm"]  # the source first
    (pair,) = ds.pairs
    # grid every 10 px centred in the first image: x = 4.5, 14.5, ..., y likewise
    assert pair.points_source[:, 0].min() == pytest.approx(4.5)
    x, y = pair.points_source.T
    w = 1e-4 * x + 2e-4 * y + 1
    expected = np.stack([(0.9 * x + 0.05 * y + 4) / w, (-0.03 * x + 1.1 * y - 2) / w], 1)
    assert np.allclose(pair.points_target, expected)
    # kept exactly where the point lands inside the 70x50 second image
    grid = ds._query_points((60, 80), np.random.default_rng(0))
    inside = apply_homography(H, grid)
    inside = (inside[:, 0] >= -0.5) & (inside[:, 0] <= 69.5) & (inside[:, 1] >= -0.5) & (inside[:, 1] <= 49.5)
    assert len(pair) == inside.sum() < len(grid)


def test_homography_resize_adjusts_points(tmp_path):
    seq = write_shift_sequence(tmp_path / "v_shift", shift=(6, 4), size=(60, 80))
    full = HomographySequences(seq, points="random", num_points=50, seed=1)
    half = HomographySequences(seq, points="random", num_points=50, seed=1, resize=40)
    assert half.image("2.ppm").size == (30, 40)
    assert half.load_image("2.ppm").shape == (30, 40, 3)
    # same random draw in the (smaller) image, mapped by S2 H S1^-1: for a translation the
    # half-size shift is exactly half the full-size one
    for p in half.pairs:
        k = int(p.target[0]) - 1
        assert np.allclose(p.points_target - p.points_source, [3.0 * k, 2.0 * k])
    assert len(full.pairs) == len(half.pairs) == 2
    s = scale_matrix(0.5, 0.5, dtype=np.float64)
    assert np.allclose(apply_homography(s, np.array([[-0.5, -0.5], [79.5, 59.5]])), [[-0.5, -0.5], [39.5, 29.5]])


def test_oxford_layout_and_bad_sequences(tmp_path):
    write_shift_sequence(tmp_path / "graf", layout="oxford", steps=3)
    (tmp_path / "graf" / "H1to4p").write_text("1 2 3")  # malformed
    broken = tmp_path / "broken"
    write_image(broken / "1.ppm", texture(20, 20))
    write_image(broken / "2.ppm", texture(20, 20))  # no H_1_2
    (tmp_path / "notes").mkdir()
    ds = load_dataset("oxford", tmp_path / "graf")
    assert len(ds.pairs) == 2 and ds.skipped.counts["malformed homography"] == 1
    assert any("H1to4p" in item["message"] for item in ds.skipped.items)
    every = HomographySequences(tmp_path)
    assert every.skipped.counts["missing homography"] == 1
    assert every.skipped.counts["not a homography sequence"] == 1
    assert {p.object_id for p in every.pairs} == {"graf"}
    with pytest.raises(FileNotFoundError):
        HomographySequences(tmp_path / "nowhere")


# ---------------------------------------------------------------------------------------------- pair lists


def test_pairs_format(tmp_path):
    write_image(tmp_path / "img" / "a.png", texture(20, 30, 1))
    write_image(tmp_path / "img" / "b.png", texture(25, 30, 2))  # images of different sizes are fine
    (tmp_path / "ab.txt").write_text("# x1 y1 x2 y2\n1 2 3 4\n5.5 6.5 7.5 8.5\n29 1 50 1\n")
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    (tmp_path / "pairs.txt").write_text(
        "img/a.png img/b.png ab.txt\nimg/b.png img/a.png missing.txt\nimg/a.png img/b.png bad.txt\n"
        "img/a.png img/gone.png ab.txt\n"
    )
    ds = load_dataset("pairs", tmp_path)
    (pair,) = ds.pairs
    assert pair.source == "img/a.png" and pair.target == "img/b.png"
    assert np.allclose(pair.points_source, [[1, 2], [5.5, 6.5]])
    assert np.allclose(pair.points_target, [[3, 4], [7.5, 8.5]])
    c = ds.skipped.counts
    assert c["keypoint outside the image"] == 1  # x2 = 50 is outside b
    assert c["missing correspondence file"] == 1
    assert c["malformed correspondence file"] == 1
    assert c["missing image file"] == 1 and c["pair with a bad image"] == 1
    assert len(ds.images) == 2


def test_skip_log_logs_a_few_per_reason_and_counts_all(caplog):
    import logging

    from cyclecorr.eval.datasets.base import SkipLog

    log = SkipLog()
    with caplog.at_level(logging.WARNING):
        for i in range(40):
            log.add("no common visible keypoint", f"pair {i}", "none visible in both")
        log.add("unreadable image", "img.png", "truncated")
    assert log.counts["no common visible keypoint"] == 40 and len(log.items) == 41
    lines = [r.getMessage() for r in caplog.records]
    assert sum("pair" in m for m in lines) == SkipLog.LOG_LIMIT
    assert sum("counted, not logged" in m for m in lines) == 1
    assert any("img.png" in m for m in lines)  # another reason is logged on its own
