"""COCO keypoints as annotation tools write them: CVAT ("COCO Keypoints 1.0") and Label Studio
(COCO export of KeyPointLabels), field by field, read with the right coordinates.

COCO's convention: ``(0, 0)`` is the top-left *corner* of the top-left pixel, so the centre of
pixel ``(column c, row r)`` is ``(c + 0.5, r + 0.5)``. cyclecorr's is the pixel centre: the same
pixel is ``(c, r)`` (docs/conventions.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cyclecorr.cli import main
from cyclecorr.eval.datasets import load_dataset

from eval_helpers import texture, write_image

H, W = 48, 64
# Keypoints of one object ("mug") in two frames, as (column, row) of the pixel whose *centre* was
# clicked, plus sub-pixel offsets from that centre (CVAT keeps floats).
FRAME_A = [(10, 7, 0.0, 0.0), (40, 20, 0.25, -0.25), (60, 45, 0.0, 0.0)]
FRAME_B = [(14, 9, 0.0, 0.0), (44, 22, 0.25, -0.25), (0, 0, 0.0, 0.0)]  # third: not labelled in B
VISIBILITY_A = [2, 2, 1]   # the third is labelled but occluded in A
VISIBILITY_B = [2, 2, 0]


def _corner(points, visibility):
    """COCO keypoint list of pixel-centre clicks: x = column + 0.5 + dx (0, 0, 0 when v = 0)."""
    out = []
    for (c, r, dx, dy), v in zip(points, visibility):
        out += [0, 0, 0] if v == 0 else [c + 0.5 + dx, r + 0.5 + dy, v]
    return out


def _expected(points, visibility, min_vis=2):
    """Pixel-centre coordinates of the points labelled (``v >= min_vis``) in both frames."""
    return np.array([[c + dx, r + dy] for (c, r, dx, dy), v in zip(points, visibility) if v >= min_vis])


def write_cvat_export(root: Path) -> Path:
    """A CVAT "COCO Keypoints 1.0" export of a skeleton task (video frames, one track), as CVAT
    (datumaro) writes it: ``annotations/person_keypoints_default.json`` and ``images/default/``."""
    for i in range(2):
        write_image(root / "images" / "default" / f"frame_{i:06d}.png", texture(H, W, seed=i, blur=1.0))
    categories = [{"id": 1, "name": "mug", "supercategory": "", "keypoints": ["handle", "rim", "base"],
                   "skeleton": [[1, 2], [2, 3]]}]
    images = [{"id": i + 1, "width": W, "height": H, "file_name": f"frame_{i:06d}.png", "license": 0,
               "flickr_url": "", "coco_url": "", "date_captured": 0} for i in range(2)]
    annotations = []
    for i, (points, vis) in enumerate([(FRAME_A, VISIBILITY_A), (FRAME_B, VISIBILITY_B)]):
        kps = _corner(points, vis)
        xs = [kps[3 * k] for k in range(3) if kps[3 * k + 2] > 0]
        ys = [kps[3 * k + 1] for k in range(3) if kps[3 * k + 2] > 0]
        annotations.append({
            "id": i + 1, "image_id": i + 1, "category_id": 1, "segmentation": [], "area": 0.0,
            "bbox": [min(xs), min(ys), max(xs) - min(xs), max(ys) - min(ys)], "iscrowd": 0,
            "attributes": {"occluded": False, "keyframe": True, "track_id": 0},
            "keypoints": kps, "num_keypoints": sum(1 for k in range(3) if kps[3 * k + 2] > 0),
        })
    data = {"licenses": [{"name": "", "id": 0, "url": ""}],
            "info": {"contributor": "", "date_created": "", "description": "", "url": "", "version": "", "year": ""},
            "categories": categories, "images": images, "annotations": annotations}
    path = root / "annotations" / "person_keypoints_default.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(data))
    return path


def write_label_studio_export(root: Path) -> Path:
    """A Label Studio COCO export of KeyPointLabels: ``result.json`` and ``images/``; ids from 0,
    one category per keypoint label (no ``keypoints`` / ``skeleton`` lists), one annotation per
    image holding every label in ``model_index`` order, coordinates rounded to whole numbers,
    ``v`` 2 for labelled and 0 for missing points, no ``area`` / ``segmentation`` / ``info.pixel_origin``."""
    names = ["4f2a91c3-frame_a.png", "b83e0d17-frame_b.png"]
    for i, name in enumerate(names):
        write_image(root / "images" / name, texture(H, W, seed=10 + i, blur=1.0))
    categories = [{"id": 0, "name": "handle"}, {"id": 1, "name": "rim"}, {"id": 2, "name": "base"}]
    images = [{"width": W, "height": H, "id": i, "file_name": f"images/{name}"} for i, name in enumerate(names)]
    annotations = []
    for i, points in enumerate([LS_A, LS_B]):
        kps = []
        for x, y in points:
            kps += [0, 0, 0] if x is None else [x, y, 2]
        xs = [kps[3 * k] for k in range(3) if kps[3 * k + 2] > 0]
        ys = [kps[3 * k + 1] for k in range(3) if kps[3 * k + 2] > 0]
        annotations.append({"id": i, "image_id": i, "category_id": 0, "keypoints": kps,
                            "num_keypoints": len(xs), "bbox": [min(xs), min(ys), max(xs) - min(xs), max(ys) - min(ys)],
                            "iscrowd": 0})
    data = {"images": images, "categories": categories, "annotations": annotations,
            "info": {"year": 2026, "version": "1.0", "description": "", "contributor": "Label Studio", "url": "",
                     "date_created": "2026-12-15 10:00:00.000000"}}
    path = root / "result.json"
    path.write_text(json.dumps(data))
    return path


# Label Studio stores percentages and its COCO export writes int(round(x / 100 * width)): whole
# numbers of the corner convention, i.e. pixel boundaries (the half-pixel is lost on export).
LS_A = [(12, 8), (41, 30), (64, 48)]    # (64, 48): the bottom-right corner of the image
LS_B = [(15, 9), (44, 31), (None, None)]


def test_cvat_keypoints_export(tmp_path):
    path = write_cvat_export(tmp_path / "cvat")
    ds = load_dataset("coco", tmp_path / "cvat")  # the export's folder: the JSON and images are found
    assert ds.path == path and ds.conf["pixel_origin"] == "corner" and not ds.skipped
    assert [p.name for p in ds.pairs] == ["1->2 [mug/track_id=0]", "2->1 [mug/track_id=0]"]
    forward = ds.pairs[0]
    np.testing.assert_allclose(forward.points_source, _expected(FRAME_A, [2, 2, 0]))
    np.testing.assert_allclose(forward.points_target, _expected(FRAME_B, [2, 2, 0]))
    assert tuple(forward.points_source[0]) == (10.0, 7.0)  # the centre of pixel (10, 7)
    np.testing.assert_allclose(ds.pairs[1].points_source, forward.points_target)
    # v = 1 (occluded) counts with min_visibility=1 where the other frame has the point labelled:
    # the third point is unlabelled (v = 0) in B, so nothing changes here
    assert len(load_dataset("coco", path, min_visibility=1).pairs[0].points_source) == 2


def test_label_studio_keypoints_export(tmp_path):
    path = write_label_studio_export(tmp_path / "ls")
    ds = load_dataset("coco", path)
    assert ds.conf["pixel_origin"] == "corner" and not ds.skipped
    assert [p.name for p in ds.pairs] == ["0->1 [handle]", "1->0 [handle]"]
    forward = ds.pairs[0]
    # corner coordinates k -> pixel-centre k - 0.5 (the boundary between pixels k - 1 and k)
    np.testing.assert_allclose(forward.points_source, [[11.5, 7.5], [40.5, 29.5]])
    np.testing.assert_allclose(forward.points_target, [[14.5, 8.5], [43.5, 30.5]])


def test_label_studio_point_on_the_far_edge_is_inside(tmp_path):
    """(W, H) in corner coordinates is the outer corner of the last pixel: inside the image."""
    path = write_label_studio_export(tmp_path / "ls")
    data = json.loads(path.read_text())
    data["annotations"][1]["keypoints"][6:9] = [W, H, 2]
    path.write_text(json.dumps(data))
    ds = load_dataset("coco", path)
    assert not ds.skipped
    np.testing.assert_allclose(ds.pairs[0].points_source[-1], [W - 0.5, H - 0.5])


@pytest.mark.parametrize("tool", ["cvat", "label-studio"])
def test_evaluate_command_reads_tool_exports(tmp_path, tool):
    root = tmp_path / tool
    data = write_cvat_export(root).parents[1] if tool == "cvat" else write_label_studio_export(root)
    out = tmp_path / "out"
    rc = main(["evaluate", "--data", str(data), "--format", "coco", "--method", "sift", "--out", str(out),
               "--no-progress", "--quiet"])
    assert rc == 0
    (result,) = json.loads((out / "results.json").read_text())["methods"]
    assert result["metrics"]["num_pairs"] == 2 and result["metrics"]["num_keypoints"] == 4
