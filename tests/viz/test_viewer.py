"""The web viewer: its query, its HTTP routes, and a real click in headless Chromium."""

import json
import threading
import urllib.request

import numpy as np
import pytest
import torch
from PIL import Image

from cyclecorr.api import DescriptorModel
from cyclecorr.models import create_model
from cyclecorr.viz.viewer import ViewerState, make_server


def photo(name, size=(96, 128)):
    from skimage import data

    return np.asarray(Image.fromarray(getattr(data, name)()).resize((size[1], size[0])))


@pytest.fixture(scope="module")
def server():
    torch.manual_seed(0)
    model = DescriptorModel(create_model("efficientnet_lite0", pretrained=True))
    img = photo("astronaut")
    state = ViewerState(model, [img, np.roll(img, 8, axis=1), photo("coffee")])
    srv = make_server(state, port=0)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield state, f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def test_match_follows_the_shift(server):
    state, _ = server
    res = state.match(0, 40.0, 30.0)
    by_index = {t["index"]: t for t in res["targets"]}
    assert set(by_index) == {1, 2}
    assert np.allclose(by_index[1]["best"], [48.0, 30.0], atol=1.5)
    assert by_index[1]["variance"] < by_index[2]["variance"]
    with pytest.raises(ValueError, match="outside"):
        state.match(0, 500.0, 1.0)


def test_http_routes(server):
    _, url = server
    page = urllib.request.urlopen(url + "/").read().decode()
    assert "cyclecorr viewer" in page
    png = urllib.request.urlopen(url + "/image/1.png").read()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(urllib.request.urlopen(url + "/match?src=0&x=40&y=30").read())
    assert len(data["targets"]) == 2 and data["targets"][0]["heatmap"].startswith("data:image/png;base64,")
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(url + "/match?src=9&x=1&y=1")
    assert err.value.code == 400
    with pytest.raises(ValueError, match="localhost"):
        make_server(server[0], host="0.0.0.0")


def test_click_in_headless_chromium(server, chromium, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    _, url = server
    browser = chromium("1200,800")
    try:
        browser.get(url + "/")
        img = WebDriverWait(browser, 30).until(lambda b: b.find_element(By.ID, "img0"))
        WebDriverWait(browser, 30).until(lambda b: b.execute_script("return document.getElementById('img0').complete && document.getElementById('img0').naturalWidth > 0"))
        # Click at image pixel ~(40, 30): offsets are from the element's centre.
        w, h = img.size["width"], img.size["height"]
        ActionChains(browser).move_to_element_with_offset(img, int(40 * w / 128 - w / 2), int(30 * h / 96 - h / 2)).click().perform()
        WebDriverWait(browser, 60).until(lambda b: b.execute_script("return document.body.dataset.ready === '1'"))
        assert len(browser.find_elements(By.CSS_SELECTOR, "img.heat")) == 2
        caption = browser.find_element(By.ID, "cap1").text
        assert caption.startswith("image 1: best (")
        best_x = float(caption.split("(")[1].split(",")[0])
        assert abs(best_x - 48) <= 4  # the shifted copy: 8 px to the right
        shot = tmp_path / "viewer.png"
        browser.save_screenshot(str(shot))
        pixels = np.asarray(Image.open(shot).convert("L"))
        assert pixels.std() > 20  # not a blank page
    finally:
        browser.quit()


def _get(url: str, path: str, host: str | None) -> tuple[int, bytes]:
    import http.client
    from urllib.parse import urlparse

    u = urlparse(url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
    conn.putrequest("GET", path, skip_host=True)
    if host is not None:
        conn.putheader("Host", host)
    conn.endheaders()
    resp = conn.getresponse()
    body = resp.read()
    conn.close()
    return resp.status, body


def test_foreign_host_headers_are_refused(server):
    _, url = server
    port = url.rsplit(":", 1)[1]
    for host in ("localhost", f"localhost:{port}", f"127.0.0.1:{port}", "[::1]", f"[::1]:{port}", "LOCALHOST"):
        assert _get(url, "/", host)[0] == 200, host
    for host in ("evil.example", f"evil.example:{port}", "127.0.0.1.evil.example", "localhost.evil", "", None):
        assert _get(url, "/image/0.png", host)[0] == 403, host


def test_negative_and_unknown_image_indices_are_404(server):
    _, url = server
    for path in ("/image/-1.png", "/image/3.png", "/image/x.png", "/image/.png"):
        assert _get(url, path, "127.0.0.1")[0] == 404, path


def test_port_in_use_or_out_of_range_is_one_clear_error(server, capsys):
    import socket

    from cyclecorr.cli import main
    from cyclecorr.viz.viewer import check_port

    state, url = server
    busy = int(url.rsplit(":", 1)[1])
    with pytest.raises(ValueError, match=f"port {busy} on 127.0.0.1 is already in use"):
        make_server(state, port=busy)
    with pytest.raises(ValueError, match="already in use"):
        check_port(busy)
    for port in (-1, 70000):
        with pytest.raises(ValueError, match="out of range"):
            check_port(port)
    with socket.socket() as s:  # a free port stays usable after the check
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    check_port(free)
    assert main(["view", "--model", "missing.safetensors", "a.png", "b.png", "--port", "70000"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("cyclecorr view: error: port 70000 is out of range") and err.count("\n") == 1


@pytest.mark.parametrize("query, message", [("src=0&y=3", "missing parameter 'x'"), ("src=0&x=abc&y=3", "'x' must be a number"),
                                            ("src=0&x=nan&y=3", "'x' must be finite"), ("x=1&y=1", "missing parameter 'src'"),
                                            ("src=1.5&x=1&y=1", "'src' must be an integer")])
def test_match_with_a_missing_or_bad_parameter_says_which(server, query, message):
    _, url = server
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(url + "/match?" + query)
    assert err.value.code == 400 and message in json.loads(err.value.read())["error"]


@pytest.mark.parametrize("side", ["3", "-5"])
def test_view_max_side_below_one_cell_names_the_flag(tmp_path, capsys, side):
    from cyclecorr.cli import main

    image = tmp_path / "a.png"
    Image.fromarray(photo("astronaut")).save(image)
    assert main(["view", "--model", str(tmp_path / "missing.safetensors"), str(image), "--max-side", side]) == 1
    assert "--max-side must be at least 8" in capsys.readouterr().err
