"""Collage scenes: warps follow the matrices, correspondences are exact, occlusion is respected."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from skimage import data as skdata
from torch.utils.data import DataLoader

from cyclecorr.data.collage import (
    CollageDataset,
    ObjectCrop,
    apply_matrix,
    compose,
    load_crops,
    similarity_matrix,
    warp_crop,
)

SIZE = (96, 128)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One thread each for torch and OpenCV, as in a DataLoader worker: on a busy 2-core machine
    their two thread pools otherwise spin against each other and an item takes 20x longer."""
    torch_threads, cv2_threads = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    yield
    torch.set_num_threads(torch_threads)
    cv2.setNumThreads(cv2_threads)


def _ellipse(h: int, w: int, fx: float = 0.42, fy: float = 0.45) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return ((xx - (w - 1) / 2) / (w * fx)) ** 2 + ((yy - (h - 1) / 2) / (h * fy)) ** 2 < 1


@pytest.fixture(scope="module")
def cat() -> tuple[np.ndarray, np.ndarray]:
    """A textured real photo (the cat's face) with a hand-made elliptical mask."""
    img = skdata.chelsea()[40:240, 120:330]
    return img, _ellipse(*img.shape[:2])


def _sample(image: torch.Tensor, points: torch.Tensor) -> np.ndarray:
    """Bilinear colours ``(N, 3)`` of ``image (3, H, W)`` at ``points (N, 2)`` (pixel-centre coordinates)."""
    img = image.permute(1, 2, 0).numpy()
    p = points.numpy().astype(np.float32)
    return cv2.remap(img, p[None, :, 0], p[None, :, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]


# -- geometry ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "angle,scale,shear,aspect",
    [(0.0, 1.0, 0.0, 1.0), (37.0, 1.3, 0.0, 1.0), (-120.0, 0.4, 0.0, 1.0), (15.0, 0.9, 12.0, 1.2)],
)
def test_warp_puts_crop_point_at_matrix_image(angle, scale, shear, aspect):
    """A blob at a sub-pixel crop point lands at ``M p``: OpenCV's pixel convention is ours (also when shrinking)."""
    h, w = 60, 80
    p = np.array([33.3, 27.6])
    yy, xx = np.mgrid[:h, :w]
    blob = np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * 3.0**2)).astype(np.float32)
    M = similarity_matrix((40.0, 30.0), (70.2, 45.9), angle, scale, shear, aspect)
    out = warp_crop(blob, M, (100, 140))
    ys, xs = np.mgrid[:100, :140]
    centroid = np.array([(out * xs).sum(), (out * ys).sum()]) / out.sum()
    expected = apply_matrix(M, p[None])[0]
    assert np.abs(centroid - expected).max() < 0.03, (centroid, expected)
    # a half-pixel convention error would show as ~0.5 px; the naive direct shrink of a 0.4 map aliases
    assert np.abs(out.sum() - blob.sum() * abs(np.linalg.det(M[:2, :2]))) / out.sum() < 0.02


def test_warp_agrees_with_kornia_align_corners():
    """kornia ``warp_affine(align_corners=True)`` with the same matrix gives the same image."""
    from kornia.geometry.transform import warp_affine

    img = skdata.chelsea()[:60, :80].astype(np.float32) / 255.0
    M = similarity_matrix((40.0, 30.0), (50.0, 41.0), 25.0, 1.1)
    ours = warp_crop(img, M, (90, 100))
    theirs = warp_affine(
        torch.from_numpy(img).permute(2, 0, 1)[None], torch.from_numpy(M[:2]).float()[None], (90, 100),
        mode="bilinear", padding_mode="zeros", align_corners=True,
    )[0].permute(1, 2, 0).numpy()
    assert np.abs(ours - theirs)[2:-2, 2:-2].max() < 2e-3


def test_similarity_matrix_moves_centre_and_rotates_counter_clockwise():
    M = similarity_matrix((10.0, 5.0), (50.0, 60.0), angle=90.0, scale=2.0)
    np.testing.assert_allclose(apply_matrix(M, np.array([[10.0, 5.0]])), [[50.0, 60.0]], atol=1e-12)
    # a step to the right (+x) turns into a step up (-y) on screen, twice as long
    np.testing.assert_allclose(apply_matrix(M, np.array([[11.0, 5.0]])), [[50.0, 58.0]], atol=1e-12)
    F = similarity_matrix((0.0, 0.0), (0.0, 0.0), flip=True)
    np.testing.assert_allclose(apply_matrix(F, np.array([[3.0, 4.0]])), [[-3.0, 4.0]])


