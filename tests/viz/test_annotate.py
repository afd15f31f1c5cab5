"""``cyclecorr annotate``: frame choice, proposals, the COCO file (written, read back, continued),
CVAT / Label Studio files opened for correction, the HTTP rules and the command's error lines."""

from __future__ import annotations

import http.client
import json
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from cyclecorr.api import DescriptorModel
from cyclecorr.cli import main
from cyclecorr.eval.datasets import load_dataset
from cyclecorr.viz.annotate import AnnotationSession, choose_frames, open_session, parse_names, read_labels
from cyclecorr.viz.viewer import make_server

SHIFT = (16, 8)  # (x, y) pixels: whole descriptor cells, so a patch descriptor moves exactly


class PatchCode(torch.nn.Module):
    """An identity-like descriptor: a fixed random projection of each 8x8 patch (stride 8). A
    shift by whole cells moves the descriptor image exactly, so the true match scores 1."""

    stride = 8

    def __init__(self, dim: int = 16):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.conv = torch.nn.Conv2d(3, dim, 8, stride=8, bias=False)
        self.conv.weight.data = torch.randn(dim, 3, 8, 8, generator=g)

    def forward(self, images):
        return F.normalize(self.conv(images - 0.5), dim=1)


def texture(h: int = 96, w: int = 128, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((h, w, 3)) * 255).astype(np.uint8)


@pytest.fixture
def patch_model():
    return DescriptorModel(PatchCode())


@pytest.fixture
def shifted(tmp_path) -> list[Path]:
    """Three frames: a texture, the same texture moved by SHIFT, another texture."""
    a = texture()
    paths = [tmp_path / "rec" / n for n in ("f0.png", "f1.png", "f2.png")]
    paths[0].parent.mkdir()
    Image.fromarray(a).save(paths[0])
    Image.fromarray(np.roll(a, (SHIFT[1], SHIFT[0]), axis=(0, 1))).save(paths[1])
    Image.fromarray(texture(seed=1)).save(paths[2])
    return paths


POINTS = [(30.0, 20.0), (50.3, 41.7), (75.0, 60.5), (90.5, 33.0)]


# -- frame choice -------------------------------------------------------------------------------
def test_choose_frames_takes_different_frames_starting_from_the_first():
    g = torch.Generator().manual_seed(0)
    base = F.normalize(torch.randn(4, 32, generator=g), dim=1)
    # 12 frames: four looks, each repeated three times (with tiny noise) in a recording order
    order = [0, 0, 1, 1, 1, 0, 2, 2, 3, 3, 3, 2]
    desc = base[order] + 1e-3 * torch.randn(12, 32, generator=g)
    chosen = choose_frames(desc, 4)
    assert chosen[0] == 0 and chosen == sorted(chosen)
    assert sorted(order[i] for i in chosen) == [0, 1, 2, 3]  # one frame of each look
    assert choose_frames(desc, 1) == [0]
    with pytest.raises(ValueError, match="cannot choose 13 frames from 12"):
        choose_frames(desc, 13)


def test_frames_chosen_from_images_skip_the_near_copy(patch_model, shifted, tmp_path):
    session = open_session(patch_model, shifted, tmp_path / "l.json", 2, ["a"], log=lambda *_: None)
    assert [p.name for p in session.frames] == ["f0.png", "f2.png"]  # f1 is f0 moved by two cells


def test_parse_names():
    assert parse_names(" handle, rim ,base") == ["handle", "rim", "base"]
    assert parse_names(None) == []
    for bad, message in [(",", "give point"), ("a,,b", "empty name"), ("a,b,a", "more than once"), ("  ", "give point")]:
        with pytest.raises(ValueError, match=message):
            parse_names(bad)


