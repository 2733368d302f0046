"""A real headless Chromium for the page tests (Debian's /usr/bin/chromium driven by playwright; no browser
is downloaded), and a page opened in it with what went wrong while it loaded."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from tests.fixtures.lanes import lane

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu"]


@pytest.fixture(scope="module")
@lane("slow", "browser")
def browser():
    """One headless Chromium for the module (Debian's executable; playwright downloads nothing)."""
    playwright = pytest.importorskip("playwright.sync_api", reason="playwright is in the dev extra")
    if not os.path.exists(CHROMIUM):
        pytest.skip("no chromium executable (.ci/run installs Debian's chromium)")
    with playwright.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


class Opened:
    """A report opened in the browser (or in a context of it: pages of one context share local storage),
    with what went wrong while it loaded."""

    def __init__(self, browser, path: Path, width: int = 1400, height: int = 1000) -> None:
        if hasattr(browser, "new_context"):  # a browser: the page gets a context of its own
            self.page = browser.new_page(viewport={"width": width, "height": height})
        else:  # a context: its viewport
            self.page = browser.new_page()
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        self.page.on("console", lambda m: self.errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.goto(path.resolve().as_uri())
        self.wait_ready()

    def wait_ready(self) -> None:
        self.page.wait_for_selector("html[data-report-ready='1']", timeout=10_000)

    def texts(self, selector: str) -> list[str]:
        return self.page.eval_on_selector_all(selector, "els => els.map(e => e.textContent)")

    def visible_keys(self, gallery: str) -> list[str]:
        return self.page.eval_on_selector_all(
            f"#{gallery} .card", "els => els.filter(e => e.offsetParent !== null).map(e => e.dataset.key)")

    def close(self) -> None:
        self.page.close()