def test_compose_visibility_of_a_covered_object():
    """An occluder pasted over the left half of an object takes that half's visibility."""
    obj = ObjectCrop(np.full((20, 20, 3), 200, np.uint8), np.ones((20, 20), bool), "obj", "obj")
    occ = ObjectCrop(np.full((30, 10, 3), 50, np.uint8), np.ones((30, 10), bool), "occ", "occ")
    bg = np.full((60, 80, 3), 0.1, np.float32)
    M_obj = similarity_matrix((9.5, 9.5), (40.0, 30.0))  # covers x 30.5 .. 49.5
    M_occ = similarity_matrix((4.5, 14.5), (35.0, 30.0))  # covers x 30.5 .. 39.5
    image, vis = compose(bg, [(obj, M_obj), (occ, M_occ)])
    assert vis.shape == (2, 60, 80)
    np.testing.assert_allclose(vis[0, 25:35, 31:39], 0.0, atol=1e-6)  # covered
    np.testing.assert_allclose(vis[0, 25:35, 41:49], 1.0, atol=1e-6)  # free
    np.testing.assert_allclose(vis[1, 25:35, 31:39], 1.0, atol=1e-6)
    np.testing.assert_allclose(image[30, 45], 200 / 255, atol=1e-6)
    np.testing.assert_allclose(image[30, 35], 50 / 255, atol=1e-6)
    np.testing.assert_allclose(image[5, 5], 0.1)
    # the weights explain every pixel, soft edges included: sum of weight x colour + rest x background
    rest = 1.0 - vis.sum(0)
    assert rest.min() > -1e-6
    np.testing.assert_allclose(image[..., 0], vis[0] * 200 / 255 + vis[1] * 50 / 255 + rest * 0.1, atol=1e-5)


# -- the dataset -------------------------------------------------------------------------------------
def test_item_keys_shapes_and_collate(cat):
    ds = CollageDataset([cat], size=SIZE, num_points=64, length=4, seed=0)
    item = ds[0]
    assert set(item) == {"image_a", "image_b", "points_a", "points_b", "valid", "mask_a", "mask_b", "index", "num_objects"}
    assert item["image_a"].shape == (3, *SIZE) and item["image_a"].dtype == torch.float32
    assert 0.0 <= float(item["image_a"].min()) and float(item["image_a"].max()) <= 1.0
    assert item["points_a"].shape == (64, 2) and item["points_b"].dtype == torch.float32
    assert item["valid"].shape == (64,) and item["valid"].dtype == torch.bool
    assert item["mask_a"].shape == (1, *SIZE)
    batch = next(iter(DataLoader(ds, batch_size=2)))
    assert batch["points_a"].shape == (2, 64, 2) and batch["mask_b"].shape == (2, 1, *SIZE)
    no_masks = CollageDataset([cat], size=SIZE, num_points=8, length=1, conf={"return_masks": False})[0]
    assert "mask_a" not in no_masks


def test_colours_agree_at_corresponding_points(cat):
    """The same point of a textured photo crop has the same colour in both scenes (and random pairs do not)."""
    ds = CollageDataset([cat], size=SIZE, num_points=200, length=6, seed=3, conf={"object_size": (0.35, 0.6)})
    diffs, shuffled = [], []
    rng = np.random.default_rng(0)
    for i in range(len(ds)):
        item = ds[i]
        v = item["valid"]
        assert v.sum() > 50
        ca, cb = _sample(item["image_a"], item["points_a"][v]), _sample(item["image_b"], item["points_b"][v])
        diffs.append(np.abs(ca - cb).mean())
        shuffled.append(np.abs(ca - cb[rng.permutation(len(cb))]).mean())
    # measured: 0.011 exact; 0.023 with points_b off by half a pixel, 0.039 by one; 0.144 shuffled
    assert np.mean(diffs) < 0.018, diffs
    assert np.mean(diffs) < 0.15 * np.mean(shuffled), (diffs, shuffled)


def test_points_lie_on_the_object_masks(cat):
    astro = skdata.astronaut()[::2, ::2]
    objects = [cat, (astro, _ellipse(*astro.shape[:2], 0.3, 0.4))]
    ds = CollageDataset(objects, size=SIZE, num_points=100, length=5, seed=1, conf={"num_objects": (2, 2)})
    for i in range(len(ds)):
        c = ds.make(i)
        for j, k in enumerate(c.objects):
            sel = (c.source_object == j) & c.valid
            crop = ds.crops[k]
            src = c.source_points[sel].round().astype(int)
            assert crop.mask[src[:, 1], src[:, 0]].all()
            # the points are the images of the source points under both maps, which invert exactly
            back = apply_matrix(np.linalg.inv(c.matrices_b[j]), c.points_b[sel])
            np.testing.assert_allclose(back, c.source_points[sel], atol=1e-6)
        item = ds[i]
        v = item["valid"]
        for key in "ab":
            p = item[f"points_{key}"][v]
            assert (_sample(item[f"mask_{key}"].expand(3, -1, -1), p)[:, 0] > 0.5).all()
            assert ((p >= -0.5) & (p < torch.tensor([SIZE[1] - 0.5, SIZE[0] - 0.5]))).all()