# -- proposals ---------------------------------------------------------------------------------
def test_proposals_land_within_a_pixel_of_the_shifted_points(patch_model, shifted, tmp_path):
    session = AnnotationSession(patch_model, shifted[:2], tmp_path / "l.json", names=["a", "b", "c", "d"])
    for j, (x, y) in enumerate(POINTS):
        session.act({"op": "place", "frame": 0, "point": j, "x": x, "y": y})
    state = session.act({"op": "goto", "frame": 1})
    assert [p["status"] for p in state["points"]] == ["proposed"] * 4
    for p, (x, y) in zip(state["points"], POINTS):
        assert abs(p["x"] - (x + SHIFT[0])) <= 1.0 and abs(p["y"] - (y + SHIFT[1])) <= 1.0, p
        assert p["score"] > 0.99
    assert state["progress"] == "frame 2 of 2, 4 of 8 points"


def test_proposals_scale_back_to_the_original_pixels(patch_model, tmp_path):
    a = texture(192, 256)
    paths = [tmp_path / "a.png", tmp_path / "b.png"]
    Image.fromarray(a).save(paths[0])
    Image.fromarray(np.roll(a, (16, 32), axis=(0, 1))).save(paths[1])
    session = AnnotationSession(patch_model, paths, tmp_path / "l.json", names=["a"], max_side=128)  # model at half size
    session.act({"op": "place", "frame": 0, "point": 0, "x": 100.5, "y": 80.5})
    p = session.proposals(1)[0]
    assert abs(p["x"] - 132.5) <= 2.0 and abs(p["y"] - 96.5) <= 2.0, p


# -- the file: written, read by the project's reader, continued ----------------------------------
def annotated(session: AnnotationSession) -> AnnotationSession:
    for j, (x, y) in enumerate(POINTS):
        session.act({"op": "place", "frame": 0, "point": j, "x": x, "y": y})
    session.act({"op": "accept", "frame": 0})  # nothing proposed on frame 1 itself; opens frame 2
    session.act({"op": "place", "frame": 1, "point": 1, "x": 80.0, "y": 70.0})  # a drag
    session.act({"op": "hide", "frame": 1, "point": 2})
    session.act({"op": "accept", "frame": 1})
    return session


def test_saved_file_reads_back_with_the_coco_reader(patch_model, shifted, tmp_path):
    out = tmp_path / "labels" / "labels.json"
    out.parent.mkdir()
    annotated(AnnotationSession(patch_model, shifted[:2], out, names=["a", "b", "c", "d"]))
    data = json.loads(out.read_text())
    assert data["info"]["pixel_origin"] == "corner"
    assert [c["keypoints"] for c in data["categories"]] == [["a", "b", "c", "d"]]
    assert data["annotations"][0]["keypoints"][:3] == [30.5, 20.5, 2]  # corner origin
    assert data["annotations"][1]["keypoints"][8] == 0  # the hidden point
    ds = load_dataset("coco", out)
    assert not ds.skipped.counts
    assert len(ds.pairs) == 2
    pair = next(p for p in ds.pairs if ds.image(p.source).path.name == "f0.png")
    assert np.allclose(pair.points_source, [POINTS[0], POINTS[1], POINTS[3]], atol=0.01)
    expected_target = [[POINTS[0][0] + 16, POINTS[0][1] + 8], [80.0, 70.0], [POINTS[3][0] + 16, POINTS[3][1] + 8]]
    assert np.allclose(pair.points_target, expected_target, atol=1.0)
    assert not list(out.parent.glob(".*.tmp"))  # the atomic write leaves no temporary file


