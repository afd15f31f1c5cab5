"""Configuration checks: YAML 1.2 floats, types against the defaults, ranges, malformed YAML."""

from __future__ import annotations

import pytest

from cyclecorr.cli import main
from cyclecorr.conf import ConfigValueError, load_yaml, merge_conf
from cyclecorr.train.config import CONF_TYPES, DEFAULT_CONF, build_config, load_preset, parse_override


def test_exponent_floats_are_floats_in_files_and_overrides(tmp_path):
    path = tmp_path / "lr.yaml"
    path.write_text("optim: {lr: 3e-4, weight_decay: 1E-2}\nloss: {temperature: .5}\n")
    conf = build_config(str(path), [parse_override("loss.quantile=5e-1")])
    assert conf["optim"] == {"lr": 3e-4, "weight_decay": 1e-2}
    assert conf["loss"]["temperature"] == 0.5 and conf["loss"]["quantile"] == 0.5
    # the rest of YAML stays as it was: ints, strings, null, bools
    assert load_yaml("[1, 1_000, abc, null, true, 1.5, -2e3]", "t") == [1, 1000, "abc", None, True, 1.5, -2000.0]


def test_ints_become_floats_and_bools_are_not_ints():
    conf = build_config(None, [parse_override("optim.lr=1"), parse_override("loss.quantile=1")])
    assert isinstance(conf["optim"]["lr"], float) and conf["optim"]["lr"] == 1.0
    with pytest.raises(ValueError, match="trainer.batch_size: expected int, got True"):
        build_config(None, [parse_override("trainer.batch_size=true")])


@pytest.mark.parametrize(
    "override, message",
    [
        ("trainer.batch_size=four", r"trainer.batch_size: expected int, got 'four' \(str\)"),
        ("data={size: {h: 64}}", r"data.size: expected list, got a mapping"),
        ("data={size: 64}", r"data.size: expected list, got 64"),
        ("loss=cycle", r"config loss: expected mapping, got 'cycle'"),
        ("loss.quantile=abc", r"loss.quantile: expected float, got 'abc'"),
        ("loss.quantile.x=1", r"loss.quantile: .*not a section with sub-keys"),
        ("data.size=[64, x]", r"data.size: expected a list of int"),
        ("loss.quantile=0", r"loss.quantile: 0.0 is out of range; must be in \(0, 1\]"),
        ("loss.quantile=1.5", r"loss.quantile: 1.5 is out of range"),
        ("optim.lr=-1e-3", r"optim.lr: -0.001 is out of range; must be > 0"),
        ("trainer.max_steps=-2", r"trainer.max_steps: -2 is out of range"),
        ("loss.name=cycl", r"loss.name: 'cycl' is not allowed; loss.name must be cycle, cycle\+identical, distributional or identical"),
        ("data.kind=folder", r"data.kind: 'folder' is not allowed; data.kind must be collage, correspondences, rgbd or unordered"),
        ("data.size=[0, 64]", r"data.size: .*two positive integers"),
    ],
)
def test_bad_values_name_key_value_and_type(override, message):
    with pytest.raises(ConfigValueError, match=message):
        build_config("cpu", [parse_override(override)])


def test_multi_type_keys_are_declared_and_accepted():
    for override in ("trainer.devices=2", "trainer.devices=auto", "trainer.precision=16",
                     "trainer.precision=32-true", "data.pairs=pairs.txt", "init=a.ckpt", "init=null",
                     "data.collage.conf={scenes: 3}", "trainer.max_steps=-1"):
        build_config("cpu", [parse_override(override)])
    with pytest.raises(ConfigValueError, match="init: expected null or string, got 3"):
        build_config(None, [parse_override("init=3")])
    assert all(k.count(".") <= 2 for k in CONF_TYPES)


def test_none_defaults_take_anything_in_plain_merge():
    assert merge_conf({"a": None}, {"a": [1]}, check_types=True) == {"a": [1]}
    # without check_types (other modules' option dicts) nothing changes
    assert merge_conf({"a": 1}, {"a": "x"}) == {"a": "x"}


