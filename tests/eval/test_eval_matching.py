"""Matching: exact answers on identical and integer-shifted images, descriptors once per image,
resize mapped back to original pixels, bad images during evaluation counted."""

from __future__ import annotations

import numpy as np
import pytest

from cyclecorr.eval.datasets import EvalDataset, ImageRecord, PairRecord, load_dataset
from cyclecorr.eval.datasets.coco import COCOKeypoints
from cyclecorr.eval.matching import evaluate

from eval_helpers import CountingSparse, PatchDescriber, texture, write_coco, write_image, write_shift_sequence


def two_image_dataset(tmp_path, first, second, points_source, points_target) -> EvalDataset:
    ds = EvalDataset()
    for name, image in (("a", first), ("b", second)):
        path = write_image(tmp_path / f"{name}.png", image)
        ds.images.append(ImageRecord(name, path, image.shape[:2]))
    ds.pairs.append(PairRecord("a", "b", points_source, points_target))
    return ds


def test_identical_images_are_matched_exactly(tmp_path):
    image = texture(40, 56, 3)
    rng = np.random.default_rng(0)
    points = rng.integers(0, [56, 40], size=(200, 2)).astype(float)
    ds = two_image_dataset(tmp_path, image, image, points, points)
    result = evaluate(PatchDescriber(), ds, progress=True)  # the rich bar must not disturb anything
    kp = result.metrics["keypoints"]
    assert kp["pck@3"]["mean"] == 1.0 and kp["pck@3"]["std"] == 0.0
    assert kp["norm_error"]["mean"] == 0.0
    assert result.metrics["mean_pixel_error"] == 0.0
    assert result.pairs[0]["points"] == 200


def test_integer_shift_gives_exact_matches(tmp_path):
    seq = write_shift_sequence(tmp_path / "v_shift", shift=(7, 3), size=(48, 64), steps=3)
    # odd grid step: integer query points (2, 7, ...); border 2: 3x3 patches inside both images
    ds = load_dataset("hpatches", seq, grid_step=5, border=2)
    method = PatchDescriber()
    result = evaluate(method, ds, progress=False)
    assert result.metrics["num_pairs"] == 3
    assert result.metrics["mean_pixel_error"] == 0.0
    assert result.metrics["keypoints"]["pck@3"]["mean"] == 1.0
    for row, predicted in zip(result.pairs, result.predictions):  # exact matches are the targets
        assert np.array_equal(predicted, ds.pairs[row["pair_index"]].points_target)
    # a different shift in the ground truth is measured as that error, exactly
    for p in ds.pairs:
        p.points_target = p.points_target + np.array([3.0, 4.0])
    shifted = evaluate(method, ds, progress=False)
    assert np.allclose(np.concatenate(shifted.errors), 5.0)
    assert shifted.metrics["keypoints"]["pck@5"]["mean"] == 1.0
    assert shifted.metrics["keypoints"]["pck@3"]["mean"] == 0.0


def test_resize_reports_errors_in_original_pixels(tmp_path):
    image = texture(40, 64, 5)
    # query points at original x = 2k + 0.5 sit exactly on pixel k of the half-size image
    points = np.stack(np.meshgrid(np.arange(0, 64, 6) + 0.5, np.arange(0, 40, 6) + 0.5), -1).reshape(-1, 2)
    ds = two_image_dataset(tmp_path, image, image, points, points)
    method = PatchDescriber()
    result = evaluate(method, ds, resize=32, progress=False)
    assert method.calls == [(20, 32), (20, 32)]
    assert result.metrics["mean_pixel_error"] == pytest.approx(0.0, abs=1e-9)
    # the ground truth is compared in original pixels: moving it by (2, 0) costs exactly 2 px
    ds.pairs[0].points_target = points + np.array([2.0, 0.0])
    errors = np.concatenate(evaluate(method, ds, resize=32, progress=False).errors)
    assert np.allclose(errors, 2.0)


@pytest.fixture
def all_pairs_coco(tmp_path):
    # 4 images, one object with 3 keypoints in each: 12 ordered pairs
    images = {f"{i}.png": texture(24, 32, i) for i in range(4)}
    anns = [{"image_id": i, "category_id": 1, "keypoints": [4, 4, 2, 10, 12, 2, 20, 8, 2, 1, 1, 0]} for i in range(1, 5)]
    return COCOKeypoints(write_coco(tmp_path, images, anns))


