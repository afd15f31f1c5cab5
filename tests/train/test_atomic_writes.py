"""Every writer of a run file goes through one atomic write with one temporary name (a hidden
``.NAME.tmp`` beside the file), and the next start of a run removes what a kill left."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

import cyclecorr
from cyclecorr import files
from cyclecorr.files import atomic_path, atomic_write_bytes, atomic_write_text, partial_path
from cyclecorr.models import create_model, save_model
from cyclecorr.train.callbacks import RunFolderCheckpointIO
from cyclecorr.train.pairing import write_neighbours
from cyclecorr.train.resume import remove_partial_files
from cyclecorr.train.validation import unvalidated_summary, write_split, write_summary


def test_atomic_write_replaces_whole_and_cleans_up_on_error(tmp_path):
    target = tmp_path / "summary.json"
    atomic_write_text(target, "old")
    atomic_write_bytes(target, b"new")
    assert target.read_text() == "new" and partial_path(target) == tmp_path / ".summary.json.tmp"
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert target.read_text() == "new" and not partial_path(target).exists()


def test_a_kill_mid_write_leaves_nothing_after_the_next_start(tmp_path, monkeypatch):
    """A kill between writing the temporary file and renaming it (``os.replace`` never runs) leaves
    the temporary file of each run-file writer; all of them follow the one name rule and the
    start's cleanup removes every one."""
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "validation").mkdir()
    left: list[tuple[Path, Path]] = []
    monkeypatch.setattr(files.os, "replace", lambda src, dst: left.append((Path(src), Path(dst))))

    net = create_model("timm:mobilenetv3_small_050", dim=8, pretrained=False)
    write_split(out / "split.json", ["a.png"], ["b.png"], 0, "photos")
    write_summary(out, unvalidated_summary(out, 3))
    write_neighbours(out / "neighbours.json", ["a.png", "b.png"], [[1], [0]], 1, (32, 32))
    atomic_write_text(out / "config.yaml", "a: 1\n")
    save_model(net, out / "model.safetensors")
    save_model(net, out / "validation" / "step=3.safetensors")
    RunFolderCheckpointIO().save_checkpoint({"state_dict": {"w": torch.zeros(2)}}, out / "checkpoints" / "last.ckpt")

    targets = {dst.relative_to(out).as_posix() for _, dst in left}
    assert targets == {"split.json", "summary.json", "neighbours.json", "config.yaml", "model.safetensors",
                       "model.json", "validation/step=3.safetensors", "validation/step=3.json",
                       "checkpoints/last.ckpt"}
    for src, dst in left:
        assert src == partial_path(dst) and src.is_file(), (src, dst)
    removed = remove_partial_files(out, out / "checkpoints", out / "validation")  # what train() calls first
    assert sorted(removed) == sorted(src for src, _ in left)
    assert not [p for p in out.rglob("*") if p.is_file()]


def test_the_temporary_name_rule_lives_in_one_place():
    package = Path(cyclecorr.__file__).parent
    others = [p for p in package.rglob("*.py") if p.name != "files.py" or p.parent != package]
    offenders = [str(p.relative_to(package)) for p in others
                 if re.search(r"""\.tmp["']|mkstemp|NamedTemporaryFile""", p.read_text())]
    assert not offenders, offenders