def test_unknown_keys_list_close_matches():
    with pytest.raises(KeyError, match=r"unknown configuration key 'loss.quantil' \(did you mean 'loss.quantile'"):
        build_config(None, [parse_override("loss.quantil=0.3")])


def test_malformed_yaml_names_file_and_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("optim:\n  lr: [1e-3,\nloss: {name: cycle}\n")
    with pytest.raises(ValueError, match=r"bad.yaml, line \d+, column \d+: malformed YAML"):
        load_preset(str(path))
    with pytest.raises(ValueError, match=r"--set loss.quantile=\[1, line 1, column \d+: malformed YAML"):
        parse_override("loss.quantile=[1")
    bad_type = tmp_path / "type.yaml"
    bad_type.write_text("trainer: {batch_size: four}\n")
    with pytest.raises(ValueError, match=r"type.yaml: config trainer.batch_size"):
        build_config(str(bad_type))


def test_data_pattern_is_a_config_key():
    assert DEFAULT_CONF["data"]["pattern"] is None


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--batch-size", "0"], "--batch-size: config trainer.batch_size: 0 is out of range; must be >= 1"),
        (["--set", "optim.lr=abc"], "optim.lr: expected float, got 'abc'"),
        (["--set", "loss.quantile.x=1"], "not a section"),
        (["--set", "loss.quantile=[1"], "malformed YAML"),
        (["--lr", "-1"], "--lr: config optim.lr"),
    ],
)
def test_cli_print_config_runs_the_same_checks(argv, message, capsys):
    assert main(["train", "--config", "cpu", *argv, "--print-config"]) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1


def test_cli_print_config_prints_exponent_floats_as_floats(capsys):
    assert main(["train", "--config", "cpu", "--set", "optim.lr=3e-4", "--pattern", "*.color.jpg", "--print-config"]) == 0
    out = capsys.readouterr().out
    assert "lr: 0.0003" in out and "pattern: '*.color.jpg'" in out


def test_model_defaults_come_from_the_network_class():
    from cyclecorr.models import DescriptorNet

    net = DescriptorNet.default_conf
    assert DEFAULT_CONF["model"]["dim"] == net["dim"] and DEFAULT_CONF["model"]["head"] == net["head"]
    # the training default is the paper's backbone; the cpu preset takes the library default
    assert DEFAULT_CONF["model"]["backbone"] == "resnet50"
    assert build_config("cpu")["model"]["backbone"] == net["backbone"]


def test_head_hidden_dim_is_a_training_key_and_builds_that_head():
    import torch

    from cyclecorr.train.module import DescriptorTrainer

    conf = build_config("cpu", [parse_override("model.head.hidden_dim=128"), parse_override("model.pretrained=false"),
                                parse_override("model.dim=16")])
    assert conf["model"]["head"] == {"hidden_dim": 128}
    model = DescriptorTrainer(conf).model
    assert model.config["head"]["hidden_dim"] == 128
    convs = [m for m in model.head.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels) for c in convs] == [(model.backbone.out_channels, 128), (128, 16)]
    with pytest.raises(ValueError, match="model.head.hidden_dim: -1 is out of range"):
        build_config("cpu", [parse_override("model.head.hidden_dim=-1")])
    with pytest.raises(ValueError, match="model.head_init: pca sets a single 1x1 convolution head"):
        build_config("cpu", [parse_override("model.head.hidden_dim=8"), parse_override("model.head_init=pca")])


def test_the_options_beyond_the_paper_are_off_by_default_and_set_from_the_command_line(capsys):
    assert DEFAULT_CONF["anchor"] == {"weight": 0.0}
    assert DEFAULT_CONF["pairing"] == {"mode": "random", "k": 10}
    assert DEFAULT_CONF["teacher"] == {"ema": 0.0}
    argv = ["train", "--config", "cpu", "--set", "anchor.weight=0.5", "--set", "teacher.ema=0.999",
            "--set", "pairing.mode=retrieval", "--set", "pairing.k=5", "--print-config"]
    assert main(argv) == 0
    conf = load_yaml(capsys.readouterr().out, "printed")
    assert conf["anchor"] == {"weight": 0.5} and conf["teacher"] == {"ema": 0.999}
    assert conf["pairing"] == {"mode": "retrieval", "k": 5}


