"""``--loss`` / ``loss.name`` and ``--kind`` / ``data.kind`` take what the loss and data-kind
registries hold: a name registered later is accepted, an unknown one is an error listing them."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from cyclecorr.cli import main
from cyclecorr.commands import train as train_command
from cyclecorr.conf import ConfigValueError
from cyclecorr.losses import LOSSES, IdenticalViewLoss, create_loss, needs_correspondences
from cyclecorr.names import UnknownNameError
from cyclecorr.train.config import build_config, parse_override
from cyclecorr.train.datasets import DATA_KINDS, DataKind, build_dataset
from cyclecorr.train.module import loss_conf
from cyclecorr.train.run import check_loss_matches_data


class ScaledIdenticalLoss(IdenticalViewLoss):
    """A loss registered by the test (the identical-view loss under another name)."""

    default_conf = {"temperature": 0.03, "reduction": "mean", "scale": 2.0}


@pytest.fixture
def test_loss(monkeypatch):
    # into the registry itself: the config rule and the CLI hold that object, not a module attribute
    monkeypatch.setitem(LOSSES._entries, "test-scaled", ScaledIdenticalLoss)
    return "test-scaled"


@pytest.fixture
def test_kind(monkeypatch):
    built = []

    def build(conf, size, length):
        built.append((conf["data"]["root"], size, length))
        return ["item"] * length

    monkeypatch.setitem(DATA_KINDS._entries, "test-pairs", DataKind(build, True, "pairs made up by the test"))
    return "test-pairs", built


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    train_command.add_arguments(p)
    return p


def test_a_registered_loss_is_accepted_by_config_and_cli(test_loss, capsys):
    conf = build_config("cpu", [parse_override(f"loss.name={test_loss}")])
    assert conf["loss"]["name"] == test_loss
    # its settings: the training loss section's values for the keys its default_conf names
    assert loss_conf(conf) == {"temperature": conf["loss"]["temperature"], "reduction": conf["loss"]["reduction"]}
    loss = create_loss(test_loss, loss_conf(conf))
    assert isinstance(loss, ScaledIdenticalLoss) and loss.conf["scale"] == 2.0
    assert not needs_correspondences(test_loss) and needs_correspondences("distributional")
    assert parser().parse_args(["--loss", test_loss]).loss == test_loss
    assert main(["train", "--config", "cpu", "--loss", test_loss, "--print-config"]) == 0
    assert f"name: {test_loss}" in capsys.readouterr().out


def test_unknown_loss_lists_the_registered_ones(test_loss, capsys):
    with pytest.raises(ConfigValueError, match=r"loss.name: 'nope' is not allowed; loss.name must be cycle, .*test-scaled"):
        build_config(None, [parse_override("loss.name=nope")])
    with pytest.raises(SystemExit):
        parser().parse_args(["--loss", "nope"])
    err = capsys.readouterr().err
    assert "argument --loss: unknown loss 'nope'; registered: cycle, cycle+identical, distributional" in err
    assert "test-scaled" in err
    conf = build_config(None)
    conf["loss"]["name"] = "nope"  # past the config checks: building the loss says the same
    with pytest.raises(UnknownNameError, match="unknown loss 'nope'; registered: cycle"):
        loss_conf(conf)


def test_a_registered_data_kind_is_accepted_built_and_listed(test_kind, capsys):
    name, built = test_kind
    conf = build_config("cpu", [parse_override(f"data.kind={name}"), parse_override("data.root=somewhere"),
                                parse_override("loss.name=distributional")])
    assert parser().parse_args(["--kind", name]).kind == name
    check_loss_matches_data(conf)  # the kind says it gives correspondences
    t = conf["trainer"]
    assert len(build_dataset(conf)) == t["batches_per_epoch"] * t["batch_size"]
    assert built == [("somewhere", tuple(conf["data"]["size"]), t["batches_per_epoch"] * t["batch_size"])]
    with pytest.raises(ValueError, match=rf"loss 'cycle' does not fit data.kind '{name}': the distributional loss "
                                         rf"needs correspondences \(kind .*{name}.*\); the other losses need unordered "
                                         r"images \(kind unordered\)"):
        check_loss_matches_data(build_config("cpu", [parse_override(f"data.kind={name}")]))
    assert main(["train", "--list"]) == 0
    kinds = capsys.readouterr().out.split("kinds:")[1]
    assert any(line.split() == [name, *"pairs made up by the test".split()] for line in kinds.splitlines())


def test_unknown_kind_lists_the_registered_ones(capsys):
    with pytest.raises(ConfigValueError, match=r"data.kind: 'nope' is not allowed; data.kind must be collage, "
                                               r"correspondences, rgbd or unordered"):
        build_config(None, [parse_override("data.kind=nope")])
    with pytest.raises(SystemExit) as info:
        main(["train", "--kind", "nope", "--print-config"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --kind: unknown data kind 'nope'; registered: collage, correspondences, rgbd, unordered" in err
    conf = build_config(None, [parse_override("data.root=x")])
    conf["data"]["kind"] = "nope"  # past the config checks: the builder says the same
    with pytest.raises(UnknownNameError, match="unknown data kind 'nope'; registered: collage, correspondences"):
        build_dataset(conf)


def test_help_names_the_kinds_without_importing_torch():
    """argparse formats the help from the option texts: the kind names are read (cheap), the losses not."""
    code = (
        "import sys\n"
        "from cyclecorr.cli import main\n"
        "try:\n"
        "    main(['train', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print('torch imported' if 'torch' in sys.modules else 'no torch')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "collage, correspondences, rgbd, unordered" in out and "--loss LOSS" in out
    assert out.strip().endswith("no torch")


# -- what each registered loss and data kind declares (the trainer reads it, never the names) -----
# (reads B's descriptors, trains on given correspondences, a mean teacher of B can serve it)
LOSS_PROPERTIES = {
    "identical": (False, False, False),
    "cycle": (True, False, True),
    "cycle+identical": (True, False, True),
    "distributional": (True, True, False),
}


@pytest.mark.parametrize("name", LOSSES.list())
def test_every_registered_loss_declares_its_data_and_the_trainer_follows(name):
    import torch

    from cyclecorr.losses import teacher_losses, uses_image_b
    from cyclecorr.train.module import DescriptorTrainer

    assert name in LOSS_PROPERTIES, f"a new loss {name!r}: add what it declares to LOSS_PROPERTIES"
    reads_b, supervised, teacher = LOSS_PROPERTIES[name]
    cls = LOSSES.get(name)
    assert {"desc_a", "points_a", "valid"} <= set(cls.required_data_keys)
    assert uses_image_b(name) == reads_b == ("desc_b" in cls.required_data_keys)
    assert needs_correspondences(name) == supervised
    assert (name in teacher_losses()) == teacher
    # the built loss takes the configuration's loss settings (its sub-losses all but the reduction)
    conf = build_config("cpu", [parse_override(o) for o in (
        f"loss.name={name}", "loss.temperature=0.2", "loss.quantile=0.5", "loss.variance_unit=pixels",
        "loss.reduction=sum", "loss.weight_identical=0.3", "model.pretrained=false", "data.size=[64, 64]",
        "data.kind=" + ("rgbd" if supervised else "unordered"))])

    def leaves(d, sub=False):
        for key, value in d.items():
            if isinstance(value, dict):
                yield from leaves(value, sub=True)
            else:
                yield key, value, sub

    module = DescriptorTrainer(conf)
    for key, value, sub in leaves(module.loss.conf):
        assert value == ("sum" if sub and key == "reduction" else conf["loss"][key]), key
    assert module.supervised == supervised
    if supervised:
        return
    # an unordered step describes B exactly when the loss reads it
    stacks = []
    module.model.register_forward_pre_hook(lambda net, args: stacks.append(args[0].shape[0]))
    torch.manual_seed(0)
    images = torch.rand(4, 3, 64, 64)
    data = module.unordered_inputs({"image_a": images[:2], "image_b": images[2:]})
    assert stacks == [6 if reads_b else 4]
    assert (data["desc_b"] is not None) == reads_b
    module.loss(data)  # what it declares is what it gets


@pytest.mark.parametrize("name", DATA_KINDS.list())
def test_every_registered_data_kind_declares_whether_it_draws_from_an_image_folder(name):
    from cyclecorr.train.config import check_option_combinations
    from cyclecorr.train.datasets import is_image_folder

    kind = DATA_KINDS.get(name)
    assert is_image_folder(name) == (name == "unordered") == (not kind.correspondences)
    conf = build_config("cpu", [parse_override(f"data.kind={name}")])
    conf["pairing"]["mode"] = "retrieval"  # retrieval pairs the images of a folder, nothing else
    if is_image_folder(name):
        check_option_combinations(conf)
    else:
        with pytest.raises(ConfigValueError, match="brings its own pairs"):
            check_option_combinations(conf)
    assert not is_image_folder("no-such-kind")
