"""Debian's chromium driven by Playwright, for the tests and benches that open a page as a
user would. Headless, no sandbox (root), no GPU, and none of the background networking
that a closed network refuses; Playwright gives every launch a fresh, empty profile."""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path

FLAGS = ("--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync")
CANDIDATES = ("chromium", "chromium-browser", "google-chrome")


def chromium_path() -> str | None:
    """``$TRACKSTIFF_CHROMIUM``, else the first chromium on PATH (``make test`` installs
    Debian's ``chromium`` when it is missing)."""
    env = os.environ.get("TRACKSTIFF_CHROMIUM")
    if env:
        return env
    return next((p for p in map(shutil.which, CANDIDATES) if p), None)


@contextmanager
def browser():
    """A Playwright ``Browser`` on Debian's chromium, closed after the block."""
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    if exe is None:
        raise RuntimeError("no chromium found: `make test` installs it (apt-get install "
                           "chromium), or set TRACKSTIFF_CHROMIUM")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, headless=True, args=list(FLAGS))
        try:
            yield b
        finally:
            b.close()


def open_offline(b, path: Path, viewport: tuple[int, int] = (1400, 1000)):
    """A page on ``path`` (file://) that refuses every request leaving the file, with the
    console errors, page errors and refused requests it met: ``(page, problems)``."""
    page = b.new_page(viewport={"width": viewport[0], "height": viewport[1]})
    problems: dict[str, list[str]] = {"console": [], "pageerror": [], "network": []}
    page.on("console", lambda m: problems["console"].append(m.text) if m.type == "error"
            else None)
    page.on("pageerror", lambda e: problems["pageerror"].append(str(e)))

    def route(r):
        url = r.request.url
        if url.startswith(("file:", "data:", "blob:")):
            r.continue_()
        else:
            problems["network"].append(url)
            r.abort()

    page.route("**/*", route)
    return page, problems


def two_frames(page) -> None:
    """Wait until the browser has painted twice (what a change of data shows up after)."""
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => "
                  "requestAnimationFrame(r)))")
