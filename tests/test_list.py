"""``cyclecorr list`` and ``cyclecorr evaluate --list``: every registry, by name."""

from __future__ import annotations

from cyclecorr.cli import main
from cyclecorr.registry import KINDS, listings


def test_listings_cover_the_registries():
    from cyclecorr.eval.datasets import FORMATS
    from cyclecorr.eval.methods import list_methods
    from cyclecorr.losses import LOSSES
    from cyclecorr.models import list_backbones
    from cyclecorr.train.config import PRESETS
    from cyclecorr.train.datasets import DATA_KINDS

    found = listings()
    assert list(found) == list(KINDS)
    assert set(list_methods()) <= set(found["methods"]) and "PATH" in found["methods"]
    assert set(found["formats"]) == set(FORMATS)
    assert set(list_backbones()) <= set(found["backbones"])
    assert set(found["presets"]) == set(PRESETS)
    assert set(found["losses"]) == set(LOSSES)
    assert set(found["kinds"]) == set(DATA_KINDS)
    assert all(text for entries in found.values() for text in entries.values())


def test_list_command(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for heading in KINDS:
        assert f"{heading}:" in out
    assert main(["list", "presets", "losses"]) == 0
    out = capsys.readouterr().out
    assert "fixed-camera" in out and "cycle+identical" in out and "methods:" not in out
    assert main(["list", "nonsense"]) == 1
    assert "unknown list nonsense" in capsys.readouterr().err


def test_evaluate_list(capsys):
    assert main(["evaluate", "--list"]) == 0
    out = capsys.readouterr().out
    assert "methods:" in out and "formats:" in out and "sift" in out and "coco" in out
    assert main(["evaluate", "--format", "coco"]) == 1
    assert "--data, --method, --out required" in capsys.readouterr().err


def test_train_list(capsys):
    """``cyclecorr train --list``: the names ``--backbone``, ``--config``, ``--loss`` and ``--kind`` take, from their
    registries."""
    from cyclecorr.losses import list_losses
    from cyclecorr.models import list_backbones
    from cyclecorr.train.config import PRESETS
    from cyclecorr.train.datasets import data_kind_names

    assert main(["train", "--list"]) == 0
    out = capsys.readouterr().out
    blocks = {block.split(":\n")[0]: block for block in out.strip().split("\n\n")}
    assert list(blocks) == ["backbones", "presets", "losses", "kinds"]
    for kind, names in (("backbones", list_backbones()), ("presets", PRESETS), ("losses", list_losses()),
                        ("kinds", data_kind_names())):
        assert names and all(f"\n  {name} " in blocks[kind] for name in names), kind
    assert "timm:<name>" in blocks["backbones"]


def test_python_dash_m_runs_the_command():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "cyclecorr", "list", "losses"], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and "cycle+identical" in out.stdout, out.stderr