def test_occluded_points_are_invalid(cat):
    """A pure-green distractor forced over the object: points under it are invalid, visible ones valid."""
    green = np.zeros((60, 60, 3), np.uint8)
    green[..., 1] = 255
    ds = CollageDataset(
        [cat, (green, np.ones((60, 60), bool))], size=SIZE, num_points=400, length=6, seed=2,
        conf={"num_objects": (1, 1), "num_distractors": (1, 1), "distractor_order": "top",
              "distractor_spread": 0.25, "object_size": (0.4, 0.5), "margin": 0.3, "oversample": 1},
    )
    occluded_seen = 0
    for i in range(len(ds)):
        c = ds.make(i)
        if ds.crops[c.objects[0]].source != "objects[0]":
            continue  # the green square was drawn as the object and the cat as the distractor
        for image, points, visible in ((c.image_a, c.points_a, c.visible_a), (c.image_b, c.points_b, c.visible_b)):
            q = points.round().astype(int)
            inside = (q[:, 0] >= 0) & (q[:, 0] < SIZE[1]) & (q[:, 1] >= 0) & (q[:, 1] < SIZE[0])
            colour = image[q[inside, 1], q[inside, 0]]
            is_green = (colour[:, 1] > 0.99) & (colour[:, 0] < 0.01) & (colour[:, 2] < 0.01)
            assert not visible[inside][is_green].any()  # under the occluder: never visible
            occluded_seen += int(is_green.sum())
            assert visible[inside][~is_green].mean() > 0.9  # elsewhere: visible (up to the soft edges)
        assert not c.valid[~(c.visible_a & c.visible_b)].any()
    assert occluded_seen > 100  # the test did cover points


def test_deterministic_per_seed_and_index(cat):
    astro = skdata.astronaut()[::2, ::2]
    objects = [cat, (astro, _ellipse(*astro.shape[:2]))]
    kw = dict(size=SIZE, num_points=50, length=4, conf={"num_distractors": (0, 1)})
    a, b = CollageDataset(objects, seed=5, **kw), CollageDataset(objects, seed=5, **kw)
    later = b[3]  # accessed in another order
    a1, a3, b1 = a[1], a[3], b[1]
    for key in ("image_a", "image_b", "points_a", "points_b", "valid", "mask_a"):
        assert torch.equal(a3[key], later[key]), key
        assert torch.equal(a1[key], b1[key]), key
    other = CollageDataset(objects, seed=6, **kw)[3]
    assert not torch.equal(other["points_a"], later["points_a"])
    assert not torch.equal(a[0]["image_a"], a1["image_a"])


def test_backgrounds_folder(cat, tmp_path):
    for name in ("coffee", "rocket"):
        cv2.imwrite(str(tmp_path / f"{name}.jpg"), cv2.cvtColor(getattr(skdata, name)(), cv2.COLOR_RGB2BGR))
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.warns(UserWarning, match="broken.png"):
        ds = CollageDataset([cat], size=SIZE, num_points=20, length=8, backgrounds=tmp_path)
        items = [ds[i] for i in range(8)]
    assert any("broken.png" in s for s in ds.skipped)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fresh = CollageDataset([cat], size=SIZE, num_points=20, length=8, backgrounds=tmp_path)[5]
    assert torch.equal(fresh["image_a"], items[5]["image_a"])  # the same item, broken file known or not
    for item in items:
        bg_a = item["image_a"][:, item["mask_a"][0] == 0]
        bg_b = item["image_b"][:, item["mask_b"][0] == 0]
        assert bg_a.std() > 0.02 and bg_b.std() > 0.02
        assert abs(float(bg_a.mean()) - float(bg_b.mean())) > 1e-3  # two different backgrounds


# -- crop sources ------------------------------------------------------------------------------------
def _write(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), array)


