"""A small hostile corpus, built once per session in a temporary folder (no downloads).

Broken, empty and truncated images; malformed COCO files and pair lists; bad YAML configs; broken
checkpoints; and a tiny valid model and dataset next to them, so each command can be run on
exactly one bad thing at a time.
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image


class _RunsCode:
    """A pickle that would call a function when loaded."""

    def __reduce__(self):
        return (os.getcwd, ())


def _photo(rng: np.random.Generator, h: int = 48, w: int = 64) -> np.ndarray:
    """A smooth random image (blobs, not noise) so that prepare's blur test keeps it."""
    small = rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8)
    big = np.asarray(Image.fromarray(small).resize((w, h), Image.BILINEAR)).astype(np.int16)
    big += rng.integers(-40, 40, big.shape, dtype=np.int16)  # texture for the sharpness test
    return big.clip(0, 255).astype(np.uint8)


@pytest.fixture(scope="session")
def hostile(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("hostile")
    rng = np.random.default_rng(0)
    files: dict[str, Path] = {"root": root}

    # images: three good ones and five bad ones in one folder
    images = root / "images"
    images.mkdir()
    for i in range(3):
        Image.fromarray(_photo(rng)).save(images / f"good{i}.png")
    png = (images / "good0.png").read_bytes()
    (images / "empty.png").write_bytes(b"")
    (images / "truncated.png").write_bytes(png[: len(png) // 3])
    (images / "random.jpg").write_bytes(rng.integers(0, 255, 3000, dtype=np.uint8).tobytes())
    (images / "text.jpg").write_text("this is not an image\n")
    files["images"] = images

    # COCO: a valid file over good and broken images, and malformed files
    coco = root / "coco"
    coco.mkdir()
    names = ["good0.png", "good1.png", "good2.png", "truncated.png", "missing.png"]
    for name in names[:4]:
        (coco / name).write_bytes((images / name).read_bytes())
    doc = {
        "images": [{"id": i, "file_name": n, "width": 64, "height": 48} for i, n in enumerate(names)],
        "annotations": [{"id": i, "image_id": i, "category_id": 1, "keypoints": [10, 10, 2, 30, 20, 2, 50, 40, 2]}
                        for i in range(len(names))],
        "categories": [{"id": 1, "name": "thing", "keypoints": ["a", "b", "c"]}],
    }
    (coco / "annotations.json").write_text(json.dumps(doc))
    bad = root / "coco_bad"
    bad.mkdir()
    text = json.dumps(doc)
    (bad / "truncated.json").write_text(text[: len(text) // 2])
    (bad / "empty.json").write_text("")
    (bad / "list.json").write_text("[1, 2, 3]")
    (bad / "no_images.json").write_text(json.dumps({"annotations": [], "categories": []}))
    (bad / "bad_keypoints.json").write_text(json.dumps({**doc, "annotations": [
        {"id": 0, "image_id": 0, "category_id": 1, "keypoints": "oops"}]}))
    files["coco"] = coco / "annotations.json"
    files["coco_bad"] = bad

    # pair lists (training) and correspondence indexes (evaluation)
    pairs = root / "pairs"
    pairs.mkdir()
    (pairs / "three_fields.txt").write_text("good0.png good1.png good2.png\n")
    (pairs / "missing_image.txt").write_text(f"{images / 'good0.png'} {images / 'nope.png'}\n")
    (pairs / "empty.txt").write_text("# nothing\n")
    (pairs / "same.txt").write_text(f"{images / 'good0.png'} {images / 'good0.png'}\n")
    corr = root / "corr"
    corr.mkdir()
    for name in ("good0.png", "good1.png", "truncated.png"):
        (corr / name).write_bytes((images / name).read_bytes())
    (corr / "ok.txt").write_text("10 10 12 11\n20 20 22 21\n")
    (corr / "bad.txt").write_text("10 10 twelve 11\n")
    (corr / "pairs.txt").write_text(
        "good0.png good1.png ok.txt\ngood0.png good1.png bad.txt\ngood0.png truncated.png ok.txt\n"
        "good0.png absent.png ok.txt\n"
    )
    files["pairs"] = pairs
    files["corr"] = corr / "pairs.txt"

    # configs
    configs = root / "configs"
    configs.mkdir()
    for name, body in {
        "malformed.yaml": "optim:\n  lr: [1e-3,\n",
        "tabs.yaml": "optim:\n\tlr: 1\n",
        "type.yaml": "trainer: {batch_size: four}\n",
        "list_for_mapping.yaml": "loss: [cycle]\n",
        "mapping_for_list.yaml": "data: {size: {h: 64, w: 64}}\n",
        "unknown.yaml": "trainer: {batch_sise: 4}\n",
        "top_list.yaml": "- a\n- b\n",
        "range.yaml": "loss: {quantile: 2}\n",
        "binary.yaml": None,
    }.items():
        if body is None:
            (configs / name).write_bytes(b"\xff\xfe\x00garbage\x00")
        else:
            (configs / name).write_text(body)
    (configs / "good.yaml").write_text("optim: {lr: 3e-4}\n")
    files["configs"] = configs

    # checkpoints
    from cyclecorr.models import create_model, save_model

    torch.manual_seed(0)
    net = create_model("timm:mobilenetv3_small_050", dim=8, pretrained=False, head={"hidden_dim": 8})
    ckpts = root / "ckpt"
    model = save_model(net, ckpts / "good.safetensors")
    blob = model.read_bytes()
    (ckpts / "truncated.safetensors").write_bytes(blob[: len(blob) // 2])
    (ckpts / "empty.safetensors").write_bytes(b"")
    (ckpts / "random.safetensors").write_bytes(rng.integers(0, 255, 4096, dtype=np.uint8).tobytes())
    torch.save({"state_dict": {f"model.{k}": v for k, v in net.state_dict().items()}}, ckpts / "good.ckpt")
    blob = (ckpts / "good.ckpt").read_bytes()
    (ckpts / "truncated.ckpt").write_bytes(blob[: len(blob) // 2])
    (ckpts / "empty.ckpt").write_bytes(b"")
    (ckpts / "random.ckpt").write_bytes(rng.integers(0, 255, 4096, dtype=np.uint8).tobytes())
    torch.save({"state_dict": {"model.w": torch.zeros(1)}, "x": _RunsCode()}, ckpts / "code.ckpt")
    with open(ckpts / "pickle.ckpt", "wb") as f:
        pickle.dump({"state_dict": _RunsCode()}, f)
    torch.save({"epoch": 3}, ckpts / "no_weights.ckpt")
    files["model"] = model
    files["ckpt"] = ckpts

    # a regular file, to put outputs on or below
    (root / "a_file").write_text("not a folder\n")
    files["file"] = root / "a_file"
    return files


@pytest.fixture(scope="session")
def bomb(tmp_path_factory):
    """A PNG whose header declares more pixels than PIL decodes (a decompression bomb), 1-bit so
    that writing it costs little."""
    folder = tmp_path_factory.mktemp("bomb")
    path = folder / "bomb.png"
    side = int((2 * Image.MAX_IMAGE_PIXELS) ** 0.5) + 16
    Image.new("1", (side, side)).save(path)
    return path


@pytest.fixture
def cli(capsys):
    """``cli(*argv) -> (exit code, stdout, stderr)``, in-process; fails on any traceback."""
    from cyclecorr.cli import main

    def run(*argv: str) -> tuple[int, str, str]:
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exit_:  # argparse errors
            code = exit_.code
        out, err = capsys.readouterr()
        assert "Traceback" not in out + err, out + err
        return code, out, err

    return run
