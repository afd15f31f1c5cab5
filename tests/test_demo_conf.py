"""``cyclecorr demo --set``: typed by ``cyclecorr.demo.default_conf``; the flags map onto the same keys."""

from __future__ import annotations

import pytest

import cyclecorr.demo as demo
import cyclecorr.losses as demo_losses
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


class RenamedCycleLoss(demo_losses.CycleLoss):
    """The cycle loss under a name that does not start with "cycle" (registered by the test)."""


class RenamedIdenticalLoss(demo_losses.IdenticalViewLoss):
    """The identical-view loss under a name that starts with "cycle" (registered by the test)."""


@pytest.fixture
def renamed_losses(monkeypatch):
    monkeypatch.setitem(demo_losses.LOSSES._entries, "loop", RenamedCycleLoss)
    monkeypatch.setitem(demo_losses.LOSSES._entries, "cycle-free", RenamedIdenticalLoss)


def test_the_demo_runs_go_by_what_the_losses_declare_not_by_their_names(renamed_losses, tmp_path, caplog):
    """Which steps a run takes and whether the paper's CCL settings are checked follow the loss's
    ``required_data_keys`` (reads B, no given correspondences), whatever the loss is called."""
    from cyclecorr.demo.pipeline import is_cycle_loss

    assert [is_cycle_loss(n) for n in ("cycle", "cycle+identical", "identical", "distributional")] == [
        True, True, False, False]
    assert is_cycle_loss("loop") and not is_cycle_loss("cycle-free")
    conf = demo.build_conf([{"train": {"steps_identical": 3, "steps_cycle": 5,
                                       "overrides": ["loss.quantile=0.5"]}}], tiny=True)
    frames = tmp_path / "frames"
    with caplog.at_level("WARNING", logger="cyclecorr.demo"):
        loop = demo.training_conf(conf, "loop", frames, tmp_path / "a", None)
    assert loop["trainer"]["max_steps"] == 5 and "non-paper loss settings" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="cyclecorr.demo"):
        free = demo.training_conf(conf, "cycle-free", frames, tmp_path / "b", None)
    assert free["trainer"]["max_steps"] == 3 and "non-paper" not in caplog.text
    assert demo.training_conf(conf, "identical", frames, tmp_path / "c", None)["trainer"]["max_steps"] == 3
    assert demo.training_conf(conf, "cycle+identical", frames, tmp_path / "d", None)["trainer"]["max_steps"] == 5
    with pytest.raises(ValueError, match="loss.name: 'nope' is not allowed"):
        demo.training_conf(conf, "nope", frames, tmp_path / "e", None)