def test_prepare_folder_components_skips_and_counts(tmp_path):
    photo = skdata.astronaut()[::4, ::4]  # 128 x 128
    mask = np.zeros((128, 128), np.uint8)
    mask[10:50, 10:60] = 255  # two objects
    mask[70:120, 60:110] = 255
    mask[2:5, 120:124] = 255  # 12 pixels: below min_area
    _write(tmp_path / "images/frame_000000.png", photo)
    _write(tmp_path / "masks/frame_000000.png", mask)
    _write(tmp_path / "images/frame_000001.png", photo)
    _write(tmp_path / "masks/frame_000001.png", np.zeros((128, 128), np.uint8))  # nothing in view
    (tmp_path / "images/frame_000002.png").write_bytes(b"\x89PNG broken")
    _write(tmp_path / "masks/frame_000002.png", mask)
    with pytest.warns(UserWarning, match="skipped 3"):
        ds = CollageDataset(tmp_path, size=SIZE, num_points=30, length=2)
    assert ds.counts == {"images": 3, "unreadable": 1, "empty_masks": 1, "small": 1, "crops": 2}
    assert len(ds.skipped) == 3 and any("frame_000002.png" in s for s in ds.skipped)
    assert ds[0]["valid"].any()
    crops, skipped, counts = load_crops(tmp_path)  # full size (the dataset shrinks crops larger than it needs)
    assert skipped == ds.skipped
    assert sorted(int(c.mask.sum()) for c in crops) == [40 * 50, 50 * 50]
    np.testing.assert_array_equal(crops[0].image[2:-2, 2:-2], photo[10:50, 10:60])  # padding 2


def test_sim_multiview_instance_masks(tmp_path):
    scene = tmp_path / "scene-000"
    rgb = skdata.coffee()[::4, ::4]  # 100 x 150
    ids = np.zeros(rgb.shape[:2], np.uint16)
    ids[10:40, 10:50] = 1
    ids[50:90, 60:120] = 2
    ids[5:30, 120:145] = 1000  # a distractor
    for i in range(2):
        _write(scene / f"frame-{i:06d}.color.png", rgb)
        _write(scene / f"frame-{i:06d}.mask.png", ids)
    objects = [{"instance_id": 1, "name": "bread"}, {"instance_id": 2, "name": "can"}]
    (scene / "objects.json").write_text(json.dumps({"objects": objects}))
    crops, skipped, counts = load_crops(tmp_path)
    assert counts["crops"] == 4 and not skipped
    assert sorted({c.object_id for c in crops}) == ["sim:bread", "sim:can"]
    assert sorted(int(c.mask.sum()) for c in crops) == [30 * 40, 30 * 40, 40 * 60, 40 * 60]
    with_distractors, _, _ = load_crops(tmp_path, {"sim_distractors": True})
    assert len(with_distractors) == 6
    ds = CollageDataset(tmp_path, size=SIZE, num_points=40, length=6, conf={"num_objects": (2, 2)})
    for i in range(len(ds)):  # two crops of the same object never meet in one item
        objs = [ds.crops[k].object_id for k in ds.make(i).objects]
        assert len(set(objs)) == len(objs) == 2
    # the benchmark layout (images/ + 16-bit masks/) is split by instance id too
    _write(tmp_path / "bench/images/scene-0000-view-00.png", rgb)
    _write(tmp_path / "bench/masks/scene-0000-view-00.png", ids)
    bench, _, _ = load_crops(tmp_path / "bench")
    assert len(bench) == 2 and all(c.object_id.endswith(("#id1", "#id2")) for c in bench)
    coco = {"images": [{"id": 7, "file_name": "images/scene-0000-view-00.png"}], "categories": [{"id": 3, "name": "can"}],
            "annotations": [{"image_id": 7, "category_id": 3, "mask_value": 2}]}
    (tmp_path / "bench/annotations.json").write_text(json.dumps(coco))
    bench, _, _ = load_crops(tmp_path / "bench")  # names from the COCO file where it has them
    assert sorted(c.object_id.rsplit("/", 1)[-1] for c in bench) == ["scene-0000-view-00.png#id1", "sim:can"]