def test_a_session_continues_where_it_stopped(patch_model, shifted, tmp_path):
    out = tmp_path / "labels.json"
    first = annotated(AnnotationSession(patch_model, shifted[:2], out, names=["a", "b", "c", "d"]))
    first.act({"op": "goto", "frame": 0})
    again = open_session(patch_model, shifted, out, 8, data=read_labels(out), log=lambda *_: None)
    assert again.frames == first.frames and again.names == ["a", "b", "c", "d"]
    for f in range(2):
        for j in range(4):
            a, b = first.labels[f][j], again.labels[f][j]
            assert (a is None) == (b is None) and (a is None or a[2] == b[2])
            assert a is None or a[2] == 0 or np.allclose(a[:2], b[:2], atol=0.01)
    assert again.labels[1][2][2] == 0  # still marked not visible, not "not labelled"
    assert again.current == 0
    assert json.loads(out.read_text()) == json.loads(json.dumps(first.to_coco()))  # reopening changes nothing
    with pytest.raises(ValueError, match="leave --names out"):
        open_session(patch_model, shifted, out, 8, ["x"], data=read_labels(out), log=lambda *_: None)


def test_undo_restores_the_previous_labels(patch_model, shifted, tmp_path):
    session = AnnotationSession(patch_model, shifted[:2], tmp_path / "l.json", names=["a", "b"])
    session.act({"op": "place", "frame": 0, "point": 0, "x": 10, "y": 10})
    session.act({"op": "place", "frame": 0, "point": 0, "x": 20, "y": 12})
    assert session.act({"op": "undo"})["points"][0]["x"] == 10
    session.act({"op": "names", "names": ["c"]})
    assert session.names == ["a", "b", "c"]
    session.act({"op": "undo"})
    assert session.names == ["a", "b"]
    assert session.act({"op": "undo"})["points"][0]["status"] == "none"
    assert json.loads((tmp_path / "l.json").read_text())["annotations"][0]["keypoints"] == [0.0, 0.0, 0] * 2


def test_a_label_studio_file_opens_for_correction(patch_model, shifted, tmp_path):
    """Two categories (one per object), v = 1, extra fields, images named by their bare names."""
    out = tmp_path / "rec" / "export.json"
    export = {
        "info": {"year": 2026, "contributor": "Label Studio"},
        "images": [{"id": 0, "file_name": "f0.png", "width": 128, "height": 96},
                   {"id": 1, "file_name": "f1.png", "width": 128, "height": 96}],
        "categories": [{"id": 0, "name": "mug", "keypoints": ["handle", "rim"]},
                       {"id": 1, "name": "box", "keypoints": ["corner"]}],
        "annotations": [
            {"id": 7, "image_id": 0, "category_id": 0, "keypoints": [30.5, 20.5, 2, 50.5, 41.5, 1], "extra": "kept"},
            {"id": 8, "image_id": 0, "category_id": 1, "keypoints": [75.5, 60.5, 2]},
        ],
    }
    out.write_text(json.dumps(export))
    session = open_session(patch_model, shifted, out, 8, data=read_labels(out), log=lambda *_: None)
    assert session.names == ["mug/handle", "mug/rim", "box/corner"]
    assert [p.name for p in session.frames] == ["f0.png", "f1.png"]
    state = session.act({"op": "goto", "frame": 1})
    assert [p["status"] for p in state["points"]] == ["proposed", "none", "proposed"]  # rim was occluded (v = 1)
    session.act({"op": "accept", "frame": 1})
    saved = json.loads(out.read_text())
    assert saved["info"]["contributor"] == "Label Studio" and saved["info"]["pixel_origin"] == "corner"
    first = {a["id"]: a for a in saved["annotations"]}
    assert first[7]["extra"] == "kept" and first[7]["keypoints"][5] == 0  # v = 1 written as 0
    ds = load_dataset("coco", out)
    assert {p.object_id for p in ds.pairs} == {"0", "1"} and len(ds.pairs) == 4


def test_corrupt_or_foreign_labels_files_are_refused(tmp_path):
    bad = tmp_path / "bad.json"
    for text, message in [("{", "malformed JSON"), ("[]", "expected a JSON object"),
                          ('{"images": [], "annotations": []}', "missing list 'categories'"),
                          ('{"images": [{"id": 1, "file_name": "a.png"}], "annotations": [{"image_id": 1, "category_id": 1, '
                           '"keypoints": [1, 2]}], "categories": [{"id": 1, "keypoints": ["a"]}]}', "keypoints")]:
        bad.write_text(text)
        with pytest.raises(ValueError, match=message):
            read_labels(bad)
    assert read_labels(tmp_path / "new.json") is None