def test_descriptors_computed_once_per_image(all_pairs_coco):
    ds = all_pairs_coco
    assert len(ds.pairs) == 12
    method = PatchDescriber()
    result = evaluate(method, ds, progress=False)
    assert len(method.calls) == 4 == result.timing["describe_calls"]
    assert result.metrics["num_pairs"] == 12 and result.metrics["num_keypoints"] == 36
    assert 0.0 < result.timing["describe"] <= result.timing["total"]
    # a cache too small for any descriptor image recomputes the targets needed later ...
    tiny = PatchDescriber()
    again = evaluate(tiny, ds, cache_bytes=1, progress=False)
    assert len(tiny.calls) > 4
    # ... with the same answers
    assert all(np.array_equal(a, b) for a, b in zip(result.errors, again.errors))
    sparse = CountingSparse()
    evaluate(sparse, ds, progress=False)
    assert sparse.grid_calls == 4 and sparse.at_calls == 4


def test_sparse_method_matches_on_its_grid(tmp_path):
    image = texture(30, 40, 2)
    points = np.array([[4.0, 6.0], [10.0, 20.0], [39.0, 29.0]])
    ds = two_image_dataset(tmp_path, image, image, points, points)
    result = evaluate(CountingSparse(step=1), ds, progress=False)
    assert result.metrics["mean_pixel_error"] == 0.0


def test_unreadable_image_during_evaluation_is_skipped_and_counted(all_pairs_coco):
    ds = all_pairs_coco
    ds.image("3").path.write_bytes(b"not a png any more")
    method = PatchDescriber()
    result = evaluate(method, ds, progress=False)
    assert result.skipped.counts["unreadable image file"] == 1
    assert result.skipped.counts["pair with a bad image"] == 6  # 3 -> x and x -> 3
    assert result.metrics["num_pairs"] == 6
    assert len(method.calls) == 3
    assert any(item["item"] == "3" and ds.image("3").path.name in item["message"] for item in result.skipped.items)


def test_bad_describer_output_is_an_error(tmp_path):
    class Wrong(PatchDescriber):
        def describe(self, image):
            return super().describe(image)[..., ::2, ::2]

    image = texture(16, 16)
    ds = two_image_dataset(tmp_path, image, image, np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match=r"describe\(\) must return \(1, D, 16, 16\)"):
        evaluate(Wrong(), ds, progress=False)


@pytest.mark.parametrize("search", ["coarse_to_fine", "implicit"])
def test_searches_match_the_explicit_full_resolution_map(tmp_path, search):
    """Strided methods: matching without building the full map gives the explicit map's results."""
    import torch

    from cyclecorr.eval.methods import create_method
    from cyclecorr.models import create_model, save_model

    torch.manual_seed(0)
    save_model(create_model("efficientnet_lite0", pretrained=True), tmp_path / "m.safetensors")
    seq = write_shift_sequence(tmp_path / "v_shift", shift=(7, 3), size=(72, 100), steps=2)
    ds = load_dataset("hpatches", seq, grid_step=9, border=4)
    method = create_method(str(tmp_path / "m.safetensors"))
    fast = evaluate(method, ds, progress=False, search=search)
    slow = evaluate(method, ds, progress=False, search="explicit")
    errors_fast, errors_slow = np.concatenate(fast.errors), np.concatenate(slow.errors)
    assert np.mean(np.isclose(errors_fast, errors_slow)) > 0.97  # rare float ties aside
    for key in ("pck@3", "pck@10", "auc"):
        assert abs(fast.metrics["keypoints"][key]["mean"] - slow.metrics["keypoints"][key]["mean"]) < 0.03
    if search == "coarse_to_fine":
        assert fast.timing["search_queries"] == ds.num_points
        # 72x100 at stride 8: (9 + 1) x (13 + 1) = 140 cells; the search evaluates a few of them
        assert fast.timing["search_cells"] < ds.num_points * 140 / 4
    with pytest.raises(ValueError, match="search='nearest'"):
        evaluate(method, ds, progress=False, search="nearest")


def test_implicit_upsampling_with_cached_targets(all_pairs_coco, tmp_path):
    """COCO all-pairs: targets visited before their source come from the cache (coarse form)."""
    import torch

    from cyclecorr.eval.methods import create_method
    from cyclecorr.models import create_model, save_model

    torch.manual_seed(0)
    save_model(create_model("efficientnet_lite0", pretrained=True), tmp_path / "m.safetensors")
    method = create_method(str(tmp_path / "m.safetensors"))
    ds = all_pairs_coco
    result = evaluate(method, ds, progress=False)
    assert result.metrics["num_pairs"] == len(ds.pairs)
    assert result.timing["describe_calls"] == len(ds.images)
