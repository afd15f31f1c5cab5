"""The one evaluation entry point (``run_benchmark``) and the dataset's own subsetting
(``keep_pairs``, ``cross_scene``, ``one_direction``) on tiny synthetic data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cyclecorr.eval import BenchmarkResults, EvalDataset, ImageRecord, PairRecord, load_dataset, run_benchmark
from cyclecorr.eval.benchmark import check_model_files, load_benchmark_dataset

from eval_helpers import PatchDescriber, texture, write_coco, write_image


def shifted_dataset(tmp_path) -> EvalDataset:
    """Two 48x64 noise images, the second shifted by (5, 3) pixels; 30 points inside both."""
    image = texture(64, 80, 1, blur=1.0)
    first, second = image[:48, :64], image[3:51, 5:69]
    ds = EvalDataset()
    for name, im in (("a", first), ("b", second)):
        ds.images.append(ImageRecord(name, write_image(tmp_path / f"{name}.png", np.ascontiguousarray(im)), im.shape[:2]))
    rng = np.random.default_rng(0)
    points = rng.integers([10, 10], [50, 38], size=(30, 2)).astype(float)
    ds.pairs.append(PairRecord("a", "b", points, points - [5.0, 3.0]))
    return ds


class Broken(PatchDescriber):
    name = "broken"

    def describe(self, image: torch.Tensor) -> torch.Tensor:
        raise RuntimeError("out of memory (pretend)")


def test_run_benchmark_rows_names_and_failures(tmp_path):
    ds = shifted_dataset(tmp_path)
    seen, failures = [], []
    out = run_benchmark(
        ["sift", PatchDescriber(), "no-such-method", Broken(), PatchDescriber()], ds,
        conf={"resize": None, "search": "explicit", "cache_bytes": 1 << 20}, names=["SIFT", None, "bad"],
        progress=False, method_options={"grid_step": 2}, on_result=seen.append,
        on_failure=lambda name, message: failures.append((name, message)),
    )
    assert isinstance(out, BenchmarkResults)
    # results in the order given, repeated names made unique
    assert [r.method for r in out] == ["SIFT", "patch", "patch-2"]
    assert [r.method for r in seen] == ["SIFT", "patch", "patch-2"] and len(out) == 3
    assert set(out.failed) == {"bad", "broken"}
    assert "unknown method" in out.failed["bad"]
    assert out.failed["broken"].startswith("failed during the evaluation: ") and "pretend" in out.failed["broken"]
    assert [name for name, _ in failures] == ["bad", "broken"] and failures[0][1].startswith("skipped: ")
    patch = out[1]
    assert patch.metrics["num_pairs"] == 1 and patch.metrics["keypoints"]["pck@3"]["mean"] == 1.0
    assert patch.config["search"] == "explicit" and patch.config["cache_bytes"] == 1 << 20
    assert out[0].metrics["num_keypoints"] == 30


def test_run_benchmark_options_per_method_strict_and_names(tmp_path):
    ds = shifted_dataset(tmp_path)
    asked = []

    def options(name):
        asked.append(name)
        return {"grid_step": 2}

    out = run_benchmark(["sift"], ds, names=["s"], progress=False, method_options=options)
    assert asked == ["sift"] and [r.method for r in out] == ["s"] and not out.failed
    with pytest.raises(RuntimeError, match="pretend"):
        run_benchmark([Broken()], ds, progress=False, strict=True)
    with pytest.raises(ValueError, match="unknown method"):
        run_benchmark(["no-such-method"], ds, progress=False, strict=True)
    with pytest.raises(ValueError, match="2 names for 1 methods"):
        run_benchmark(["sift"], ds, names=["a", "b"])


def test_check_model_files_and_capped_dataset(tmp_path):
    bad = tmp_path / "model.safetensors"
    bad.write_bytes(b"not a model")
    failed = check_model_files(["sift", str(bad), str(tmp_path / "missing.ckpt")])
    assert set(failed) == {str(bad), str(tmp_path / "missing.ckpt")}
    path = scene_coco(tmp_path / "coco")
    full = load_dataset("coco", path)
    capped = load_benchmark_dataset("coco", path, {}, max_pairs=3, seed=1)
    assert len(full.pairs) == 12 and len(capped.pairs) == 3
    assert capped.conf["max_pairs"] == 3 and capped.conf["seed"] == 1


def scene_coco(folder, scenes=(0, 0, 1, 1)):
    """Four images of one object with the same two visible keypoints; ``scene_id`` per image."""
    images = {f"im{i}.png": texture(30, 40, i) for i in range(len(scenes))}
    anns = [{"id": 10 + i, "image_id": i + 1, "category_id": 1,
             "keypoints": [5.5 + i, 6.5, 2, 20.5, 10.5 + i, 2, 0, 0, 0, 0, 0, 0]} for i in range(len(scenes))]
    path = write_coco(folder, images, anns)
    data = json.loads(path.read_text())
    for entry, scene in zip(data["images"], scenes):
        if scene is not None:
            entry["scene_id"] = scene
    path.write_text(json.dumps(data))
    return path


def test_coco_keeps_scene_ids_and_cross_scene_pairs(tmp_path):
    ds = load_dataset("coco", scene_coco(tmp_path))
    assert [r.scene for r in ds.images] == [0, 0, 1, 1]
    assert ds.images[0].meta == {"scene_id": 0}
    assert len(ds.pairs) == 12
    assert ds.cross_scene() is ds
    pairs = sorted((p.source, p.target) for p in ds.pairs)
    assert pairs == sorted((a, b) for a in "1234" for b in "1234" if (a in "12") != (b in "12"))
    ds.one_direction()
    assert sorted((p.source, p.target) for p in ds.pairs) == [("1", "3"), ("1", "4"), ("2", "3"), ("2", "4")]
    # keep_pairs drops the images no pair uses, the others keep their order
    ds.keep_pairs(lambda p: p.source == "1")
    assert [r.id for r in ds.images] == ["1", "3", "4"]
    assert ds.summary()["pairs"] == 2


def test_cross_scene_needs_scene_ids(tmp_path):
    ds = load_dataset("coco", scene_coco(tmp_path, scenes=(0, None, 1, 1)))
    assert ds.images[1].scene is None and ds.images[1].meta == {}
    with pytest.raises(ValueError, match="1 image.* no scene id"):
        ds.cross_scene()
    plain = shifted_dataset(tmp_path)
    with pytest.raises(ValueError, match="no scene id"):
        plain.cross_scene()


def test_methods_are_created_one_at_a_time_when_their_rows_are_named(tmp_path, monkeypatch):
    import cyclecorr.eval.methods as methods

    ds = shifted_dataset(tmp_path)
    events = []
    create = methods.create_method

    def spy(name, device, **options):
        events.append(f"create {name}")
        return create(name, device, **options)

    monkeypatch.setattr(methods, "create_method", spy)
    done = lambda r: events.append(f"done {r.method}")  # noqa: E731
    run_benchmark(["sift", "sift"], ds, names=["a", "b"], progress=False, method_options={"grid_step": 4},
                  on_result=done)
    assert events == ["create sift", "done a", "create sift", "done b"]
    events.clear()
    # unnamed: a method's own name is known once it exists, so all are created first
    out = run_benchmark(["sift", "sift"], ds, progress=False, method_options={"grid_step": 4}, on_result=done)
    assert events == ["create sift", "create sift", "done sift", "done sift-2"]
    assert [r.method for r in out] == ["sift", "sift-2"]
