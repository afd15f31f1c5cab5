"""The three output modes, their file formats, determinism and the ``cyclecorr sim`` command."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("pybullet")

from cyclecorr.sim.assets import builtin_assets, folder_assets  # noqa: E402
from cyclecorr.sim.writers import generate_benchmark, generate_multiview, generate_unordered  # noqa: E402

H, W = 96, 128
SMALL = {"height": H, "width": W}


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.md5(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bench")
    generate_benchmark(out, scenes=2, views=2, seed=7, scene_conf=SMALL, progress=False)
    return out


def test_unordered_writes_only_rgb(tmp_path):
    out = tmp_path / "train"
    summary = generate_unordered(out, 4, seed=1, scene_conf=SMALL, jitter=0.01, progress=False)
    files = sorted(out.iterdir())
    assert [f.name for f in files] == [f"frame-{i:06d}.png" for i in range(4)]
    for f in files:
        img = Image.open(f)
        assert img.mode == "RGB" and img.size == (W, H)
    arrays = [np.asarray(Image.open(f)) for f in files]
    assert not np.array_equal(arrays[0], arrays[1])  # objects re-arranged per frame
    assert Path(summary["contact_sheet"]).is_file() and Path(summary["contact_sheet"]).parent == tmp_path


def test_top_down_small_objects_static_background(tmp_path):
    out = tmp_path / "td"
    summary = generate_unordered(out, 4, seed=2, scene_conf=SMALL, top_down=True, small_objects=True, progress=False)
    masks_dir = Path(summary["masks"])
    assert masks_dir == tmp_path / "td-masks" and len(list(out.iterdir())) == 4
    imgs = [np.asarray(Image.open(out / f"frame-{i:06d}.png")) for i in range(4)]
    masks = [np.asarray(Image.open(masks_dir / f"frame-{i:06d}.png")) > 0 for i in range(4)]
    for m in masks:
        assert 0 < m.mean() < 0.15  # 1-3 objects, each well under 5% of the image
    # static background: wherever no frame has an object, every frame shows the same pixels
    background = ~np.any(masks, axis=0)
    assert background.mean() > 0.5
    for img in imgs[1:]:
        assert np.array_equal(img[background], imgs[0][background])


def test_multiview_layout_and_geometry(tmp_path):
    summary = generate_multiview(tmp_path, views=3, scenes=2, seed=3, scene_conf=SMALL, progress=False)
    assert len(summary["scenes"]) == 2
    scene = Path(summary["scenes"][0])
    for i in range(3):
        for suffix in ("color.png", "depth.png", "pose.txt", "mask.png"):
            assert (scene / f"frame-{i:06d}.{suffix}").is_file()
    K = np.loadtxt(scene / "camera-intrinsics.txt")
    assert K.shape == (3, 3) and K[0, 2] == pytest.approx((W - 1) / 2)
    T = np.loadtxt(scene / "frame-000000.pose.txt")
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) and np.allclose(T[3], [0, 0, 0, 1])
    depth = np.asarray(Image.open(scene / "frame-000000.depth.png"))
    assert depth.dtype == np.uint16 and 200 < np.median(depth[depth > 0]) < 2000  # millimetres
    meta = json.loads((scene / "objects.json").read_text())
    mask = np.asarray(Image.open(scene / "frame-000000.mask.png"))
    ids = {o["instance_id"] for o in meta["objects"]}
    assert ids and set(np.unique(mask)) - {0} <= ids | set(meta["distractor_instance_ids"])
    rgbd = pytest.importorskip("cyclecorr.data.rgbd")
    folder = rgbd.RGBDFolder(scene)
    assert len(folder) == 3 and not folder.skipped
    assert folder.depth(1).shape == (H, W)


def test_benchmark_coco_format(benchmark):
    data = json.loads((benchmark / "annotations.json").read_text())
    assert data["info"]["pixel_origin"] == "corner"  # COCO's convention, as annotation tools write it
    assert len(data["images"]) == 4
    cats = {c["id"]: c for c in data["categories"]}
    assert len(cats) == len(builtin_assets())
    for c in cats.values():
        assert len(c["keypoints"]) == 10 and sum(c["keypoint_is_boundary"]) == 5
    images = {im["id"]: im for im in data["images"]}
    for im in images.values():
        assert (benchmark / im["file_name"]).is_file() and (im["width"], im["height"]) == (W, H)
    assert data["annotations"]
    ids = [a["id"] for a in data["annotations"]]
    assert len(set(ids)) == len(ids)
    vis_total = 0
    for a in data["annotations"]:
        kps = np.asarray(a["keypoints"]).reshape(-1, 3)
        assert kps.shape == (10, 3) and set(kps[:, 2]) <= {0, 1, 2}
        assert (kps[kps[:, 2] == 0, :2] == 0).all()
        assert a["num_keypoints"] == int((kps[:, 2] > 0).sum())
        assert len(a["bbox"]) == 4 and a["area"] >= 0 and a["category_id"] in cats
        vis_total += int((kps[:, 2] == 2).sum())
        # visible keypoints lie in the bbox (pixel extents) and on the instance mask
        x0, y0, bw, bh = a["bbox"]
        v = kps[kps[:, 2] == 2]
        assert ((v[:, 0] >= x0) & (v[:, 0] <= x0 + bw) & (v[:, 1] >= y0) & (v[:, 1] <= y0 + bh)).all()
        mask = np.asarray(Image.open(benchmark / images[a["image_id"]]["mask_file"]))
        # corner origin: the pixel holding (x, y) is (floor(x), floor(y))
        assert (mask[np.floor(v[:, 1]).astype(int), np.floor(v[:, 0]).astype(int)] == a["mask_value"]).all()
    assert vis_total > 20


def test_benchmark_loads_with_eval_loader(benchmark):
    coco = pytest.importorskip("cyclecorr.eval.datasets.coco")
    ds = coco.COCOKeypoints(benchmark)
    assert len(ds.pairs) > 0
    assert all(len(p.points_source) == len(p.points_target) > 0 for p in ds.pairs)


def test_deterministic_with_seed(tmp_path, benchmark):
    again = tmp_path / "again"
    generate_benchmark(again, scenes=2, views=2, seed=7, scene_conf=SMALL, progress=False)
    assert _digest(again) == _digest(benchmark)
    other = tmp_path / "other"
    generate_benchmark(other, scenes=1, views=1, seed=8, scene_conf=SMALL, progress=False)
    assert _digest(other)["images/scene-0000-view-00.png"] != _digest(benchmark)["images/scene-0000-view-00.png"]


def _write_textured_cube(folder: Path) -> None:
    folder.mkdir(parents=True)
    v = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    quads = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    lines = ["mtllib box.mtl", "usemtl m"] + [f"v {x} {y} {z}" for x, y, z in v]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    lines += [f"f {a}/1 {b}/2 {c}/3 {d}/4" for a, b, c, d in quads]
    (folder / "box.obj").write_text("\n".join(lines) + "\n")
    (folder / "box.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd box_tex.png\n")
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)).save(folder / "box_tex.png")


def test_user_object_folder(tmp_path, caplog):
    _write_textured_cube(tmp_path / "meshes")
    assets = folder_assets(tmp_path / "meshes")
    assert len(assets) == 1 and assets[0].texture == tmp_path / "meshes" / "box_tex.png"
    assert assets[0].scale[0] == pytest.approx(0.075)  # 2 m cube taken as other units -> 15 cm
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no .obj"):
        folder_assets(tmp_path / "empty")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "bad.obj").write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="bad.obj"):
        folder_assets(tmp_path / "broken")
    # a broken mesh or texture next to good ones: skipped / dropped with a warning, the rest used
    (tmp_path / "meshes" / "bad.obj").write_text("v 0 0 0\nf 1 2 3\n")
    (tmp_path / "meshes" / "box_tex.png").write_bytes(b"not a png")
    with caplog.at_level("WARNING"):
        assets = folder_assets(tmp_path / "meshes")
    assert [a.name for a in assets] == ["box"] and assets[0].texture is None
    assert "bad.obj" in caplog.text and "unreadable texture" in caplog.text


def test_cli_end_to_end(tmp_path, capsys):
    from cyclecorr.cli import main

    _write_textured_cube(tmp_path / "meshes")
    out = tmp_path / "bench"
    rc = main(
        [
            "sim",
            "benchmark",
            "--out",
            str(out),
            "--num",
            "1",
            "--views",
            "2",
            "--size",
            f"{H}x{W}",
            "--objects",
            str(tmp_path / "meshes"),
            "--only-objects",
            "--num-objects",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    data = json.loads((out / "annotations.json").read_text())
    assert [c["name"] for c in data["categories"]] == ["box"]
    assert len(data["images"]) == 2 and (out / "contact_sheet.png").is_file()
    assert "frames/s" in capsys.readouterr().out
    rc = main(["sim", "unordered", "--out", str(tmp_path / "u"), "--num", "2", "--size", f"{H}x{W}", "--no-progress"])
    assert rc == 0 and len(list((tmp_path / "u").glob("*.png"))) == 2
    assert main(["sim", "unordered", "--out", str(tmp_path / "x"), "--num", "0"]) == 1
    assert main(["sim", "benchmark", "--out", str(tmp_path / "y"), "--objects", str(tmp_path / "nope")]) == 1
    assert main(["sim", "benchmark", "--out", str(tmp_path / "y"), "--top-down"]) == 1
    with pytest.raises(SystemExit):
        main(["sim", "unordered", "--out", str(tmp_path / "z"), "--size", "big"])


def test_builtin_assets_without_robosuite(monkeypatch):
    """pybullet alone (pybullet_data) still gives at least six textured objects and textures."""
    from cyclecorr.sim import assets as sim_assets

    real = sim_assets.package_dir
    monkeypatch.setattr(sim_assets, "package_dir", lambda name: None if name == "robosuite" else real(name))
    found = sim_assets.builtin_assets()
    assert len(found) >= 6 and all(a.source == "pybullet_data" for a in found)
    assert all(a.mesh.is_file() and a.texture.is_file() for a in found)
    assert sim_assets.texture_images() and sim_assets.distractor_meshes()


def test_benchmark_pixel_origin_is_read_from_the_file(benchmark, caplog):
    coco = pytest.importorskip("cyclecorr.eval.datasets.coco")
    auto = coco.COCOKeypoints(benchmark)
    explicit = coco.COCOKeypoints(benchmark, pixel_origin="corner")
    contradicting = coco.COCOKeypoints(benchmark, pixel_origin="center")  # the file's declaration wins
    assert auto.conf["pixel_origin"] == contradicting.conf["pixel_origin"] == "corner"
    assert "declares info.pixel_origin='corner'" in caplog.text
    for other in (explicit, contradicting):
        assert all((a.points_source == b.points_source).all() for a, b in zip(auto.pairs, other.pairs))


def _old_convention_copy(benchmark: Path, out: Path) -> Path:
    """The same scene as the benchmark writer wrote it before the switch to COCO's corner origin:
    pixel-centre coordinates (labelled keypoints and bbox origins 0.5 lower), ``info.pixel_origin
    = "center"``, the same images."""
    data = json.loads((benchmark / "annotations.json").read_text())
    data["info"]["pixel_origin"] = "center"
    for ann in data["annotations"]:
        kps = np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
        kps[kps[:, 2] > 0, :2] -= 0.5
        ann["keypoints"] = [round(float(x), 3) for x in kps.reshape(-1)]
        ann["bbox"] = [round(b - 0.5 * (i < 2), 3) for i, b in enumerate(ann["bbox"])]
    out.mkdir()
    (out / "annotations.json").write_text(json.dumps(data))
    (out / "images").symlink_to(benchmark / "images")
    return out


def test_old_and_new_convention_files_evaluate_identically(benchmark, tmp_path):
    """sim benchmark -> evaluate: the corner-origin file gives the numbers the pixel-centre file
    (the writer's format before) gave, point for point."""
    coco = pytest.importorskip("cyclecorr.eval.datasets.coco")
    from cyclecorr.eval.matching import evaluate
    from cyclecorr.eval.methods import create_method

    old_file = _old_convention_copy(benchmark, tmp_path / "old")
    new, old = coco.COCOKeypoints(benchmark), coco.COCOKeypoints(old_file)
    assert (new.conf["pixel_origin"], old.conf["pixel_origin"]) == ("corner", "center")
    assert [p.name for p in new.pairs] == [p.name for p in old.pairs] and new.pairs
    for a, b in zip(new.pairs, old.pairs):
        np.testing.assert_allclose(a.points_source, b.points_source, atol=1e-9)
        np.testing.assert_allclose(a.points_target, b.points_target, atol=1e-9)
    method = create_method("sift", grid_step=2)
    results = [evaluate(method, ds, progress=False).metrics for ds in (new, old)]
    assert results[0]["num_keypoints"] == results[1]["num_keypoints"] > 0
    for level in ("keypoints", "per_pair"):
        for column, stats in results[0][level].items():
            assert stats == pytest.approx(results[1][level][column], abs=1e-9), (level, column)
    assert results[0]["pck_curve"] == pytest.approx(results[1]["pck_curve"], abs=1e-12)




def test_readers_find_what_the_writers_wrote_by_the_shared_layout(benchmark, tmp_path):
    """``cyclecorr.data.sim_layout`` is the one statement of the file names: the writers write them
    and its readers recover every object's name from the benchmark and multi-view folders."""
    from cyclecorr.data import sim_layout

    coco = json.loads((benchmark / sim_layout.ANNOTATIONS).read_text())
    names = sim_layout.benchmark_object_names(benchmark)
    categories = {c["name"] for c in coco["categories"]}
    assert (benchmark / sim_layout.IMAGES / sim_layout.benchmark_image_name(1, 1)).is_file()
    for image in coco["images"]:
        stem = Path(image["file_name"]).stem
        mask = np.asarray(Image.open(benchmark / image[sim_layout.MASK_FILE]))
        objects = {int(v) for v in np.unique(mask) if 0 < v < sim_layout.FIRST_DISTRACTOR_ID}
        assert objects and objects <= set(names[stem]) and set(names[stem].values()) <= categories
    generate_multiview(tmp_path, views=2, scenes=1, seed=4, scene_conf=SMALL, progress=False)
    scene = tmp_path / sim_layout.scene_folder_name(0)
    meta = json.loads((scene / sim_layout.OBJECTS).read_text())
    assert sim_layout.multiview_object_names(scene) == {o["instance_id"]: o["name"] for o in meta["objects"]}
    mask = np.asarray(Image.open(scene / sim_layout.mask_name(1)))
    assert sim_layout.MASK_NAME_RE.match(sim_layout.mask_name(1))
    distractors = {int(v) for v in np.unique(mask) if v >= sim_layout.FIRST_DISTRACTOR_ID}
    assert distractors <= set(meta["distractor_instance_ids"])
    assert sim_layout.multiview_object_names(tmp_path) == {} and sim_layout.benchmark_object_names(tmp_path) == {}