@pytest.mark.parametrize(
    "sets, message",
    [
        (["anchor.weight=-0.1"], "anchor.weight: -0.1 is out of range; must be >= 0"),
        (["teacher.ema=1.5"], "teacher.ema: 1.5 is out of range; must be in [0, 1]"),
        (["pairing.mode=knn"], "pairing.mode must be random or retrieval"),
        (["pairing.k=0"], "pairing.k: 0 is out of range"),
        (["teacher.ema=0.99", "loss.name=identical"], "teacher.ema: 0.99 needs a loss that matches through B"),
        (["pairing.mode=retrieval", "data.kind=rgbd", "loss.name=distributional"], "data.kind 'rgbd' brings its own pairs"),
        (["pairing.mode=retrieval", "data.pairs=pairs.txt"], "exclude each other"),
    ],
)
def test_bad_option_values_and_combinations_are_refused(sets, message):
    with pytest.raises(ConfigValueError) as err:
        build_config("cpu", [parse_override(s) for s in sets])
    assert message in str(err.value)


# -- one check per option: the configuration's, which the code reading the value calls too ------
def _choices(key):
    from cyclecorr.foreground.randomize import BACKGROUND_REPLACEMENTS
    from cyclecorr.losses.combined import REDUCTIONS
    from cyclecorr.models.head_init import HEAD_INITS
    from cyclecorr.ops.correspondence import VARIANCE_UNITS
    from cyclecorr.train.selection import SCORE_CHOICES

    return {"background.replacement": BACKGROUND_REPLACEMENTS, "model.head_init": HEAD_INITS,
            "loss.variance_unit": VARIANCE_UNITS, "loss.reduction": REDUCTIONS,
            "validation.score": SCORE_CHOICES}[key]


BAD_CHOICES = [("background.replacement", "noise"), ("model.head_init", "svd"), ("loss.variance_unit", "metres"),
               ("loss.reduction", "avg"), ("validation.score", "best")]


@pytest.mark.parametrize("key, bad", BAD_CHOICES)
def test_a_bad_choice_is_refused_when_the_config_is_built_naming_the_key_and_every_choice(key, bad):
    choices = _choices(key)
    with pytest.raises(ConfigValueError) as err:
        build_config("cpu", [parse_override(f"{key}={bad}")])
    assert err.value.key == key
    allowed = ", ".join(choices[:-1]) + " or " + choices[-1]
    assert str(err.value) == f"config {key}: {bad!r} is not allowed; {key} must be {allowed}"
    for good in choices:  # every listed choice is accepted
        build_config("cpu", [parse_override(f"{key}={good}")])


def _bypassing_the_check(key, value, **sets):
    """A built configuration whose ``key`` is then set to ``value`` (as a dict made by hand)."""
    conf = build_config("cpu", [parse_override("model.pretrained=false"), parse_override("data.size=[64, 64]"),
                                *(parse_override(f"{k}={v}") for k, v in sets.items())])
    section, name = key.split(".")
    conf[section][name] = value
    return conf


def _message_of(key, bad, **sets):
    with pytest.raises(ConfigValueError) as err:
        build_config("cpu", [parse_override(f"{k}={v}") for k, v in {**sets, key: bad}.items()])
    return str(err.value)