def test_errors_name_the_problem(tmp_path, cat):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        CollageDataset(tmp_path / "nowhere")
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="not a collage crop source"):
        CollageDataset(tmp_path / "plain")
    empty = tmp_path / "empty"
    _write(empty / "images/a.png", skdata.coffee()[::8, ::8])
    _write(empty / "masks/a.png", np.zeros((50, 75), np.uint8))
    with pytest.raises(ValueError, match=r"no usable object crops.*empty mask"):
        CollageDataset(empty)
    _write(empty / "images/b.png", skdata.coffee()[::8, ::8])
    with pytest.raises(FileNotFoundError, match=r"no mask for 1 of 2 images: b.png"):
        CollageDataset(empty)
    _write(empty / "masks/b.png", np.full((40, 75), 255, np.uint8))
    with pytest.raises(ValueError, match=r"b.png: mask size 75x40 differs from image .*b.png \(75x50\)"):
        CollageDataset(empty)
    scene = tmp_path / "sim/scene-000"
    _write(scene / "frame-000000.mask.png", np.ones((10, 10), np.uint16))
    with pytest.raises(FileNotFoundError, match="frame-000000.mask.png: no colour image"):
        CollageDataset(tmp_path / "sim")
    img, mask = cat
    with pytest.raises(ValueError, match=r"objects\[1\]: empty mask"):
        CollageDataset([cat, (img, np.zeros_like(mask))])
    with pytest.raises(ValueError, match=r"objects\[0\]: mask shape \(10, 10\) differs"):
        CollageDataset([(img, np.ones((10, 10), bool))])
    with pytest.raises(ValueError, match="found 0 images"):
        CollageDataset([cat], backgrounds=tmp_path / "plain")
    with pytest.raises(KeyError, match="unknown configuration key 'rotations'"):
        CollageDataset([cat], conf={"rotations": 3})
    with pytest.raises(IndexError):
        CollageDataset([cat], length=2)[2]


def test_cross_view_crops_with_depth_reprojection(tmp_path):
    """Two RGB-D views of a textured plane 2 m away, the camera moved 6 cm sideways (6 px at f = 200):
    scene B pastes the other view's crop, and corresponding points still show the same colour."""
    from cyclecorr.data.rgbd import write_rgbd_frame

    photo = skdata.chelsea()[60:180, 100:266]  # 120 x 166
    H, W, shift = 120, 160, 6
    K = np.array([[200.0, 0, (W - 1) / 2], [0, 200.0, (H - 1) / 2], [0, 0, 1]])
    scene = tmp_path / "scene-000"
    for i, (dx, tx) in enumerate(((0, 0.0), (shift, 0.06))):
        pose = np.eye(4)
        pose[0, 3] = tx
        # camera moved right by tx: the plane moves left by f * tx / Z = 6 pixels
        write_rgbd_frame(scene, i, photo[:, dx : dx + W], np.full((H, W), 2.0), pose, K=K)
        ids = np.zeros((H, W), np.uint16)
        ids[30:90, 40 - dx : 110 - dx] = 1
        _write(scene / f"frame-{i:06d}.mask.png", ids)
    (scene / "objects.json").write_text(json.dumps({"objects": [{"instance_id": 1, "name": "plane"}]}))
    ds = CollageDataset(tmp_path, size=SIZE, num_points=200, length=4, seed=0,
                        conf={"cross_view": True, "object_size": (0.5, 0.6), "num_distractors": (0, 0)})
    for i in range(len(ds)):
        c = ds.make(i)
        a, b = ds.crops[c.objects[0]], ds.crops[c.objects_b[0]]
        assert a.view[1] != b.view[1]  # scene B shows the other view's crop
        # in frame pixels the reprojection is the known shift: left going 0 -> 1, right going 1 -> 0
        d = -shift if a.view[1] == 0 else shift
        expected = c.source_points + np.asarray(a.origin) + [d, 0] - np.asarray(b.origin)
        assert c.visible_b.mean() > 0.5
        np.testing.assert_allclose(c.crop_points_b[c.visible_b], expected[c.visible_b], atol=1e-6)
        item = ds[i]
        v = item["valid"]
        assert v.sum() > 100
        ca, cb = _sample(item["image_a"], item["points_a"][v]), _sample(item["image_b"], item["points_b"][v])
        assert np.abs(ca - cb).mean() < 0.018
    with pytest.raises(ValueError, match="cross_view needs crops of RGB-D frame folders"):
        CollageDataset([(photo, np.ones(photo.shape[:2], bool))], conf={"cross_view": True})


def test_supervised_training_step_accepts_collage_batches(cat):
    """The distributional-loss step of the training module takes a collage batch as it is."""
    from cyclecorr.train.config import build_config, parse_override
    from cyclecorr.train.module import DescriptorTrainer

    overrides = ["loss.name=distributional", "model.pretrained=false", "data.size=[96, 128]"]
    module = DescriptorTrainer(build_config("cpu", [parse_override(o) for o in overrides]))
    batch = next(iter(DataLoader(CollageDataset([cat], size=SIZE, num_points=64, length=2), batch_size=2)))
    out = module.loss(module.supervised_inputs(batch))
    assert torch.isfinite(out.loss)
    out.loss.backward()
    grads = [p.grad.abs().sum() for p in module.parameters() if p.grad is not None]
    assert grads and float(sum(grads)) > 0
