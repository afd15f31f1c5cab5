"""RGB-D evaluation pairs: exact geometry on a synthetic plane, occlusion and colour tests, bad
frames counted, and (slow) sanity on the real 7-Scenes frames."""

from __future__ import annotations

import numpy as np
import pytest

from cyclecorr.data.rgbd import RGBDFolder, photometric_error, write_rgbd_frame
from cyclecorr.eval.datasets import load_dataset
from cyclecorr.eval.datasets.rgbd import RGBDPairs
from tests.conftest import shared_data

from synthetic_plane import H, K, W, camera, plane_homography, render

BOX = (slice(30, 70), slice(50, 100))  # rows, columns of the occluder in frame 8's depth
STAIN = (slice(20, 60), slice(20, 60))  # a colour-only change in frame 10 (depth unchanged)



def apply_h(Hm: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.c_[points, np.ones(len(points))] @ Hm.T
    return p[:, :2] / p[:, 2:]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Frames 0..19 of a plane; 8 has a box in front (depth only), 10 a colour stain, and five
    frames are broken: 12 has no pose, 13 a non-finite pose, 14 a depth image of the wrong size,
    17 a truncated colour image and 19 a truncated depth image (both with intact headers)."""
    root = tmp_path_factory.mktemp("rgbd")
    for i in [*range(15), 16, 17, 18, 19]:
        depth, color = render(camera(i))
        if i == 8:
            depth[BOX] = 1.2
        if i == 10:
            color[STAIN] = 0.0
        if i == 14:
            depth = depth[:-4]
        write_rgbd_frame(root, i, color, depth, camera(i), K=K)
    (root / "frame-000012.pose.txt").unlink()
    (root / "frame-000013.pose.txt").write_text("1 0 0 0\n0 1 0 inf\n0 0 1 0\n0 0 0 1\n")
    for name in ("frame-000017.color.png", "frame-000019.depth.png"):
        data = (root / name).read_bytes()
        (root / name).write_bytes(data[: len(data) // 2])
    return root


def test_pairs_match_the_plane_homography(folder):
    data = RGBDPairs(folder, gaps=(2, 4), num_points=50, frames=range(9), photometric_check=False)
    # gap 2: (0,2)..(6,8) = 7 pairs, gap 4: (0,4)..(4,8) = 5 pairs.
    assert len(data.pairs) == 12 and {p.gap for p in data.pairs} == {2, 4}
    assert len(data.skipped) == 0
    ids = {r.id for r in data.images}
    assert ids == {f"frame-{i:06d}" for i in range(9)}
    assert all(r.size == (H, W) for r in data.images)
    image = data.load_image("frame-000003")
    assert image.shape == (H, W, 3) and image.dtype == np.uint8
    for pair in data.pairs:
        a, b = int(pair.source[-6:]), int(pair.target[-6:])
        assert b - a == pair.gap
        assert np.allclose(pair.points_source, np.round(pair.points_source))  # pixel centres
        # 16-bit millimetre depth: the geometry test bounds the error by ~0.005 px for this setup.
        truth = apply_h(plane_homography(camera(a), camera(b)), pair.points_source)
        error = np.linalg.norm(truth - pair.points_target, axis=1)
        assert error.max() < 0.05, (pair.label, error.max())
        if b != 8:  # no occluder: every pair gets its 50 points
            assert len(pair) == 50
    # The occluding box of frame 8: no target point of a pair into frame 8 lies on it.
    into_8 = [p for p in data.pairs if p.target == "frame-000008"]
    assert len(into_8) == 2
    for pair in into_8:
        ix, iy = np.floor(pair.points_target + 0.5).astype(int).T
        assert not ((iy >= 30) & (iy < 70) & (ix >= 50) & (ix < 100)).any()
    # Same seed, same points; points of a pair do not depend on the other pairs.
    again = RGBDPairs(folder, gaps=(4,), num_points=50, frames=range(9), photometric_check=False)
    first = {p.name: p for p in data.pairs}
    for pair in again.pairs:
        assert np.array_equal(first[pair.name].points_source, pair.points_source)


def test_occluded_points_would_be_there_without_the_box(folder):
    """Control for the previous test: the box region does receive points when it is not in front."""
    data = RGBDPairs(folder, gaps=(2,), num_points=400, frames=[6, 8], photometric_check=False,
                     occlusion_tolerance=1.0, occlusion_relative=0.0)  # 0.8 m box within 1 m tolerance
    (pair,) = data.pairs
    ix, iy = np.floor(pair.points_target + 0.5).astype(int).T
    assert ((iy >= 30) & (iy < 70) & (ix >= 50) & (ix < 100)).sum() > 20


def test_photometric_check_drops_the_stain(folder):
    def on_stain(pair):
        ix, iy = np.floor(pair.points_target + 0.5).astype(int).T
        return (iy >= 21) & (iy < 59) & (ix >= 21) & (ix < 59)  # inner part, clear of the blur

    kwargs = dict(gaps=(1,), num_points=300, frames=[9, 10])
    (plain,) = RGBDPairs(folder, photometric_check=False, **kwargs).pairs
    (checked,) = RGBDPairs(folder, photometric_check=True, photometric_threshold=0.15, **kwargs).pairs
    assert on_stain(plain).sum() > 20 and on_stain(checked).sum() == 0
    assert len(checked) > 100  # the rest of the plane is photometrically consistent and kept


def test_bad_frames_are_skipped_and_counted(folder):
    data = load_dataset("rgbd", folder, gaps=(1,), num_points=20, frames=range(10, 16))
    # 10-11 is the only good pair; 12 (no pose), 13 (inf pose), 14 (depth size) and 15 (absent) are out.
    assert [p.label for p in data.pairs] == ["frame-000010 -> frame-000011 (gap 1)"]
    items = {item["item"]: item["message"] for item in data.skipped.items}
    assert "missing pose" in items["frame-000012"]
    assert "non-finite" in items["frame-000013"]
    assert "differs from the colour image" in items["frame-000014"]
    assert "frame-000015" in items
    assert data.skipped.counts["unusable frame"] == 4
    # Files that fail only when decoded: the pairs using them are skipped, the frame named.
    data = RGBDPairs(folder, gaps=(1,), num_points=20, frames=range(16, 20))
    assert data.pairs == []
    items = {item["item"]: item["message"] for item in data.skipped.items}
    assert "frame-000017.color.png" in items["frame-000017"]
    assert "cannot read depth" in items["frame-000019"]
    assert data.skipped.counts["unusable frame"] == 2
    with pytest.raises(ValueError, match="gaps"):
        RGBDPairs(folder, gaps=(0,))
    with pytest.raises(KeyError, match="unknown configuration key"):
        RGBDPairs(folder, gap=5)


def test_max_pairs_split_over_gaps(folder):
    data = RGBDPairs(folder, gaps=(1, 3), max_pairs=5, num_points=5, frames=range(12), photometric_check=False)
    gaps = [p.gap for p in data.pairs]
    assert len(gaps) == 5 and gaps.count(1) == 3 and gaps.count(3) == 2


@pytest.mark.slow
def test_sevenscenes_reprojection_is_photometrically_consistent():
    """Real 7-Scenes frames: reprojected points on small gaps agree in colour far better than
    random points, the valid fraction falls slowly with the gap, and counts are sane."""
    root = shared_data("sevenscenes")
    folder = RGBDFolder(root)
    assert len(folder) == 600 and folder.skipped == []
    results = {}
    for gap in (5, 10, 20):
        data = RGBDPairs(root, gaps=(gap,), max_pairs=40, num_points=200, photometric_check=False, seed=1)
        assert len(data.pairs) == 40 and len(data.skipped) == 0
        valid = data.stats["geometric"] / data.stats["candidates"]
        errors, random_errors = [], []
        rng = np.random.default_rng(0)
        for pair in data.pairs:
            a, b = int(pair.source[-6:]), int(pair.target[-6:])
            ca, cb = folder.color(a), folder.color(b)
            errors.append(photometric_error(ca, cb, pair.points_source, pair.points_target))
            shuffled = np.c_[rng.uniform(0, 639, len(pair)), rng.uniform(0, 479, len(pair))]
            random_errors.append(photometric_error(ca, cb, pair.points_source, shuffled))
        err, rnd = np.median(np.concatenate(errors)), np.median(np.concatenate(random_errors))
        checked = RGBDPairs(root, gaps=(gap,), max_pairs=40, num_points=200, seed=1)
        kept = checked.stats["photometric"] / max(1, checked.stats["geometric"])
        results[gap] = (valid, err, rnd, kept, np.mean([len(p) for p in checked.pairs]))
        print(f"gap {gap}: valid {valid:.3f}, photometric median {err:.4f} vs random {rnd:.4f}, "
              f"photometric check keeps {kept:.3f}, points/pair {results[gap][4]:.1f}")
        assert err < 0.25 * rnd
        assert valid > 0.5 and kept > 0.8
        assert results[gap][4] > 150  # oversampling fills most pairs with 200 points
    assert results[5][0] >= results[10][0] >= results[20][0]  # more motion, less overlap
    assert results[5][1] <= results[10][1] <= results[20][1]  # and worse colour agreement


def test_budget_goes_to_the_gaps_that_have_pairs(tmp_path):
    # every second frame: gap 1 has no pair, so all of --max-pairs goes to gap 2
    for i in range(0, 16, 2):
        depth, color = render(camera(i))
        write_rgbd_frame(tmp_path, i, color, depth, camera(i), K=K)
    data = RGBDPairs(tmp_path, gaps=(1, 2), max_pairs=6, num_points=5, photometric_check=False)
    assert [p.gap for p in data.pairs] == [2] * 6
    assert data.skipped.counts["gap without frame pairs"] == 1
    assert "no two usable frames are 1 apart (8 usable frame(s), numbers 0..14, spacing 2)" in data.skipped.items[0]["message"]
    empty = RGBDPairs(tmp_path, gaps=(3,), num_points=5, photometric_check=False)
    assert empty.pairs == [] and "gap 3: 0 frame pair(s)" in empty.why_no_pairs()


def test_split_budget_passes_what_a_small_gap_cannot_use_on():
    assert RGBDPairs.split_budget({1: 0, 2: 100}, 10) == {1: 0, 2: 10}
    assert RGBDPairs.split_budget({1: 2, 5: 100, 10: 100}, 12) == {1: 2, 5: 5, 10: 5}
    assert RGBDPairs.split_budget({1: 3, 2: 4}, 100) == {1: 3, 2: 4}
    assert RGBDPairs.split_budget({1: 10, 2: 10}, 5) == {1: 3, 2: 2}


def test_the_former_points_per_pair_option_names_num_points(tmp_path):
    with pytest.raises(KeyError, match="'points_per_pair' was renamed to 'num_points'"):
        RGBDPairs(tmp_path, gaps=(1,), points_per_pair=5)
