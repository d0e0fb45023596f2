"""/docs and /redoc render in headless Chromium with every request outside the service refused: the
pages need nothing from a CDN. A real uvicorn serves the app (lifespan off: the docs pages need no
fleet) on a free port. Without chromium or playwright the module skips and says how to enable it."""

from __future__ import annotations

import socket
import threading
import time
from urllib.parse import urlparse

import pytest

from bench import browser

if browser.missing():
    pytest.skip(browser.missing(), allow_module_level=True)

import uvicorn  # noqa: E402

from api.app import create_app  # noqa: E402
from api.service import ServiceSettings  # noqa: E402

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def docs_url(tmp_path_factory):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = create_app(ServiceSettings(db_url=f"sqlite:///{tmp_path_factory.mktemp('docs') / 'docs.db'}"))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, lifespan="off", log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=30)


def _render(base: str, path: str, *selectors: str) -> tuple[list[int], list[str]]:
    """How many of each selector's elements the page shows once the first appears, and every request
    that tried to leave the service (refused)."""
    outside: list[str] = []
    with browser.chromium() as context:
        def route(r):
            if urlparse(r.request.url).netloc == urlparse(base).netloc:
                r.continue_()
            else:
                outside.append(r.request.url)
                r.abort()

        context.route("**/*", route)
        page = context.new_page()
        page.goto(base + path)
        page.wait_for_selector(selectors[0], timeout=60_000)
        return [page.locator(s).count() for s in selectors], outside


def test_swagger_ui_renders_every_operation_and_its_authorize_button_offline(docs_url):
    (operations, authorize), outside = _render(docs_url, "/docs", ".opblock", "button.authorize")
    assert operations >= 20 and authorize == 1 and outside == []


def test_redoc_renders_offline(docs_url):
    (operations,), outside = _render(docs_url, "/redoc", "[data-section-id^='operation']")
    # The bundle's "API docs by Redocly" footer asks for its logo from Redocly's CDN; refused, the
    # image removes itself (its onError) and nothing else is asked for.
    assert operations >= 20 and outside in ([], ["https://cdn.redoc.ly/redoc/logo-mini.svg"])
