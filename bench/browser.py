"""Headless Chromium for `bench console` and the console's browser tests, driven by Playwright.

Debian's /usr/bin/chromium is used (never `playwright install`): `make test` installs it with apt-get
when it runs as root; elsewhere the browser tier skips with a line saying how to enable it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
HOW_TO_ENABLE = ("the browser tier needs Debian's chromium and the playwright pip package: as root "
                 "`apt-get install -y chromium` (make test does it), then `.venv/bin/pip install -e '.[dev]'`")


def chromium_path() -> str | None:
    """The Chromium binary to drive (UAVC_CHROMIUM overrides), or None when there is none."""
    for candidate in (os.environ.get("UAVC_CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium")):
        if candidate and Path(candidate).exists():
            return candidate
    return None


def missing() -> str | None:
    """Why the browser tier cannot run here, or None."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return f"playwright is not installed; {HOW_TO_ENABLE}"
    if chromium_path() is None:
        return f"no chromium at /usr/bin/chromium; {HOW_TO_ENABLE}"
    return None


@contextlib.contextmanager
def chromium() -> Iterator[object]:
    """A fresh headless Chromium (its own user-data-dir, removed afterwards) as a Playwright BrowserContext."""
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="uavc-chromium-") as profile, sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            profile, executable_path=chromium_path(), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 800})
        try:
            yield context
        finally:
            context.close()
