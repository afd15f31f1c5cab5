"""One scan of the training folder comes first: the fixed-camera test, the masks and the dataset
all use its readable images, so a bad file is skipped, named and counted on every path (the
default ``--recipe auto`` included) instead of crashing the camera test or refusing the folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image


@pytest.fixture
def stub_train(monkeypatch):
    """Replace the training itself: build the dataset as ``train`` would and record it."""
    seen = {}

    def fake(conf, resume=None, images=None, **kwargs):
        from cyclecorr.train.datasets import build_dataset

        data = build_dataset(conf, images=images)
        seen.update(paths=sorted(p.name for p in data.paths), skipped=sorted(Path(p).name for p in data.skipped))
        out = Path(conf["out"])
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps({"sentence": "stub"}))
        return out / "model.safetensors"

    monkeypatch.setattr("cyclecorr.train.run.train", fake)
    return seen


def _folder(hostile, tmp_path, extra: dict[str, bytes]) -> Path:
    folder = tmp_path / "images"
    folder.mkdir()
    for name in ("good0.png", "good1.png", "good2.png"):
        (folder / name).write_bytes((hostile["images"] / name).read_bytes())
    for name, blob in extra.items():
        (folder / name).write_bytes(blob)
    return folder


@pytest.mark.parametrize("recipe", ["auto", "none"])
@pytest.mark.parametrize("bad", ["bomb", "truncated"])
def test_a_bad_file_is_skipped_on_the_default_path(hostile, bomb, cli, tmp_path, caplog, stub_train, recipe, bad):
    blob = bomb.read_bytes() if bad == "bomb" else (hostile["images"] / "truncated.png").read_bytes()
    folder = _folder(hostile, tmp_path, {f"{bad}.png": blob})
    code, out, _ = cli("train", "--data", folder, "--out", tmp_path / "run", "--recipe", recipe)
    assert code == 0, out
    assert stub_train == {"paths": ["good0.png", "good1.png", "good2.png"], "skipped": [f"{bad}.png"]}
    lines = [r.getMessage() for r in caplog.records if "unreadable" in r.getMessage()]
    assert len(lines) == 1 and "1 of 4 images unreadable" in lines[0] and f"{bad}.png" in lines[0], lines
    if bad == "bomb":
        assert "too large to decode safely" in lines[0]


def test_the_camera_test_gets_the_readable_images(hostile, tmp_path, monkeypatch):
    """``detect_recipe(paths=...)``: the camera test reads only the given images."""
    from cyclecorr.data.folder import scan_images
    from cyclecorr.train.recipe import detect_recipe

    folder = _folder(hostile, tmp_path, {"text.png": b"not an image"})
    given = []
    monkeypatch.setattr("cyclecorr.foreground.camera_report",
                        lambda paths, **kw: given.extend(paths) or {"fixed_camera": False})
    scan = scan_images(folder)
    assert scan.total == 4 and list(scan.skipped) == [str(folder / "text.png")]
    assert detect_recipe(folder, tmp_path / "run", paths=scan.paths) is None
    assert sorted(p.name for p in given) == ["good0.png", "good1.png", "good2.png"]


@pytest.mark.parametrize("recipe", ["auto", "none"])
def test_a_16_bit_grayscale_png_is_read(hostile, cli, tmp_path, stub_train, recipe):
    rng = np.random.default_rng(1)
    folder = _folder(hostile, tmp_path, {})
    Image.fromarray(rng.integers(0, 65535, (48, 64)).astype(np.uint16)).save(folder / "gray16.png")
    assert Image.open(folder / "gray16.png").mode == "I;16"
    code, out, err = cli("train", "--data", folder, "--out", tmp_path / "run", "--recipe", recipe)
    assert code == 0, err
    assert stub_train["paths"] == ["good0.png", "good1.png", "good2.png", "gray16.png"]
    from cyclecorr.data.images import load_image

    image = load_image(folder / "gray16.png")
    assert image.shape == (48, 64, 3) and 100 < image.mean() < 155  # scaled, not clipped to white