# -- HTTP --------------------------------------------------------------------------------------
def request(port, method, path, body=None, headers=None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request(method, path, body=body, headers=headers or {})
    resp = conn.getresponse()
    data = resp.read()
    conn.close()
    return resp.status, data


def test_http_actions_and_the_rules_of_the_viewer_server(patch_model, shifted, tmp_path):
    session = AnnotationSession(patch_model, shifted[:2], tmp_path / "l.json", names=["a"])
    srv = make_server(session, port=0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    port = srv.server_address[1]
    try:
        assert b"cyclecorr annotate" in request(port, "GET", "/")[1]
        assert request(port, "GET", "/image/1.png")[1][:4] == b"\x89PNG"
        assert request(port, "GET", "/image/-1.png")[0] == 404
        action = json.dumps({"op": "place", "frame": 0, "point": 0, "x": 30, "y": 20})
        status, body = request(port, "POST", "/action", action, {"Content-Type": "application/json"})
        assert status == 200 and json.loads(body)["points"][0]["status"] == "labelled"
        assert json.loads(request(port, "GET", "/state")[1])["progress"] == "frame 1 of 2, 1 of 2 points"
        # a cross-site form (text/plain), a foreign page, a foreign Host: refused, nothing changed
        assert request(port, "POST", "/action", action, {"Content-Type": "text/plain"})[0] == 403
        assert request(port, "POST", "/action", action, {"Content-Type": "application/json",
                                                         "Origin": "http://evil.example"})[0] == 403
        assert request(port, "GET", "/state", headers={"Host": "evil.example"})[0] == 403
        assert request(port, "POST", "/action", json.dumps({"op": "fly"}), {"Content-Type": "application/json"})[0] == 400
        assert len(session.history) == 1
    finally:
        srv.shutdown()
        srv.server_close()


# -- the command's error lines -------------------------------------------------------------------
def test_bad_input_is_one_line_naming_the_option(shifted, tmp_path, capsys):
    rec = str(shifted[0].parent)
    (tmp_path / "afile").write_text("")
    corrupt = tmp_path / "corrupt.json"
    corrupt.write_text("{not json")
    cases = [
        ([str(tmp_path / "nowhere"), "--out", str(tmp_path / "l.json")], "IMAGES"),
        ([rec, "--out", str(tmp_path / "l.json")], "fewer than --frames 8"),
        ([rec, "--out", str(tmp_path / "l.json"), "--names", "a,,b"], "--names"),
        ([rec, "--out", str(tmp_path / "afile" / "l.json")], "labels file (--out)"),
        ([rec, "--out", str(tmp_path / "l.txt")], "--out"),
        ([rec, "--out", str(corrupt)], "malformed JSON"),
        ([rec, "--out", str(tmp_path / "l.json"), "--frames", "nofile"], "--frames"),
        ([rec, "--out", str(tmp_path / "l.json"), "--port", "70000"], "port 70000"),
    ]
    for args, needle in cases:
        assert main(["annotate", *args, "--model", str(tmp_path / "missing.safetensors")]) == 1, args
        err = capsys.readouterr().err
        assert err.startswith("cyclecorr annotate: error: ") and err.count("\n") == 1, err
        assert needle in err, err


def test_grasp_reads_the_labels_as_axes(patch_model, shifted, tmp_path):
    from cyclecorr.data.images import load_image
    from cyclecorr.grasp import predict_grasps, read_reference

    out = tmp_path / "grasp.json"
    session = AnnotationSession(patch_model, shifted[:2], out, names=["left", "right"])
    session.act({"op": "place", "frame": 0, "point": 0, "x": 30.0, "y": 20.0})
    session.act({"op": "place", "frame": 0, "point": 1, "x": 70.0, "y": 50.0})
    image, objects = read_reference(out)
    assert image.resolve() == shifted[0].resolve()
    assert objects == [{"name": "left-right", "points": [[30.0, 20.0], [70.0, 50.0]]}]
    grasp = predict_grasps(patch_model, load_image(image), objects, load_image(shifted[1]))[0]
    assert np.allclose(grasp.center, [50.0 + SHIFT[0], 35.0 + SHIFT[1]], atol=1.0)
    with pytest.raises(ValueError, match="no image 'f9.png'"):
        read_reference(out, "f9.png")


def test_frames_named_in_a_text_file(patch_model, shifted, tmp_path):
    from cyclecorr.commands.annotate import frames_option

    listing = tmp_path / "frames.txt"
    listing.write_text(f"# the frames to label\nf2.png\n{shifted[0]}\n")
    names = frames_option(str(listing))
    assert names == ["f2.png", str(shifted[0])] and frames_option("5") == 5
    session = open_session(patch_model, shifted, tmp_path / "l.json", names, ["a"], log=lambda *_: None)
    assert [p.name for p in session.frames] == ["f0.png", "f2.png"]  # recording order
    for bad, message in [("0", "at least 1"), (str(tmp_path / "none.txt"), "neither a number")]:
        with pytest.raises(ValueError, match=message):
            frames_option(bad)
    with pytest.raises(ValueError, match="'f9.png' is not one of the images"):
        open_session(patch_model, shifted, tmp_path / "l2.json", ["f9.png"], ["a"], log=lambda *_: None)


def test_a_cvat_export_opens_for_correction(patch_model, tmp_path):
    """CVAT "COCO Keypoints 1.0": annotations/person_keypoints_default.json beside images/default/,
    a track id in the attributes; IMAGES is the export's image folder."""
    root = tmp_path / "cvat"
    (root / "images" / "default").mkdir(parents=True)
    (root / "annotations").mkdir()
    a = texture()
    frames = [root / "images" / "default" / f"frame_{i:06d}.png" for i in range(2)]
    Image.fromarray(a).save(frames[0])
    Image.fromarray(np.roll(a, (SHIFT[1], SHIFT[0]), axis=(0, 1))).save(frames[1])
    export = {
        "licenses": [{"name": "", "id": 0, "url": ""}], "info": {"contributor": "", "version": ""},
        "categories": [{"id": 1, "name": "mug", "supercategory": "", "keypoints": ["handle", "rim"], "skeleton": [[1, 2]]}],
        "images": [{"id": i + 1, "width": 128, "height": 96, "file_name": f.name, "license": 0} for i, f in enumerate(frames)],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "segmentation": [], "area": 0.0, "bbox": [0, 0, 1, 1],
                         "iscrowd": 0, "attributes": {"occluded": False, "track_id": 0, "keyframe": True},
                         "keypoints": [30.5, 20.5, 2, 50.8, 41.2, 2], "num_keypoints": 2}],
    }
    out = root / "annotations" / "person_keypoints_default.json"
    out.write_text(json.dumps(export))
    session = open_session(patch_model, frames, out, 8, data=read_labels(out), log=lambda *_: None)
    assert session.frames == frames and session.names == ["handle", "rim"]
    session.act({"op": "accept", "frame": 1})
    saved = json.loads(out.read_text())
    assert saved["licenses"] == export["licenses"] and [e["file_name"] for e in saved["images"]] == [f.name for f in frames]
    second = next(a for a in saved["annotations"] if a["image_id"] == 2)
    assert np.allclose(second["keypoints"], [30.5 + 16, 20.5 + 8, 2, 50.8 + 16, 41.2 + 8, 2], atol=1.0)
    ds = load_dataset("coco", root)  # the export's folder, as evaluate takes it
    assert [p.object_id for p in ds.pairs] == ["1/track_id=0"] * 2  # one track: the same object, both ways
