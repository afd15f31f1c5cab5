"""``cyclecorr demo``: the tiny configuration end to end, the data cache, bad output folders."""

from __future__ import annotations

import io
import json
import math
import re
from pathlib import Path

import pytest
import yaml

pytest.importorskip("pybullet")

from rich.console import Console  # noqa: E402

from cyclecorr.cli import main  # noqa: E402
from cyclecorr.demo import MARKER, DemoError, cache_key, prepare_out, run_demo, simulate, tiny_conf  # noqa: E402

CELL = re.compile(r"^(-?\d*\.\d{3})±(\d*\.\d{3})$")


def _need_paper_objects() -> None:
    """The demo renders the simulator's paper mode: its 12 objects need robosuite's meshes."""
    from cyclecorr.sim import builtin_assets

    if len([a for a in builtin_assets() if a.name != "tray"]) < 12:
        pytest.skip("the paper mode's 12 objects need robosuite's meshes (pip install --no-deps robosuite==1.5.2)")


def _console() -> tuple[Console, io.StringIO]:
    buffer = io.StringIO()
    return Console(file=buffer, width=160), buffer


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    _need_paper_objects()
    root = tmp_path_factory.mktemp("demo")
    conf = tiny_conf({"out": str(root / "report"), "cache": str(root / "cache"), "progress": False})
    console, buffer = _console()
    report = run_demo(conf, console=console)
    return conf, report, buffer.getvalue()


def _table_rows(text: str) -> list[list[str]]:
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| Method | PCK@3"))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_tiny_demo_writes_every_report_file(tiny_run):
    conf, report, printed = tiny_run
    out = report.parent
    assert report.name == "report.md" and report.is_file()
    for name in ("pck.png", "demo.json", "configs/demo.yaml", "configs/identical.yaml", "configs/ccl.yaml",
                 "eval/results.json", "eval/results.csv", "eval/results.md", "models/identical/model.safetensors",
                 "models/identical/last.safetensors", "models/identical/validation/step=0.safetensors",
                 "models/ccl/model.safetensors", "models/ccl/last.safetensors", "configs/collage.yaml",
                 "models/collage/model.safetensors", "models/collage/last.safetensors"):
        assert (out / name).is_file(), name
    heatmaps = sorted(out.glob("heatmap-*.png"))
    assert len(heatmaps) == 3 * conf["heatmaps"]["queries"]  # the three written models
    text = report.read_text()
    for heat in heatmaps:
        assert f"]({heat.name})" in text  # linked from the report
    assert "What the numbers show" in text and "short CPU runs" in text
    # the table and the path are printed at the end
    assert "PCK@10" in printed and str(report) in printed


def test_tiny_demo_applies_the_recipe_of_cyclecorr_train(tiny_run):
    """The paper-mode frames come from a fixed camera: the recipe computes masks and adds fixed-camera."""
    conf, report, printed = tiny_run
    demo = json.loads((report.parent / "demo.json").read_text())
    recipe = demo["recipe"]
    assert recipe["presets"] == ["cpu", "fixed-camera"] and recipe["masks_computed"]
    masks = Path(recipe["masks"])
    assert (masks / "masks.json").is_file() and masks.parent == Path(demo["data"]["root"])  # cached with the data
    assert len(list(masks.glob("frame-*.png"))) == conf["sim"]["train_frames"]  # one per frame (and background.png)
    assert "fixed camera" in recipe["message"] and recipe["message"] in printed.replace("\n", "")
    for name in ("identical", "ccl"):
        run = yaml.safe_load((report.parent / "configs" / f"{name}.yaml").read_text())
        assert run["data"]["masks"] == recipe["masks"] and run["data"]["root"] == demo["data"]["train"]
        # the fixed-camera preset, under the demo's own settings
        assert run["background"]["randomize"] == 0.5 and run["augment"]["affine"]["degrees"] == 180
        assert run["sampling"]["num_points"] == conf["train"]["num_points"]
        assert run["validation"]["save_models"] is True and run["validation"]["confidence"] == 0.95
        assert run["validation"]["keypoints"] == demo["data"]["val"]  # as train --val-keypoints
    # the true masks are there for tests, never for training
    assert Path(demo["data"]["true_masks"]).is_dir() and "train-masks" not in recipe["masks"]
    assert "fixed camera" in report.read_text()


