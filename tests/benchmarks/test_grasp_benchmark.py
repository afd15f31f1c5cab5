"""benchmarks/grasp.py: which references, targets and scales it builds from a COCO benchmark."""

import importlib.util
from pathlib import Path

import numpy as np

spec = importlib.util.spec_from_file_location("grasp_bench", Path(__file__).resolve().parents[2] / "benchmarks" / "grasp.py")
grasp_bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(grasp_bench)


def keypoints(vis):
    out = []
    for i, v in enumerate(vis):
        out += [10.0 + i, 20.0 + i, v]
    return out


def test_cases_pick_a_reference_and_cross_scene_targets():
    names = [f"boundary_{i}" for i in range(5)] + [f"interior_{i}" for i in range(5)]
    K = [[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]]
    images = [{"id": i, "file_name": f"{i}.png", "scene_id": i // 2, "K": K} for i in range(6)]
    all_visible = [2] * 10
    no_interior = [2] * 5 + [1] * 5
    anns = [
        {"image_id": 0, "category_id": 1, "keypoints": keypoints(all_visible), "keypoints_depth": [0.5] * 10},
        {"image_id": 1, "category_id": 1, "keypoints": keypoints(all_visible), "keypoints_depth": [0.5] * 10},  # same scene
        {"image_id": 2, "category_id": 1, "keypoints": keypoints(no_interior), "keypoints_depth": [0.8] * 10},
        {"image_id": 4, "category_id": 1, "keypoints": keypoints(all_visible), "keypoints_depth": [1.0] * 10},
    ]
    coco = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "mug", "keypoints": names}]}
    cases = {axis: (ref, pts, targets) for axis, _, ref, pts, targets in grasp_bench.grasp_cases(coco, max_targets=10)}
    ref, pts, targets = cases["interior"]
    assert ref["id"] == 0 and np.allclose(pts, [[15, 25], [16, 26]])
    assert [t[0]["id"] for t in targets] == [4]  # image 1 is the same scene, image 2 hides the points
    assert np.isclose(targets[0][2], 1.0)  # cm per pixel: 100 * z / fx = 100 * 1.0 / 100
    assert [t[0]["id"] for t in cases["boundary"][2]] == [2, 4]
