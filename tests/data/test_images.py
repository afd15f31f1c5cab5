"""Loading every kind of image file, listing folders and list files, resizing with a known map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cyclecorr.data.images import (
    ImageReadError,
    find_images,
    load_image,
    load_mask,
    plan_resize,
    read_raw,
    resize_and_crop,
    to_tensor,
)


@pytest.fixture(scope="module")
def rgb() -> np.ndarray:
    from skimage import data as skdata

    return np.ascontiguousarray(skdata.chelsea()[::4, ::4])  # (75, 113, 3) real photo


def test_rgb_png_and_jpeg_roundtrip(tmp_path, rgb):
    Image.fromarray(rgb).save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == rgb.shape and np.array_equal(out, rgb)
    Image.fromarray(rgb).save(tmp_path / "a.JPG", quality=95)
    assert np.abs(load_image(tmp_path / "a.JPG").astype(int) - rgb).mean() < 4
    for ext in ("bmp", "tif", "webp"):
        Image.fromarray(rgb).save(tmp_path / f"a.{ext}", **({"lossless": True} if ext == "webp" else {}))
        assert np.array_equal(load_image(tmp_path / f"a.{ext}"), rgb), ext


def test_grayscale_and_binary(tmp_path, rgb):
    gray = rgb[..., 0]
    Image.fromarray(gray).save(tmp_path / "g.png")
    out = load_image(tmp_path / "g.png")
    assert out.shape == (*gray.shape, 3) and all(np.array_equal(out[..., c], gray) for c in range(3))
    Image.fromarray(gray > 128).save(tmp_path / "b.png")  # mode "1"
    out = load_image(tmp_path / "b.png")
    assert set(np.unique(out)) <= {0, 255} and np.array_equal(out[..., 0] == 255, gray > 128)


def test_rgba_composited_on_black(tmp_path, rgb):
    alpha = np.zeros(rgb.shape[:2], np.uint8)
    alpha[:, : rgb.shape[1] // 2] = 255
    alpha[:10] = 128
    Image.fromarray(np.dstack([rgb, alpha])).save(tmp_path / "a.png")
    out = load_image(tmp_path / "a.png").astype(int)
    assert out.shape == rgb.shape
    assert np.array_equal(out[20:, : rgb.shape[1] // 2], rgb[20:, : rgb.shape[1] // 2])
    assert (out[20:, rgb.shape[1] // 2 :] == 0).all()
    assert np.abs(out[:10, :50] - rgb[:10, :50].astype(float) * 128 / 255).max() <= 1
    la = Image.fromarray(np.dstack([rgb[..., 0], alpha]), mode="LA")
    la.save(tmp_path / "la.png")
    assert (load_image(tmp_path / "la.png")[20:, -5:] == 0).all()


def test_palette_with_and_without_transparency(tmp_path, rgb):
    pal = Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE, colors=64)
    pal.save(tmp_path / "p.png")
    out = load_image(tmp_path / "p.png")
    assert np.array_equal(out, np.asarray(pal.convert("RGB")))
    assert np.abs(out.astype(int) - rgb).mean() < 10
    pal.info["transparency"] = 0  # index 0 transparent -> black
    pal.save(tmp_path / "pt.png", transparency=0)
    out = load_image(tmp_path / "pt.png")
    assert (out[np.asarray(pal) == 0] == 0).all()
    Image.fromarray(rgb).convert("P").save(tmp_path / "p.gif")  # not in the listed suffixes but loadable
    assert load_image(tmp_path / "p.gif").shape == rgb.shape


def test_16_bit_scaled_to_8_bit(tmp_path):
    ramp = (np.linspace(0, 65535, 64 * 80).reshape(64, 80)).astype(np.uint16)
    Image.fromarray(ramp).save(tmp_path / "d.png")
    Image.fromarray(ramp).save(tmp_path / "d.tif")
    for name in ("d.png", "d.tif"):
        out = load_image(tmp_path / name)
        assert out.shape == (64, 80, 3) and out.dtype == np.uint8
        assert out[0, 0, 0] == 0 and out[-1, -1, 0] == 255
        assert np.abs(out[..., 0].astype(float) - ramp / 257.0).max() <= 0.5 + 1e-9


def test_cmyk_jpeg(tmp_path, rgb):
    Image.fromarray(rgb).convert("CMYK").save(tmp_path / "c.jpg", quality=95)
    out = load_image(tmp_path / "c.jpg")
    assert out.shape == rgb.shape and np.abs(out.astype(int) - rgb).mean() < 8


def test_exif_orientation_applied(tmp_path, rgb):
    img = Image.fromarray(rgb)
    exif = img.getexif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    img.save(tmp_path / "r.jpg", exif=exif, quality=95)
    out = load_image(tmp_path / "r.jpg")
    assert out.shape == (rgb.shape[1], rgb.shape[0], 3)
    expected = np.rot90(rgb, k=-1)
    assert np.abs(out.astype(int) - expected).mean() < 4


def test_corrupt_truncated_and_missing_files(tmp_path, rgb):
    (tmp_path / "junk.jpg").write_bytes(b"this is not an image at all" * 10)
    Image.fromarray(rgb).save(tmp_path / "full.png")
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    Image.fromarray(rgb).save(tmp_path / "full.jpg")
    data = (tmp_path / "full.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 3])
    (tmp_path / "empty.png").write_bytes(b"")
    for name in ("junk.jpg", "cut.png", "cut.jpg", "empty.png", "missing.png"):
        with pytest.raises(ImageReadError) as info:
            load_image(tmp_path / name)
        assert name in str(info.value) and isinstance(info.value, ValueError)
        assert info.value.path == tmp_path / name


def test_find_images_folder(tmp_path, rgb):
    (tmp_path / "sub" / "deeper").mkdir(parents=True)
    (tmp_path / ".hidden").mkdir()
    for rel in ("b.png", "A.JPG", "sub/c.jpeg", "sub/deeper/d.TIFF", ".hidden/e.png", "sub/.f.png"):
        Image.fromarray(rgb).save(tmp_path / rel, format="PNG")
    (tmp_path / "notes.txt").write_text("hi")
    found = find_images(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in found] == ["A.JPG", "b.png", "sub/c.jpeg", "sub/deeper/d.TIFF"]
    assert find_images(tmp_path) == found  # deterministic


def test_find_images_list_file(tmp_path, rgb):
    (tmp_path / "imgs").mkdir()
    for name in ("x.png", "y.png"):
        Image.fromarray(rgb).save(tmp_path / "imgs" / name)
    listing = tmp_path / "list.txt"
    listing.write_text(f"# my images\nimgs/y.png\n\n  imgs/x.png   # second\n{tmp_path / 'imgs' / 'x.png'}\n")
    assert find_images(listing) == [tmp_path / "imgs/y.png", tmp_path / "imgs/x.png", tmp_path / "imgs/x.png"]
    listing.write_text("imgs/y.png\nimgs/nope.png\n")
    with pytest.raises(FileNotFoundError, match=r"list.txt:2: .*nope.png"):
        find_images(listing)
    listing.write_text("# nothing\n")
    with pytest.raises(ValueError, match="found 0 images"):
        find_images(listing)


def test_find_images_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        find_images(tmp_path / "nowhere")
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "readme.md").write_text("x")
    with pytest.raises(ValueError, match=r"found 0 images in .*e \(looked for \.jpg, \.jpeg, \.png"):
        find_images(tmp_path / "e")


def _coordinate_array(h: int, w: int) -> np.ndarray:
    ys, xs = np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")
    return np.dstack([xs, ys])


@pytest.mark.parametrize(
    "in_size,size,mode",
    [((300, 500), (240, 320), "crop"), ((100, 60), (240, 320), "crop"), ((480, 640), (120, 160), "random_crop"),
     ((200, 200), (60, 80), "stretch"), ((240, 320), (240, 320), "crop")],
)
def test_resize_matrix_matches_the_pixels(in_size, size, mode):
    """A resized coordinate image holds, at output pixel p, the original point M^-1 p."""
    coords = _coordinate_array(*in_size)
    out, m = resize_and_crop(coords, size, mode=mode, rng=np.random.default_rng(0), return_transform=True)
    assert out.shape == (*size, 2)
    grid = _coordinate_array(*size).reshape(-1, 2)
    inv = np.linalg.inv(m)
    back = grid @ inv[:2, :2].T + inv[:2, 2]
    held = out.reshape(-1, 2)
    # area averaging of a linear ramp is exact away from the border; keep 2 px away from it
    keep = (back[:, 0] > 2) & (back[:, 1] > 2) & (back[:, 0] < in_size[1] - 3) & (back[:, 1] < in_size[0] - 3)
    assert keep.mean() > 0.5
    # (cv2 area weights for non-integer factors are approximate: a few hundredths of a pixel)
    err = np.abs(held[keep] - back[keep])
    assert err.mean() < 0.06 and err.max() < 0.1, (err.mean(), err.max())
    assert abs((held[keep] - back[keep]).mean()) < 0.01  # no systematic (half-pixel) shift


def test_resize_keeps_aspect_and_upscales():
    plan = plan_resize((100, 50), (240, 320))
    assert plan.scaled_size == (640, 320) and plan.offset == (200, 0)
    plan = plan_resize((1000, 2000), (240, 320))
    assert plan.scaled_size == (240, 480) and plan.offset == (0, 80)
    offsets = {plan_resize((1000, 2000), (240, 320), "random_crop", np.random.default_rng(s)).offset for s in range(10)}
    assert len(offsets) > 3 and all(o[0] == 0 and 0 <= o[1] <= 160 for o in offsets)
    with pytest.raises(ValueError, match="resize mode"):
        plan_resize((10, 10), (5, 5), "pad")


def test_to_tensor_and_masks(tmp_path, rgb):
    t = to_tensor(rgb)
    assert t.shape == (3, *rgb.shape[:2]) and t.dtype.is_floating_point and 0.0 <= t.min() and t.max() <= 1.0
    assert abs(t[1, 5, 7].item() - rgb[5, 7, 1] / 255.0) < 1e-7
    assert to_tensor(rgb[..., 0]).shape == (1, *rgb.shape[:2])
    labels = np.zeros((20, 30), np.uint8)
    labels[5:10, 5:15] = 3
    Image.fromarray(labels, mode="L").convert("P").save(tmp_path / "m.png")  # palette index mask
    mask = load_mask(tmp_path / "m.png")
    assert mask.dtype == np.float32 and np.array_equal(mask > 0.5, labels > 0)
    Image.fromarray(labels * 80).save(tmp_path / "g.png")  # grey 240: foreground (> 127)
    np.testing.assert_array_equal(load_mask(tmp_path / "g.png"), (labels > 0).astype(np.float32))
    Image.fromarray(labels * 40).save(tmp_path / "dark.png")  # grey 120: background
    assert not load_mask(tmp_path / "dark.png").any()


def test_find_images_pattern_and_ppm(tmp_path, rgb):
    for name in ("frame-000000.color.jpg", "frame-000000.depth.png", "frame-000001.color.jpg"):
        Image.fromarray(rgb).save(tmp_path / name, format="PNG")
    Image.fromarray(rgb).save(tmp_path / "1.ppm")
    assert len(find_images(tmp_path)) == 4
    assert [p.name for p in find_images(tmp_path, pattern="*.color.jpg")] == [
        "frame-000000.color.jpg", "frame-000001.color.jpg"]
    assert np.array_equal(load_image(tmp_path / "1.ppm"), rgb)
    with pytest.raises(ValueError, match=r"matching '\*.nothing'"):
        find_images(tmp_path, pattern="*.nothing")


@pytest.mark.slow
def test_real_data_sets_load():
    from tests.conftest import shared_data

    hp = find_images(shared_data("hpatches"))
    assert len(hp) >= 13 and all(load_image(p).ndim == 3 for p in hp)
    frames = find_images(shared_data("sevenscenes"), pattern="*.color.jpg")
    assert len(frames) == 600 and load_image(frames[0]).shape == (480, 640, 3)


def test_image_read_error_pickles():
    import pickle

    err = pickle.loads(pickle.dumps(ImageReadError("/x/y.png", "truncated")))
    assert isinstance(err, ImageReadError) and err.path == Path("/x/y.png") and "y.png: truncated" in str(err)


def test_load_mask_accepts_zero_one_masks(tmp_path):
    import numpy as np
    from PIL import Image

    from cyclecorr.data.images import load_mask

    m = np.zeros((6, 8), np.uint8)
    m[2:4, 3:6] = 1
    Image.fromarray(m).save(tmp_path / "m01.png")
    Image.fromarray(m * 255).save(tmp_path / "m255.png")
    assert np.array_equal(load_mask(tmp_path / "m01.png"), m.astype(np.float32))
    assert np.array_equal(load_mask(tmp_path / "m255.png"), m.astype(np.float32))


def _mask_files(tmp_path):
    """The same mask ``m`` stored in the ways users store masks."""
    m = np.zeros((12, 16), bool)
    m[3:8, 4:12] = True
    files = {}
    rgba = np.zeros((12, 16, 4), np.uint8)
    rgba[..., :3] = 255  # white everywhere: only the alpha channel holds the mask
    rgba[..., 3] = m * 255
    files["rgba.png"] = Image.fromarray(rgba, "RGBA")
    files["grey.png"] = Image.fromarray(m.astype(np.uint8) * 255)
    files["zero_one.png"] = Image.fromarray(m.astype(np.uint8))
    files["palette.png"] = Image.fromarray(m.astype(np.uint8) * 3, "L").convert("P")
    files["gray16.png"] = Image.fromarray(m.astype(np.uint16) * 65535)
    files["gray16_8bit_values.png"] = Image.fromarray(m.astype(np.uint16) * 255)
    colour = np.zeros((12, 16, 3), np.uint8)
    colour[m] = 200
    files["colour.png"] = Image.fromarray(colour)
    opaque = np.dstack([colour, np.full((12, 16), 255, np.uint8)])
    files["opaque_rgba.png"] = Image.fromarray(opaque, "RGBA")  # constant alpha: ignored
    for name, img in files.items():
        img.save(tmp_path / name)
    return m, [tmp_path / name for name in files]


def test_prepare_and_train_read_masks_the_same_way(tmp_path):
    """One mask rule: ``prepare``'s user-mask reader (``foreground``) and training's (``data``)."""
    from cyclecorr.foreground import read_mask as prepare_read_mask
    from cyclecorr.foreground.masks import load_user_masks

    m, paths = _mask_files(tmp_path)
    for path in paths:
        train_mask = load_mask(path) > 0.5
        prepare_mask = prepare_read_mask(path)
        assert prepare_mask.dtype == bool, path.name
        assert np.array_equal(train_mask, m), path.name
        assert np.array_equal(prepare_mask, m), path.name
    images = tmp_path / "images"
    images.mkdir()
    Image.fromarray(np.zeros((12, 16, 3), np.uint8)).save(images / "rgba.jpg")
    assert np.array_equal(load_user_masks(tmp_path, [images / "rgba.jpg"])[0], m)


def test_image_read_error_is_value_and_os_error(tmp_path):
    from cyclecorr.eval.datasets import ImageReadError as EvalImageReadError

    assert EvalImageReadError is ImageReadError
    for kind in (ValueError, OSError):
        with pytest.raises(kind, match="nothing.png"):
            load_image(tmp_path / "nothing.png")


def test_resize_long_side(rgb):
    from cyclecorr.data.images import long_side_size, resize_long_side

    h, w = rgb.shape[:2]
    assert long_side_size((h, w), 2 * max(h, w)) == (2 * h, 2 * w)
    assert long_side_size((1000, 3), 10) == (10, 1)
    small = resize_long_side(rgb, max(h, w) // 2)
    assert max(small.shape[:2]) == max(h, w) // 2 and small.dtype == np.uint8
    assert resize_long_side(rgb, 4 * max(h, w), upscale=False) is rgb
    assert max(resize_long_side(rgb, 2 * max(h, w)).shape[:2]) == 2 * max(h, w)
    assert resize_long_side(rgb, None) is rgb and resize_long_side(rgb, max(h, w)) is rgb


def test_read_raw_keeps_stored_values_and_dtype(tmp_path):
    """8- and 16-bit label / depth images come back as stored: values, dtype, no scaling."""
    import cv2

    depth = np.arange(40 * 50, dtype=np.uint16).reshape(40, 50) * 29  # up to 57971: all 16 bits used
    depth[0, :3] = (0, 1, 65535)
    labels = (np.arange(40 * 50).reshape(40, 50) % 256).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "depth.png"), depth)
    Image.fromarray(labels).save(tmp_path / "labels.png")
    for name, stored in (("depth.png", depth), ("labels.png", labels)):
        raw = read_raw(tmp_path / name)
        assert raw.dtype == stored.dtype and raw.shape == stored.shape and np.array_equal(raw, stored), name
    # colour where any channel count is taken: file order (RGB), 16 bits kept
    rgb16 = np.random.default_rng(0).integers(0, 65536, (8, 9, 3)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "rgb16.png"), rgb16[..., ::-1])  # cv2 writes BGR
    raw = read_raw(tmp_path / "rgb16.png", channels=None)
    assert raw.dtype == np.uint16 and np.array_equal(raw, rgb16)


def test_read_raw_errors_name_the_file_and_problem(tmp_path, rgb):
    import cv2

    cv2.imwrite(str(tmp_path / "depth.png"), np.full((30, 40), 1234, np.uint16))
    data = (tmp_path / "depth.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "junk.png").write_bytes(b"not an image" * 20)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    cv2.imwrite(str(tmp_path / "float.tiff"), np.ones((4, 5), np.float32))
    cases = {
        "cut.png": "corrupt, truncated", "empty.png": "empty file", "junk.png": "not an image",
        "missing.png": "no such file", "rgb.png": "expected 1 channel, found 3", "float.tiff": "8- or 16-bit",
    }
    for name, problem in cases.items():
        with pytest.raises(ImageReadError, match=problem) as info:
            read_raw(tmp_path / name)
        assert info.value.path == tmp_path / name and name in str(info.value)
    assert np.array_equal(read_raw(tmp_path / "rgb.png", channels=3), rgb)  # file order: RGB
    with pytest.raises(ImageReadError, match="expected 4 channels, found 3"):
        read_raw(tmp_path / "rgb.png", channels=4)
