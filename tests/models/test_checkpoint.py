"""Checkpoints: safetensors + config round trip, clear errors for files that are not checkpoints."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

import cyclecorr
from cyclecorr.models import DescriptorNet, create_model, load_model, save_model
from cyclecorr.models.checkpoint import FORMAT_NAME, read_checkpoint_info


@pytest.fixture(scope="module")
def trained_like_model() -> DescriptorNet:
    """A small model whose weights and batch-norm statistics differ from any fresh build."""
    torch.manual_seed(0)
    net = create_model("timm:mobilenetv3_small_050", dim=16, pretrained=False, head={"hidden_dim": 8})
    net.train()
    with torch.no_grad():
        net(torch.rand(2, 3, 48, 64))  # updates the running statistics
        for p in net.head.parameters():
            p.add_(0.1)
    return net.eval()


def test_round_trip_gives_identical_outputs(tmp_path, trained_like_model):
    path = save_model(trained_like_model, tmp_path / "ckpt" / "model.safetensors", extra={"step": 7})
    assert path == tmp_path / "ckpt" / "model.safetensors" and path.is_file()
    loaded = load_model(path)
    assert not loaded.training
    assert loaded.config == trained_like_model.config
    images = torch.rand(2, 3, 45, 61)
    with torch.no_grad():
        assert torch.equal(loaded(images), trained_like_model(images))
        assert torch.equal(loaded.describe(images), trained_like_model.describe(images))
    for key, value in trained_like_model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key

    sidecar = json.loads(path.with_suffix(".json").read_text())
    assert sidecar["format"] == FORMAT_NAME and sidecar["format_version"] == 1
    assert sidecar["cyclecorr_version"] == cyclecorr.__version__
    assert sidecar["config"] == trained_like_model.config and sidecar["extra"] == {"step": 7}
    assert read_checkpoint_info(path)["extra"] == {"step": 7}


def test_directory_paths(tmp_path, trained_like_model):
    written = save_model(trained_like_model, tmp_path / "run")
    assert written == tmp_path / "run" / "model.safetensors"
    assert (tmp_path / "run" / "model.json").is_file()
    loaded = load_model(tmp_path / "run", map_location=torch.device("cpu"))
    assert loaded.dim == 16
    with pytest.raises(ValueError, match="must end in .safetensors"):
        save_model(trained_like_model, tmp_path / "model.pt")


def test_round_trip_of_the_default_lite0_model(tmp_path, lite0_model):
    path = save_model(lite0_model, tmp_path / "lite0.safetensors")
    loaded = load_model(path)
    images = torch.rand(1, 3, 40, 56)
    with torch.no_grad():
        assert torch.equal(loaded(images), lite0_model(images))


def test_loading_needs_no_training_code(tmp_path, trained_like_model):
    """A fresh interpreter that cannot import cyclecorr.train / data / lightning still loads it."""
    path = save_model(trained_like_model, tmp_path / "m.safetensors")
    code = (
        "import sys\n"
        "for name in ('cyclecorr.train', 'cyclecorr.data', 'cyclecorr.losses', 'lightning', 'pytorch_lightning'):\n"
        "    sys.modules[name] = None\n"
        "import torch\n"
        "from cyclecorr.models import load_model\n"
        f"net = load_model({str(path)!r})\n"
        "print(tuple(net(torch.rand(1, 3, 16, 16)).shape))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(cyclecorr.__file__).parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(1, 16, 2, 2)"


def _metadata(cfg: dict, **over: str) -> dict[str, str]:
    meta = {"format": FORMAT_NAME, "format_version": "1", "cyclecorr_version": "0.1.0",
            "config": json.dumps(cfg), "extra": "{}"}
    meta.update(over)
    return meta


def test_bad_files_raise_clear_errors(tmp_path, trained_like_model):
    config = trained_like_model.config
    tensors = {k: v.contiguous() for k, v in trained_like_model.state_dict().items()}

    with pytest.raises(FileNotFoundError, match="absent.safetensors: checkpoint not found"):
        load_model(tmp_path / "absent.safetensors")

    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match="junk.safetensors: not a safetensors file"):
        load_model(junk)

    pickle_file = tmp_path / "model.pth"
    torch.save(tensors, pickle_file)
    with pytest.raises(ValueError, match="model.pth: not a safetensors file"):
        load_model(pickle_file)

    plain = tmp_path / "plain.safetensors"
    save_file(tensors, str(plain))
    with pytest.raises(ValueError, match="plain.safetensors: safetensors file without cyclecorr metadata"):
        load_model(plain)

    other = tmp_path / "other.safetensors"
    save_file(tensors, str(other), metadata=_metadata(config, format="someone-else"))
    with pytest.raises(ValueError, match="other.safetensors: format is 'someone-else'"):
        load_model(other)

    newer = tmp_path / "newer.safetensors"
    save_file(tensors, str(newer), metadata=_metadata(config, format_version="2"))
    with pytest.raises(ValueError, match="newer.safetensors: format version 2 is newer"):
        load_model(newer)

    broken_config = tmp_path / "config.safetensors"
    save_file(tensors, str(broken_config), metadata=_metadata(config, config="{not json"))
    with pytest.raises(ValueError, match="config.safetensors: missing or invalid 'config'"):
        load_model(broken_config)

    unknown_backbone = tmp_path / "backbone.safetensors"
    save_file(tensors, str(unknown_backbone), metadata=_metadata({**config, "backbone": "nope"}))
    with pytest.raises(ValueError, match="backbone.safetensors: cannot build the model"):
        load_model(unknown_backbone)

    missing = tmp_path / "missing.safetensors"
    save_file({k: v for k, v in tensors.items() if k != "head.3.weight"}, str(missing), metadata=_metadata(config))
    with pytest.raises(ValueError, match="missing.safetensors.*missing tensors .*head.3.weight"):
        load_model(missing)

    reshaped = tmp_path / "reshaped.safetensors"
    save_file({**tensors, "head.3.bias": torch.zeros(3)}, str(reshaped), metadata=_metadata(config))
    with pytest.raises(ValueError, match="reshaped.safetensors.*other shapes .*head.3.bias"):
        load_model(reshaped)

    extra = tmp_path / "extra.safetensors"
    save_file({**tensors, "stray": torch.zeros(1)}, str(extra), metadata=_metadata(config))
    with pytest.raises(ValueError, match="extra.safetensors.*unexpected tensors .*stray"):
        load_model(extra)

    with pytest.raises(TypeError, match="no config dict"):
        save_model(torch.nn.Linear(2, 2), tmp_path / "linear.safetensors")
