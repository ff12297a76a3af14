"""Headless Chromium (Debian's `chromium` via playwright) for viewer screenshots and tests.

`playwright install` cannot download browsers here, so the system Chromium is used with
software GL (SwiftShader).
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHROMIUM_PATHS = ("/usr/bin/chromium", "/usr/bin/chromium-browser")
CHROMIUM_ARGS = (
    "--no-sandbox",
    "--use-gl=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)


def chromium_path() -> str | None:
    """The system Chromium binary, or None if it is not installed."""
    for p in CHROMIUM_PATHS:
        if Path(p).exists():
            return p
    return shutil.which("chromium")


@dataclass
class PageLog:
    """What went wrong on a page: uncaught errors and failed or non-local requests."""

    page_errors: list[str] = field(default_factory=list)
    failed_requests: list[str] = field(default_factory=list)
    remote_requests: list[str] = field(default_factory=list)


@contextmanager
def headless_page(width: int = 1280, height: int = 800) -> Iterator[tuple[Any, PageLog]]:
    """A playwright page in headless Chromium, with a log of page errors and network requests."""
    from playwright.sync_api import sync_playwright

    exe = chromium_path()
    if exe is None:
        raise RuntimeError("no system Chromium: install it with `apt-get install -y chromium`")
    log = PageLog()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, args=list(CHROMIUM_ARGS), headless=True)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.on("pageerror", lambda exc: log.page_errors.append(str(exc)))
            page.on("requestfailed", lambda req: log.failed_requests.append(req.url))

            def on_request(req: Any) -> None:
                if not req.url.startswith(("file:", "data:", "blob:", "about:")):
                    log.remote_requests.append(req.url)

            page.on("request", on_request)
            yield page, log
        finally:
            browser.close()


def wait_for_client(server: Any, timeout_s: float = 60.0) -> bool:
    """Block until a client is connected to the viser `server` (True) or `timeout_s` passes."""
    connected = threading.Event()
    server.on_client_connect(lambda _client: connected.set())
    if server.get_clients():
        return True
    return connected.wait(timeout_s)


def screenshot_app(
    app: Any, out: Path | str, settle_s: float = 6.0, width: int = 1400, height: int = 1000
) -> Path:
    """Open `app`'s server in headless Chromium, wait for the client, save a PNG screenshot to `out`."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    url = f"http://127.0.0.1:{app.server.get_port()}/"
    with headless_page(width, height) as (page, _log):
        page.goto(url)
        if not wait_for_client(app.server):
            raise TimeoutError(f"no viser client connected to {url}")
        page.get_by_text("Step", exact=True).first.wait_for(timeout=60_000)
        time.sleep(settle_s)  # software GL: let the meshes upload and a few frames render
        for button in page.locator(".mantine-Notification-closeButton").all():
            button.click()  # the "software WebGL" notice would cover the scene
        time.sleep(0.5)
        page.screenshot(path=str(out))
    return out
