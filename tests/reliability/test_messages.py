"""Messages that must say the right thing: how many images masks need, which image is too small,
cyclecorr's own line for a pickled weights file, the file ``viz`` really wrote, and a video shorter
than its header says."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from test_hostile_inputs import one_error


@pytest.fixture
def tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.png"
    Image.fromarray(np.full((5, 6, 3), 100, np.uint8)).save(path)
    return path


def test_masks_of_two_images_say_how_many_are_needed(hostile, cli, tmp_path):
    from cyclecorr.foreground import compute_masks

    two = tmp_path / "two"
    two.mkdir()
    for name in ("good0.png", "good1.png"):
        (two / name).write_bytes((hostile["images"] / name).read_bytes())
    with pytest.raises(ValueError, match=r"two: masks need at least 3 images \(the camera test and the background "
                                         r"model\), got 2"):
        compute_masks(two, tmp_path / "masks")
    code, _, err = cli("prepare", two, tmp_path / "out", "--masks", "always")
    assert code == 1
    one_error(err, "prepare", "masks need at least 3 kept frames (the camera test and the background model)",
              "got 2", "--blur-threshold")


@pytest.mark.parametrize("command", ["pca", "heatmap", "confidence", "view"])
def test_a_tiny_image_is_named(hostile, cli, tiny, tmp_path, command):
    good = hostile["images"] / "good0.png"
    argv = {
        "pca": ["viz", "pca", "--model", hostile["model"], good, tiny, "--out", tmp_path / "pca"],
        "heatmap": ["viz", "heatmap", "--model", hostile["model"], "--reference", good, "--points=1,1",
                    "--targets", tiny, "--out", tmp_path / "h.png"],
        "confidence": ["viz", "confidence", "--model", hostile["model"], "--image", tiny, "--reference", good,
                       "--out", tmp_path / "c.png"],
        "view": ["view", "--model", hostile["model"], good, tiny, "--port", "0"],
    }[command]
    code, _, err = cli(*argv)
    assert code == 1
    one_error(err, argv[0], str(tiny), "6x5 pixels", "smaller than one descriptor cell")


@pytest.mark.parametrize("name", ["pickle.ckpt", "code.ckpt"])
def test_backbone_weights_that_are_a_pickle_get_cyclecorr_s_line(hostile, cli, tmp_path, name):
    bad = hostile["ckpt"] / name
    code, _, err = cli("train", "--data", tmp_path / "not-scanned", "--out", tmp_path / "run",
                       "--backbone", "timm:mobilenetv3_small_050", "--set", f"model.weights={bad}")
    assert code == 1
    one_error(err, "train", str(bad), "cyclecorr never unpickles")
    assert "weights_only=False" not in err and "UserWarning" not in err


def test_viz_prints_the_files_it_wrote(hostile, cli, tmp_path):
    good = hostile["images"] / "good0.png"
    code, out, _ = cli("viz", "confidence", "--model", hostile["model"], "--image", good, "--reference", good,
                       "--out", tmp_path / "conf")
    assert code == 0 and out.strip() == f"wrote {tmp_path / 'conf.png'}" and (tmp_path / "conf.png").is_file()
    code, out, _ = cli("viz", "heatmap", "--model", hostile["model"], "--reference", good, "--points=1,1",
                       "--targets", good, "--out", tmp_path / "heat")
    assert code == 0 and out.strip() == f"wrote {tmp_path / 'heat.png'}" and (tmp_path / "heat.png").is_file()
    other = tmp_path / "other"
    other.mkdir()
    (other / "good0.png").write_bytes(good.read_bytes())
    code, out, _ = cli("viz", "pca", "--model", hostile["model"], good, other / "good0.png", "--out", tmp_path / "p")
    written = re.findall(r"^wrote (.+)$", out, re.M)
    assert code == 0 and len(set(written)) == 2 and all(Path(p).is_file() for p in written)


def test_a_truncated_video_says_how_many_frames_it_got(cli, tmp_path):
    rng = np.random.default_rng(0)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for _ in range(20):
        small = rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)
        writer.write(cv2.resize(small, (64, 48), interpolation=cv2.INTER_LINEAR))
    writer.release()
    blob = video.read_bytes()
    video.write_bytes(blob[: len(blob) // 2])
    capture = cv2.VideoCapture(str(video))
    announced = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    capture.release()
    assert announced == 20
    code, out, _ = cli("prepare", video, tmp_path / "out", "--masks", "none")
    assert code == 0
    summary = json.loads((tmp_path / "out" / "prepare.json").read_text())
    got = summary["frames_read"]
    assert 0 < got < 20 and summary["frames_reported"] == 20
    lines = [line for line in out.splitlines() if line.startswith("warning:") and "clip.avi" in line]
    assert len(lines) == 1 and f"after {got} of the 20 frames" in lines[0], out