def test_tiny_demo_reports_start_written_and_last_with_the_selection(tiny_run):
    conf, report, _ = tiny_run
    text = report.read_text()
    assert "## Validation: what each run kept" in text and "What each run selected and why" in text
    assert f"{conf['sim']['val_scenes']} labelled validation scenes" in text
    demo = json.loads((report.parent / "demo.json").read_text())
    roles = demo["roles"]
    assert set(roles) == {"baseline", "start", "IV written", "IV last", "CCL + IV written", "CCL + IV last",
                          "collage written", "collage last"}
    for role, label in roles.items():
        assert label in demo["metrics"], role
    # collage writes its last model (train.collage_validation false: no labels, as the README's step)
    assert demo["validation"]["collage"]["written"] == "last" and demo["validation"]["collage"]["score"] is None
    for name in ("IV", "CCL + IV"):
        summary = demo["validation"][name]
        # the labelled validation scenes (the stand-in for annotated frames) select by AUC
        assert summary["score"] == "auc"
        assert [h["step"] for h in summary["history"]][0] == 0
        assert all("decision" in h and "reason" in h["decision"] for h in summary["history"])
        assert summary["sentence"] in text
        assert f"**{name}** wrote {summary['written']}" in text
        assert all(h["decision"]["reason"] in text for h in summary["history"])
    # paired intervals: each written model against the start and against its last step
    compared = {(c["a"], c["b"]) for c in demo["comparisons"]}
    for name in ("IV", "CCL + IV", "collage"):
        assert (roles[f"{name} written"], roles["start"]) in compared
        assert (roles[f"{name} written"], roles[f"{name} last"]) in compared
    assert (roles["collage written"], roles["IV written"]) in compared
    for c in demo["comparisons"]:
        low, high = c["interval"]
        assert low <= c["auc_difference"] <= high
        assert f"{c['a']} is {c['verdict']} {c['b']}" in text
    rows = [line for line in text.splitlines() if line.split("|")[1:2] in ([" IV "], [" CCL + IV "], [" collage "])]
    assert len(rows) == 3 and all(line.count("|") == 10 for line in rows)


def test_tiny_demo_table_has_a_finite_row_per_method(tiny_run):
    conf, report, _ = tiny_run
    rows = _table_rows(report.read_text())
    steps = conf["train"]["steps_identical"], conf["train"]["steps_cycle"]
    names = [r[0] for r in rows]
    assert names[:2] == [conf["eval"]["baseline"], "start (untrained, PCA head)"]
    assert names[2].startswith("IV written (") and names[3] == f"IV last (step {steps[0]})"
    assert names[4].startswith("CCL + IV written (") and names[5] == f"CCL + IV last (step +{steps[1]})"
    assert names[6].startswith("collage written (") and names[7] == f"collage last (step +{conf['train']['steps_collage']})"
    assert len(rows) == 8
    for row in rows:
        assert len(row) == 8  # method + the paper's seven columns
        for cell in row[1:]:
            match = CELL.match(cell)
            assert match, cell
            assert all(math.isfinite(float(v)) for v in match.groups())
    summary = json.loads((report.parent / "demo.json").read_text())
    for metrics in summary["metrics"].values():
        assert 0.0 <= metrics["pck@3"]["mean"] <= metrics["pck@50"]["mean"] <= 1.0  # PCK rises with k
    assert set(summary["timings"]) >= {"recipe (camera test, masks)", "identical-view training", "CCL training",
                                       "collage training", "evaluation"}
    assert all(s["wall_s"] > 0 and s["cpu_s"] >= 0 for s in summary["timings"].values())


def test_tiny_demo_ccl_keeps_the_paper_settings_and_starts_from_identical_view(tiny_run):
    _, report, _ = tiny_run
    ccl = yaml.safe_load((report.parent / "configs" / "ccl.yaml").read_text())
    iv = yaml.safe_load((report.parent / "configs" / "identical.yaml").read_text())
    assert ccl["loss"]["name"] == "cycle+identical" and iv["loss"]["name"] == "identical"
    assert ccl["loss"]["quantile"] == 0.35 and ccl["loss"]["quantile_drop"] is True
    assert ccl["loss"]["variance_scaling"] is True and ccl["loss"]["temperature"] == 0.03
    assert ccl["init"] == str(report.parent / "models" / "identical" / "model.safetensors")
    assert ccl["model"]["backbone"] == "efficientnet_lite0"  # the cpu preset
    collage = yaml.safe_load((report.parent / "configs" / "collage.yaml").read_text())
    assert collage["data"]["kind"] == "collage" and collage["loss"]["name"] == "distributional"
    assert collage["init"] == ccl["init"]  # from IV's written model too
    demo = json.loads((report.parent / "demo.json").read_text())
    assert collage["data"]["collage"]["conf"]["mask_dir"] == demo["recipe"]["masks"]  # the recipe's masks
    assert collage["data"]["root"] == demo["data"]["train"]


