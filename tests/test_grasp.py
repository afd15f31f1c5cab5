import json

import numpy as np
import pytest
import torch
from PIL import Image

from cyclecorr.api import DescriptorModel
from cyclecorr.cli import main
from cyclecorr.grasp import (
    angle_difference,
    axis_from_points,
    backproject,
    evaluate_grasps,
    gripper_pose,
    predict_grasps,
    read_depth,
    read_reference,
)
from cyclecorr.models import create_model, save_model

K = np.array([[100.0, 0, 79.5], [0, 100.0, 63.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return DescriptorModel(create_model("efficientnet_lite0", pretrained=True))


def photo(size=(128, 160)):
    from skimage import data

    return np.asarray(Image.fromarray(data.astronaut()).resize((size[1], size[0])))


def test_axis_geometry():
    c, a, length = axis_from_points(np.array([[0.0, 0.0], [10.0, 10.0]]))
    assert np.allclose(c, [5, 5]) and np.isclose(a, 45) and np.isclose(length, np.sqrt(200))
    assert np.isclose(axis_from_points(np.array([[10.0, 0.0], [0.0, 0.0]]))[1], 0.0)  # axes have no direction
    assert angle_difference(179.0, 1.0) == pytest.approx(2.0)
    assert angle_difference(90.0, 0.0) == pytest.approx(90.0)


def test_gripper_pose_is_a_rotation_with_y_along_the_axis():
    pose = gripper_pose(np.array([0.0, 0, 1]), np.array([0.1, 0.05, 1.02]))
    R = pose[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
    assert np.allclose(R[:, 2], [0, 0, 1])
    assert np.allclose(R[:, 1], np.array([0.1, 0.05, 0]) / np.hypot(0.1, 0.05))
    assert np.allclose(pose[:3, 3], [0.05, 0.025, 1.01])


def test_backproject_on_a_plane():
    depth = np.full((128, 160), 0.8)
    depth[0:3, 0:3] = 0  # a hole: the median of the valid neighbours is used
    p = backproject(np.array([[79.5, 63.5], [99.5, 63.5], [1.0, 1.0]]), depth, K)
    assert np.allclose(p[0], [0, 0, 0.8]) and np.allclose(p[1], [0.16, 0, 0.8])
    assert np.isclose(p[2, 2], 0.8)


def test_predict_on_the_reference_image_and_a_shifted_copy(model):
    img = photo()
    objects = [{"name": "a", "points": [[40.0, 30.0], [90.0, 60.0]]}, {"name": "b", "points": [[100.0, 90.0], [130.0, 70.0]]}]
    depth = np.full(img.shape[:2], 0.5)
    same = predict_grasps(model, img, objects, img, depth, K)
    for g, o in zip(same, objects):
        assert np.abs(g.points - np.array(o["points"])).max() <= 1.0
        assert g.pose is not None and 0 < g.confidence <= 1
        expected = backproject(np.array(o["points"]), depth, K).mean(0)
        assert np.allclose(g.pose[:3, 3], expected, atol=0.01)
    shifted = np.roll(img, shift=(8, 16), axis=(0, 1))
    moved = predict_grasps(model, img, objects, shifted)
    truth = [np.array(o["points"]) + [16, 8] for o in objects]
    report = evaluate_grasps(moved, truth, angle_tolerance=15, center_tolerance_px=5)
    assert report["success_rate"] == 1.0 and report["angle_error_deg"]["median"] < 10


def test_read_depth_png_and_npy(tmp_path):
    import cv2

    from cyclecorr.data.images import ImageReadError

    raw = np.full((6, 8), 1500, np.uint16)
    raw[0, 0], raw[0, 1] = 0, 65535  # no measurement
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    depth = read_depth(tmp_path / "d.png")
    assert depth.dtype == np.float64 and depth[0, 0] == depth[0, 1] == 0 and (depth.ravel()[2:] == 1.5).all()
    assert read_depth(tmp_path / "d.png", scale=100.0)[3, 3] == 15.0
    np.save(tmp_path / "d.npy", depth.astype(np.float32))
    assert np.array_equal(read_depth(tmp_path / "d.npy"), depth)
    Image.fromarray(np.zeros((6, 8, 3), np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(ImageReadError, match="rgb.png.*expected 1 channel, found 3"):
        read_depth(tmp_path / "rgb.png")


def test_bad_inputs(model, tmp_path):
    img = photo()
    with pytest.raises(ValueError, match="depth image has shape"):
        predict_grasps(model, img, [{"name": "a", "points": [[1, 1], [5, 5]]}], img, np.zeros((10, 10)), K)
    with pytest.raises(ValueError, match="intrinsics"):
        predict_grasps(model, img, [{"name": "a", "points": [[1, 1], [5, 5]]}], img, np.zeros(img.shape[:2]))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_reference(bad)
    bad.write_text(json.dumps({"image": "x.png", "objects": [{"name": "m", "points": [[1, 2]]}]}))
    with pytest.raises(ValueError, match="exactly two points"):
        read_reference(bad)


def test_grasp_cli(model, tmp_path, capsys):
    img = photo()
    Image.fromarray(img).save(tmp_path / "ref.png")
    Image.fromarray(img).save(tmp_path / "scene.png")
    (tmp_path / "ref.json").write_text(json.dumps({"image": "ref.png", "objects": [{"name": "mug", "points": [[40, 30], [90, 60]]}]}))
    np.save(tmp_path / "depth.npy", np.full(img.shape[:2], 0.5))
    np.savetxt(tmp_path / "K.txt", K)
    save_model(model.net, tmp_path / "m.safetensors")
    code = main(["grasp", "--model", str(tmp_path / "m.safetensors"), "--reference", str(tmp_path / "ref.json"),
                 "--image", str(tmp_path / "scene.png"), "--depth", str(tmp_path / "depth.npy"),
                 "--intrinsics", str(tmp_path / "K.txt"), "--out", str(tmp_path / "g.json")])
    assert code == 0
    assert "mug: centre (65.0, 45.0) px" in capsys.readouterr().out
    out = json.loads((tmp_path / "g.json").read_text())
    assert np.array(out[0]["pose"]).shape == (4, 4)
