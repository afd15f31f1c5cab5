"""Headless Chromium for the browser tests of the viewer and the annotation page."""

from __future__ import annotations

import contextlib
import shutil

import pytest


@pytest.fixture(scope="session")
def chromium(tmp_path_factory):
    """``start(window="W,H")``: a new headless Chromium driver with its own profile; every one is
    quit at the end of the session (one quit early by its test is fine). Skips without Chromium."""
    binary, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if not (binary and driver):
        pytest.skip("chromium and chromedriver are not installed (.ci/run installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    started = []

    def start(window: str):
        opts = webdriver.ChromeOptions()
        opts.binary_location = binary
        for flag in ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                     "--disable-background-networking", "--disable-component-update", "--disable-sync",
                     f"--user-data-dir={tmp_path_factory.mktemp('profile')}", f"--window-size={window}"]:
            opts.add_argument(flag)
        browser = webdriver.Chrome(service=Service(driver), options=opts)
        started.append(browser)
        return browser

    yield start
    for browser in started:
        with contextlib.suppress(Exception):  # already quit by its test
            browser.quit()