def test_the_code_reading_an_option_refuses_a_bad_value_with_the_configs_own_message():
    import torch

    from cyclecorr.losses import CycleLoss
    from cyclecorr.train.module import DescriptorTrainer
    from cyclecorr.train.run import init_head
    from cyclecorr.train.validation import choose_score

    # background.replacement: the step that replaces backgrounds
    module = DescriptorTrainer(_bypassing_the_check("background.replacement", "textures"))
    module.conf["background"]["replacement"] = "noise"
    with pytest.raises(ConfigValueError) as err:
        module.new_background(torch.rand(2, 3, 64, 64), torch.ones(2, 1, 64, 64), 1.0)
    assert str(err.value) == _message_of("background.replacement", "noise")
    # model.head_init: the head's initialisation (before it reads a batch)
    with pytest.raises(ConfigValueError) as err:
        init_head(None, [], _bypassing_the_check("model.head_init", "svd"))
    assert str(err.value) == _message_of("model.head_init", "svd")
    # validation.score: the choice of the score
    with pytest.raises(ConfigValueError) as err:
        choose_score(_bypassing_the_check("validation.score", "best"), has_masks=True, labelled=True)
    assert str(err.value) == _message_of("validation.score", "best")
    # teacher.ema with a loss that never matches through B: the trainer
    with pytest.raises(ConfigValueError) as err:
        DescriptorTrainer(_bypassing_the_check("loss.name", "identical", **{"teacher.ema": 0.9}))
    assert str(err.value) == _message_of("loss.name", "identical", **{"teacher.ema": 0.9})
    assert "(cycle or cycle+identical)" in str(err.value)
    # loss.variance_unit: the loss itself, built without a configuration, names the unit and the choices
    with pytest.raises(ValueError, match="unknown variance unit 'metres'; choose one of cells, pixels, normalized"):
        CycleLoss({"variance_unit": "metres"})


@pytest.mark.parametrize("old, new, value", [("data.rgbd.gaps", "data.rgbd.gap_range", "[1, 5]"),
                                             ("data.rgbd.points", "data.rgbd.num_points", "200"),
                                             ("data.collage.points", "data.collage.num_points", "200")])
def test_renamed_keys_are_read_under_the_new_name_with_a_warning(tmp_path, caplog, old, new, value):
    """An earlier run's config.yaml (or --set) with a renamed key still works: read as the new key,
    a warning naming both; the old and the new key set to different values is an error."""
    section, _, last = old.rpartition(".")
    new_last = new.rpartition(".")[2]
    with caplog.at_level("WARNING", logger="cyclecorr.train.config"):
        conf = build_config(None, [parse_override(f"{old}={value}")])
    assert conf["data"][section.split(".")[1]][new_last] == load_yaml(value, "t")
    assert last not in conf["data"][section.split(".")[1]]
    assert f"config key {old} is now {new}" in caplog.text
    path = tmp_path / "old.yaml"  # a preset file with the old key
    path.write_text(f"{section.split('.')[0]}: {{{section.split('.')[1]}: {{{last}: {value}}}}}\n")
    assert build_config(str(path))["data"][section.split(".")[1]][new_last] == load_yaml(value, "t")
    both = f"{section.split('.')[0]}: {{{section.split('.')[1]}: {{{last}: {value}, {new_last}: [7, 8]}}}}\n"
    path.write_text(both)
    with pytest.raises(KeyError, match=f"old.yaml: config key '{old}' was renamed to '{new}'.*keep only {new}"):
        build_config(str(path))
    value_back = build_config(None, [parse_override(f"{new}={value}")])
    section_conf = value_back["data"][section.split(".")[1]]
    assert section_conf[new.rpartition(".")[2]] == load_yaml(value, "t") and last not in section_conf


def test_rgbd_gap_range_is_a_min_max_pair():
    assert build_config(None, [parse_override("data.rgbd.gap_range=[2, 2]")])["data"]["rgbd"]["gap_range"] == [2, 2]
    for bad in ("[5, 1]", "[0, 3]", "[1, 2, 3]"):
        with pytest.raises(ValueError, match=r"data.rgbd.gap_range: .* must be two frame gaps \[min, max\]"):
            build_config(None, [parse_override(f"data.rgbd.gap_range={bad}")])
