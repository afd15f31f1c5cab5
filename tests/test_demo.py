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


def _console() -> tuple[Console, io.StringIO]:
    buffer = io.StringIO()
    return Console(file=buffer, width=160), buffer


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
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
                 "models/ccl/model.safetensors"):
        assert (out / name).is_file(), name
    heatmaps = sorted(out.glob("heatmap-*.png"))
    assert len(heatmaps) == 2 * conf["heatmaps"]["queries"]  # identical-view and CCL
    text = report.read_text()
    for heat in heatmaps:
        assert f"]({heat.name})" in text  # linked from the report
    assert "What the numbers show" in text and "short CPU runs" in text
    # the table and the path are printed at the end
    assert "PCK@10" in printed and str(report) in printed


def test_tiny_demo_reports_validation_beside_the_true_numbers(tiny_run):
    conf, report, _ = tiny_run
    text = report.read_text()
    assert "## Validation: what each run kept" in text
    demo = json.loads((report.parent / "demo.json").read_text())
    for name in ("identical view", "CCL"):
        summary = demo["validation"][name]
        # no masks, no labels: no label-free score is trusted, the start is kept (docs/validation.md)
        assert summary["score"] == "start" and summary["written"] == "start"
        assert all("cycle" in h for h in summary["history"])
        assert [h["step"] for h in summary["history"]][0] == 0
        assert summary["sentence"] in text
    # the start and both last models were evaluated too: true numbers next to the label-free ones
    for label in ("start (untrained, PCA head)", "identical-view, last step", "CCL, last step"):
        assert label in demo["metrics"]
    rows = [line for line in text.splitlines() if line.startswith("| identical view |") or line.startswith("| CCL |")]
    assert len(rows) == 2 and all(line.count("|") == 10 for line in rows)


def test_tiny_demo_table_has_a_finite_row_per_method(tiny_run):
    conf, report, _ = tiny_run
    rows = _table_rows(report.read_text())
    assert [r[0] for r in rows] == [
        conf["eval"]["baseline"],
        f"identical-view (kept of {conf['train']['steps_identical']} steps)",
        f"CCL (kept of +{conf['train']['steps_cycle']} steps)",
    ]
    for row in rows:
        assert len(row) == 8  # method + the paper's seven columns
        for cell in row[1:]:
            match = CELL.match(cell)
            assert match, cell
            assert all(math.isfinite(float(v)) for v in match.groups())
    summary = json.loads((report.parent / "demo.json").read_text())
    for metrics in summary["metrics"].values():
        assert 0.0 <= metrics["pck@3"]["mean"] <= metrics["pck@50"]["mean"] <= 1.0  # PCK rises with k
    assert set(summary["timings"]) >= {"identical-view training", "CCL training", "evaluation"}
    assert all(s["wall_s"] > 0 and s["cpu_s"] >= 0 for s in summary["timings"].values())


def test_tiny_demo_ccl_keeps_the_paper_settings_and_starts_from_identical_view(tiny_run):
    _, report, _ = tiny_run
    ccl = yaml.safe_load((report.parent / "configs" / "ccl.yaml").read_text())
    iv = yaml.safe_load((report.parent / "configs" / "identical.yaml").read_text())
    assert ccl["loss"]["name"] == "cycle" and iv["loss"]["name"] == "identical"
    assert ccl["loss"]["quantile"] == 0.35 and ccl["loss"]["quantile_drop"] is True
    assert ccl["loss"]["variance_scaling"] is True and ccl["loss"]["temperature"] == 0.03
    assert ccl["init"] == str(report.parent / "models" / "identical" / "model.safetensors")
    assert ccl["model"]["backbone"] == "efficientnet_lite0"  # the cpu preset


def test_second_run_reuses_the_cached_data(tiny_run):
    conf, _, printed = tiny_run
    assert "reusing" not in printed  # the first run rendered
    marker_times = {p: p.stat().st_mtime_ns for p in Path(conf["cache"]).glob("*/" + MARKER)}
    assert len(marker_times) == 2  # training frames and benchmark
    console, buffer = _console()
    data = simulate(conf, console)
    assert data["train_reused"] and data["bench_reused"]
    assert buffer.getvalue().count("reusing cached") == 2
    assert {p: p.stat().st_mtime_ns for p in marker_times} == marker_times  # nothing rewritten


def test_changed_setting_gets_its_own_cache_folder():
    base = {"frames": 6, "size": [96, 128], "jitter": 0.02, "seed": 0, "objects": ["a", "b"]}
    assert cache_key("train", base) == cache_key("train", dict(base))
    for change in ({"frames": 7}, {"size": [96, 96]}, {"jitter": 0.0}, {"seed": 1}, {"objects": ["a"]}):
        assert cache_key("train", {**base, **change}) != cache_key("train", base)


def test_half_written_cache_folder_is_rendered_again(tmp_path):
    conf = tiny_conf({"cache": str(tmp_path / "cache"), "progress": False,
                      "sim": {"train_frames": 3, "bench_scenes": 2}})
    first = simulate(conf, _console()[0])
    train_dir = first["train"].parent
    # an interrupted run: marker gone, a frame missing; and a stale .partial folder beside it
    (train_dir / MARKER).unlink()
    sorted(first["train"].glob("*.png"))[0].unlink()
    (train_dir.with_name(train_dir.name + ".partial")).mkdir()
    console, buffer = _console()
    again = simulate(conf, console)
    assert not again["train_reused"] and again["bench_reused"]
    assert "incomplete" in buffer.getvalue() and MARKER in buffer.getvalue()
    assert (train_dir / MARKER).is_file() and len(list(again["train"].glob("*.png"))) == 3
    assert not train_dir.with_name(train_dir.name + ".partial").exists()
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
