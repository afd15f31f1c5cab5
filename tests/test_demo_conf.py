"""``cyclecorr demo --set``: typed by ``cyclecorr.demo.default_conf``; the flags map onto the same keys."""

from __future__ import annotations

import pytest

import cyclecorr.demo as demo
from cyclecorr.cli import main


@pytest.fixture
def captured(monkeypatch):
    seen = []
    monkeypatch.setattr(demo, "run_demo", lambda conf, console=None: seen.append(conf))
    return seen


def test_set_reaches_the_config(captured, tmp_path):
    assert main(["demo", "--set", "train.steps_identical=40", "--set", "sim.train_frames=50",
                 "--set", "train.size=[64, 96]", "--set", "eval.resize=128", "--out", str(tmp_path / "r")]) == 0
    (conf,) = captured
    assert conf["train"]["steps_identical"] == 40 and conf["sim"]["train_frames"] == 50
    assert conf["train"]["size"] == [64, 96] and conf["eval"]["resize"] == 128
    assert conf["out"] == str(tmp_path / "r") and conf["train"]["steps_cycle"] == demo.default_conf["train"]["steps_cycle"]


def test_flags_map_onto_the_same_keys_and_set_wins(captured):
    assert main(["demo", "--tiny", "--steps-cycle", "7", "--size", "64x96", "--max-pairs", "3", "--seed", "2",
                 "--no-progress", "--set", "train.steps_cycle=9"]) == 0
    (conf,) = captured
    tiny = demo.tiny_conf()
    assert conf["train"]["steps_cycle"] == 9 and conf["train"]["size"] == [64, 96]
    assert conf["eval"]["max_pairs"] == 3 and conf["seed"] == 2 and conf["progress"] is False
    assert conf["sim"]["train_frames"] == tiny["sim"]["train_frames"]
    assert demo.build_conf([{"train": {"steps_cycle": 9}}], tiny=True) == {**tiny, "train": {**tiny["train"], "steps_cycle": 9}}


@pytest.mark.parametrize(
    "item, message",
    [("train.steps_identicl=40", "unknown configuration key 'train.steps_identicl' (did you mean 'train.steps_identical'"),
     ("train.steps_identical=many", "config train.steps_identical: expected int, got 'many'"),
     ("sim.size=[96, x]", "config sim.size: expected a list of int"),
     ("train=3", "config train: expected mapping"),
     ("train.steps_identical=[1", "--set train.steps_identical=[1, line 1"),
     ("train.steps_identical", "must look like key.sub=value")],
)
def test_bad_set_is_one_line_naming_the_key(captured, capsys, item, message):
    assert main(["demo", "--set", item]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert captured == []
