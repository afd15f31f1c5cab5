"""``cyclecorr annotate`` in a real browser (headless Chromium through selenium): a whole session.

Frame 1: four named points clicked. Frame 2 (frame 1 moved 8 pixels right): the proposals are
shown; one is dragged 30 pixels off, one marked not visible, a second one hidden by mistake and
undone, the rest accepted. The page is reloaded and shows the same state; the saved file passes
the COCO reader, and the project's evaluation gives the PCK the session implies on this fixed model.

``CYCLECORR_DOC_SCREENSHOTS=docs/`` also writes the pictures of docs/annotate.md there.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from cyclecorr.api import DescriptorModel
from cyclecorr.eval import create_method, evaluate, load_dataset
from cyclecorr.models import create_model, save_model
from cyclecorr.viz.annotate import open_session
from cyclecorr.viz.viewer import make_server

CLICKS = [(40.0, 30.0), (50.0, 62.0), (80.0, 40.0), (100.0, 70.0)]  # pixels of the 128 x 96 frame 1
NAMES = ["eye", "badge", "flag", "glove"]
DRAG = 30  # pixels of the image the second point is dragged by (right)


def photo(name, size=(96, 128)):
    from skimage import data

    return np.asarray(Image.fromarray(getattr(data, name)()).resize((size[1], size[0])))


@pytest.fixture(scope="module")
def browser(chromium):
    b = chromium("1000,560")
    yield b
    b.quit()


def shot(browser, name: str) -> None:
    """A small PNG of the page in $CYCLECORR_DOC_SCREENSHOTS (nothing when unset)."""
    folder = os.environ.get("CYCLECORR_DOC_SCREENSHOTS")
    if not folder:
        return
    path = Path(folder) / f"annotate_{name}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    browser.save_screenshot(str(path))
    image = Image.open(path).convert("RGB")
    image = image.resize((image.width * 3 // 4, image.height * 3 // 4), Image.LANCZOS)
    image.quantize(colors=128).save(path, optimize=True)


def test_a_whole_session_in_headless_chromium(browser, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    torch.manual_seed(0)
    model_path = save_model(create_model("efficientnet_lite0", pretrained=True), tmp_path / "model.safetensors")
    model = DescriptorModel.load(model_path)
    rec = tmp_path / "recording"
    rec.mkdir()
    img = photo("astronaut")
    Image.fromarray(img).save(rec / "frame-000.png")
    Image.fromarray(np.roll(img, 8, axis=1)).save(rec / "frame-001.png")
    out = tmp_path / "labels.json"
    session = open_session(model, sorted(rec.glob("*.png")), out, 2, NAMES, log=lambda *_: None)
    srv = make_server(session, port=0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{srv.server_address[1]}/"
    wait = WebDriverWait(browser, 60)

    def settled():
        wait.until(lambda b: b.execute_script(
            "const i = document.getElementById('frame'); return document.body.dataset.ready === '1' && i.complete "
            "&& i.naturalWidth > 0 && !document.body.dataset.busy"))

    def act(do):
        browser.execute_script("document.body.dataset.ready = '0'")
        do()
        settled()

    def key(k):
        act(lambda: ActionChains(browser).send_keys(k).perform())

    def statuses():
        return [browser.find_element(By.ID, f"item{j}").get_attribute("class").split()[0] for j in range(4)]

    try:
        browser.get(url)
        settled()
        frame = browser.find_element(By.ID, "frame")
        w, h = frame.size["width"], frame.size["height"]
        s = w / 128
        assert "frame 1 of 2, 0 of 8 points" in browser.find_element(By.ID, "progress").text
        assert "A" in browser.find_element(By.ID, "keys").text  # the keys are on the page
        for x, y in CLICKS:  # offsets are from the element's centre
            act(lambda x=x, y=y: ActionChains(browser).move_to_element_with_offset(
                frame, round((x + 0.5) * s - w / 2), round((y + 0.5) * s - h / 2)).click().perform())
        assert statuses() == ["labelled"] * 4
        shot(browser, "frame1")
        key("a")  # nothing to accept on frame 1: opens frame 2
        assert "frame 2 of 2, 4 of 8 points" in browser.find_element(By.ID, "progress").text
        assert statuses() == ["proposed"] * 4
        assert "score" in browser.find_element(By.ID, "item0").text
        shot(browser, "proposals")
        mark = browser.find_element(By.ID, "mark1")
        act(lambda: ActionChains(browser).click_and_hold(mark).move_by_offset(round(DRAG * s / 2), 0)
            .move_by_offset(round(DRAG * s / 2), 0).release().perform())
        assert statuses()[1] == "labelled"
        key("3")
        key("h")  # flag: not visible
        key("4")
        key("h")  # glove hidden by mistake ...
        assert statuses() == ["proposed", "labelled", "hidden", "hidden"]
        key("u")  # ... and undone
        assert statuses() == ["proposed", "labelled", "hidden", "proposed"]
        shot(browser, "corrected")
        key(Keys.ENTER)  # accept the rest
        assert statuses() == ["labelled", "labelled", "hidden", "labelled"]
        browser.refresh()  # a reload shows the same state: it lives in the session and the file
        settled()
        assert "frame 2 of 2, 8 of 8 points" in browser.find_element(By.ID, "progress").text
        assert statuses() == ["labelled", "labelled", "hidden", "labelled"]
    finally:
        srv.shutdown()
        srv.server_close()

    saved = json.loads(out.read_text())
    kps = np.asarray(saved["annotations"][1]["keypoints"], dtype=float).reshape(4, 3)
    assert list(kps[:, 2]) == [2, 2, 0, 2]
    assert abs(kps[1, 0] - 0.5 - (CLICKS[1][0] + 8 + DRAG)) <= 5  # the dragged point (from its proposal), corner origin
    # the saved file passes the project's COCO reader ...
    dataset = load_dataset("coco", out)
    assert len(dataset.pairs) == 2 and not dataset.skipped.counts
    assert [len(p.points_source) for p in dataset.pairs] == [3, 3]  # eye, badge, glove; the flag is hidden
    # ... and the evaluation finds eye and glove but not the badge, dragged 30 px off: PCK@10 = 2 / 3
    result = evaluate(create_method(model_path), dataset, progress=False)
    errors = np.concatenate(result.errors)
    assert np.mean(errors <= 10) == pytest.approx(2 / 3)
    assert result.metrics["keypoints"]["pck@10"]["mean"] == pytest.approx(2 / 3)