def test_second_run_reuses_the_cached_data(tiny_run):
    conf, _, printed = tiny_run
    assert "reusing" not in printed  # the first run rendered
    marker_times = {p: p.stat().st_mtime_ns for p in Path(conf["cache"]).glob("*/" + MARKER)}
    assert len(marker_times) == 1  # the paper-mode folder: training frames and test set
    (folder,) = (p.parent for p in marker_times)
    assert folder.name.startswith("paper-") and {"train", "train-masks", "test", "val"} <= {p.name for p in folder.iterdir()}
    console, buffer = _console()
    data = simulate(conf, console)
    assert data["reused"] and data["bench"] == folder / "test"
    assert buffer.getvalue().count("reusing cached") == 1
    assert {p: p.stat().st_mtime_ns for p in marker_times} == marker_times  # nothing rewritten


def test_labelled_validation_scenes_are_never_test_scenes(tiny_run):
    """The selection sees its own labelled scenes; the test set stays unseen."""
    import numpy as np

    from cyclecorr.data.images import load_image

    conf, report, _ = tiny_run
    demo = json.loads((report.parent / "demo.json").read_text())
    val = Path(demo["data"]["val"])
    coco = json.loads(val.read_text())
    assert len(coco["images"]) == conf["sim"]["val_scenes"] and coco["annotations"]
    test = Path(demo["data"]["bench"])

    def pixels(folder: Path) -> set[bytes]:
        return {np.ascontiguousarray(load_image(p)).tobytes() for p in sorted((folder / "images").glob("*.png"))}

    assert not pixels(val.parent) & pixels(test)
    with pytest.raises(DemoError, match="sim.val_scenes must be 0"):
        simulate({**conf, "sim": {**conf["sim"], "val_scenes": 1}}, _console()[0])


def test_changed_setting_gets_its_own_cache_folder():
    base = {"frames": 6, "test": 4, "size": [96, 128], "keypoints": 10, "seed": 0, "objects": ["a", "b"], "val": 3}
    assert cache_key("paper", base) == cache_key("paper", dict(base))
    for change in ({"frames": 7}, {"test": 5}, {"size": [96, 96]}, {"keypoints": 5}, {"seed": 1}, {"objects": ["a"]}, {"val": 0}):
        assert cache_key("paper", {**base, **change}) != cache_key("paper", base)


def test_half_written_cache_folder_is_rendered_again(tmp_path):
    _need_paper_objects()
    conf = tiny_conf({"cache": str(tmp_path / "cache"), "progress": False,
                      "sim": {"train_frames": 3, "bench_scenes": 2}})
    first = simulate(conf, _console()[0])
    root = first["root"]
    # an interrupted run: marker gone, a frame missing; and a stale .partial folder beside it
    (root / MARKER).unlink()
    sorted(first["train"].glob("*.png"))[0].unlink()
    (root.with_name(root.name + ".partial")).mkdir()
    console, buffer = _console()
    again = simulate(conf, console)
    assert not again["reused"]
    assert "incomplete" in buffer.getvalue() and MARKER in buffer.getvalue()
    assert (root / MARKER).is_file() and len(list(again["train"].glob("*.png"))) == 3
    assert not root.with_name(root.name + ".partial").exists()
    # a marker whose frames are missing is not trusted either
    sorted(again["train"].glob("*.png"))[0].unlink()
    with pytest.raises(DemoError, match="2 frames but 3 expected"):
        simulate(conf, _console()[0])


def test_unwritable_or_foreign_output_folder_gives_a_clear_error(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(DemoError, match="report folder .* cannot be created: .* is a file"):
        prepare_out(blocker / "report")
    with pytest.raises(DemoError, match="is a file"):
        prepare_out(blocker)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    with pytest.raises(DemoError, match="not empty"):
        prepare_out(foreign)
    assert (foreign / "thesis.tex").read_text() == "keep me"
    # an earlier demo folder may be written again
    prepare_out(tmp_path / "demo")
    (tmp_path / "demo" / "report.md").write_text("old")
    prepare_out(tmp_path / "demo")
    # the command line: one line naming the folder, exit status 1, before any work
    assert main(["demo", "--tiny", "--out", str(blocker / "report"), "--cache", str(tmp_path / "c")]) == 1
    err = capsys.readouterr().err
    assert "report folder" in err and "is a file, not a folder" in err and str(blocker / "report") in err
    with pytest.raises(DemoError, match="cache folder .* cannot be created: .* is a file"):
        simulate(tiny_conf({"cache": str(blocker / "cache"), "progress": False}), _console()[0])
