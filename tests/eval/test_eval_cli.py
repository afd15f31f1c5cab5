"""``cyclecorr evaluate`` end to end on a tiny fixture, and the report formats."""

from __future__ import annotations

import csv
import json

import pytest

from cyclecorr.cli import main
from cyclecorr.eval.report import format_cell, format_number

from eval_helpers import write_shift_sequence


def test_format_numbers():
    assert format_number(0.1) == ".100"
    assert format_number(1.0) == "1.000"
    assert format_number(float("nan")) == "n/a"
    assert format_cell({"mean": 0.0191, "std": 0.135}) == ".019±.135"


def test_evaluate_command_writes_all_outputs(tmp_path, capsys):
    data = tmp_path / "seqs"
    write_shift_sequence(data / "v_a", shift=(4, 2), size=(48, 64), blur=2.0)
    write_shift_sequence(data / "v_b", shift=(1, 5), size=(48, 64), blur=2.0)
    (data / "v_b" / "H_1_3").write_text("garbage")
    out = tmp_path / "out"
    rc = main([
        "evaluate", "--data", str(data), "--format", "hpatches", "--method", "sift", "--method", "no-such-method",
        "--out", str(out), "--data-opt", "grid_step=9", "--method-opt", "sift.grid_step=2", "--method-opt", "no-such-method.x=1", "--no-progress", "--quiet",
    ])
    assert rc == 3  # one method could not be built: reported, the others evaluated
    printed = capsys.readouterr().out
    assert "no-such-method" in printed and "PCK@3" in printed and "sift" in printed
    for name in ("results.json", "results.csv", "results.md", "pck.png"):
        assert (out / name).stat().st_size > 0
    assert (out / "pck.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads((out / "results.json").read_text())
    assert list(report["failed_methods"]) == ["no-such-method"]
    (sift,) = report["methods"]
    assert sift["method"] == "sift"
    assert sift["metrics"]["num_pairs"] == 3  # v_a 1->2, 1->3, v_b 1->2
    assert sift["skipped"]["counts"] == {"malformed homography": 1}
    assert sift["dataset"]["points"] == sift["metrics"]["num_keypoints"]
    assert 0 <= sift["timing"]["fraction_outside_describe"] <= 1
    assert len(sift["metrics"]["pck_curve"]) == 50
    assert sift["config"]["dataset"]["grid_step"] == 9
    # smooth noise under a pure shift: SIFT on a 2 px grid finds most points within 3 px
    assert sift["metrics"]["keypoints"]["pck@3"]["mean"] > 0.5
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [r["level"] for r in rows] == ["keypoints", "per_pair"]
    assert float(rows[0]["pck@3_mean"]) == pytest.approx(sift["metrics"]["keypoints"]["pck@3"]["mean"], abs=1e-5)
    md = (out / "results.md").read_text()
    assert "| PCK@3 | PCK@5 | PCK@10 | PCK@25 | PCK@50 | AUC@[1..50] | Norm. mean pixel error |" in md
    assert "| sift | " in md
    assert "Not evaluated: `no-such-method`" in md


def test_evaluate_command_user_errors(tmp_path, capsys):
    rc = main(["evaluate", "--data", str(tmp_path / "none"), "--format", "hpatches", "--method", "sift",
               "--out", str(tmp_path / "o"), "--no-progress"])
    assert rc == 1
    assert "not found" in capsys.readouterr().err


def test_evaluate_command_search_option(tmp_path):
    data = tmp_path / "seqs"
    write_shift_sequence(data / "v_a", shift=(4, 2), size=(48, 64), blur=2.0)
    timings = {}
    for search in ("coarse_to_fine", "implicit"):
        out = tmp_path / search
        rc = main(["evaluate", "--data", str(data), "--format", "hpatches", "--method", "imagenet-efficientnet_lite0",
                   "--out", str(out), "--data-opt", "grid_step=9", "--search", search, "--no-progress", "--quiet"])
        assert rc == 0
        (result,) = json.loads((out / "results.json").read_text())["methods"]
        timings[search] = result["timing"]
        assert result["config"]["search"] == search
    assert timings["coarse_to_fine"]["search_queries"] > 0
    assert "search_queries" not in timings["implicit"]


def test_model_rows_are_named_by_run_folder_and_unique(tmp_path, capsys):
    import torch

    from cyclecorr.models import create_model, save_model

    data = tmp_path / "seqs"
    write_shift_sequence(data / "v_a", shift=(4, 2), size=(48, 64), blur=2.0)
    torch.manual_seed(0)
    net = create_model("timm:mobilenetv3_small_050", dim=8, pretrained=False)
    paths = [save_model(net, tmp_path / folder) for folder in ("runs/a", "runs/b", "old/a")]

    def rows(*extra):
        out = tmp_path / f"out{len(extra)}"
        args = ["evaluate", "--data", str(data), "--format", "hpatches", "--out", str(out),
                "--data-opt", "grid_step=16", "--no-progress", "--quiet"]
        for p in paths:
            args += ["--method", str(p)]
        assert main(args + ["--method", "sift", *extra]) == 0
        names = [m["method"] for m in json.loads((out / "results.json").read_text())["methods"]]
        md = (out / "results.md").read_text()
        assert all(f"| {n} | " in md for n in names)
        return names

    assert rows() == ["a", "b", "a-2", "sift"]
    # explicit labels, by position; duplicates among them are made unique too
    assert rows("--name", "ccl", "--name", "iv", "--name", "ccl") == ["ccl", "iv", "ccl-2", "sift"]
    assert main(["evaluate", "--data", str(data), "--format", "hpatches", "--out", str(tmp_path / "o"),
                 "--method", "sift", "--name", "x", "--name", "y"]) == 1
    assert "2 --name for 1 --method" in capsys.readouterr().err


def test_report_names_are_made_unique():
    from cyclecorr.eval.report import unique_names

    assert unique_names(["model", "model", "model"]) == ["model", "model-2", "model-3"]
    assert unique_names(["a", "a", "a-2"]) == ["a", "a-3", "a-2"]
    assert unique_names(["x", "y"]) == ["x", "y"]


def test_evaluate_set_takes_dataset_and_method_options(tmp_path, capsys, monkeypatch):
    import cyclecorr.eval.methods as methods

    seen = {}
    create = methods.create_method

    def spy(name, device, **options):
        seen[name] = options
        return create(name, device, **options)

    monkeypatch.setattr(methods, "create_method", spy)
    data = tmp_path / "seqs"
    write_shift_sequence(data / "v_a", shift=(4, 2), size=(48, 64), blur=2.0)
    out = tmp_path / "out"
    rc = main(["evaluate", "--data", str(data), "--format", "hpatches", "--method", "sift", "--out", str(out),
               "--set", "data.grid_step=9", "--set", "method.sift.grid_step=2", "--set", "method.other.x=1",
               "--no-progress", "--quiet"])
    assert rc == 0
    (sift,) = json.loads((out / "results.json").read_text())["methods"]
    assert sift["config"]["dataset"]["grid_step"] == 9
    assert seen == {"sift": {"grid_step": 2}}
    capsys.readouterr()


@pytest.mark.parametrize(
    "item, message",
    [("grid_step=9", "the key must be data.KEY, method.KEY or method.METHOD.KEY"),
     ("data.grid_step=[1", "malformed YAML"),
     ("data", "must look like key.sub=value"),
     ("data.no_such_option=1", "no_such_option")],
)
def test_evaluate_bad_set_is_one_error_line(tmp_path, capsys, item, message):
    data = tmp_path / "seqs"
    write_shift_sequence(data / "v_a", shift=(4, 2), size=(48, 64), blur=2.0)
    rc = main(["evaluate", "--data", str(data), "--format", "hpatches", "--method", "sift", "--out", str(tmp_path / "o"),
               "--set", item, "--no-progress", "--quiet"])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and "Traceback" not in "\n".join(err)


def test_a_registered_format_is_accepted_by_format(tmp_path, capsys, monkeypatch):
    """``--format`` takes its names from the format registry when it parses: a format registered
    after the command was written evaluates like a built-in one and is listed by ``--list``."""
    from cyclecorr.eval import datasets as ds

    data = tmp_path / "seqs"
    write_shift_sequence(data / "v_a", shift=(4, 2), size=(48, 64), blur=2.0)
    args = ["evaluate", "--data", str(data), "--format", "my-sequences", "--method", "sift", "--out",
            str(tmp_path / "o"), "--data-opt", "grid_step=9", "--no-progress", "--quiet"]
    with pytest.raises(SystemExit):  # argparse: not registered (yet)
        main(args)
    assert "unknown dataset format 'my-sequences'; registered: coco, hpatches" in capsys.readouterr().err
    monkeypatch.setattr(ds, "FORMATS", ds.FORMATS.copy())
    ds.register_format("my-sequences", "cyclecorr.eval.datasets.homography", "HomographySequences", {"layout": "hpatches"})
    assert main(args) == 0
    report = json.loads((tmp_path / "o" / "results.json").read_text())
    (sift,) = report["methods"]
    assert sift["metrics"]["num_pairs"] == 2 and "my-sequences" in capsys.readouterr().out  # the table's title
    assert main(["evaluate", "--list"]) == 0
    assert "my-sequences" in capsys.readouterr().out
