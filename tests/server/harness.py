"""Run the real server (FastAPI app under uvicorn) on a random loopback port in a thread."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import uvicorn
from cagecap.server.app import create_app
from cagecap.server.controller import Controller, ServerConfig
from cagecap.server.security import TokenPolicy


@contextmanager
def running_server(config: ServerConfig, token: str | None = None,
                   timeout_s: float = 30.0) -> Iterator[tuple[str, Controller]]:
    """Yields (base_url, controller) once uvicorn serves; shuts it down (lifespan closes the controller)."""
    holder: dict[str, Controller] = {}

    def make() -> Controller:
        holder["c"] = Controller(config)
        return holder["c"]

    # bind port 0 here and hand uvicorn the socket: the port is ours from the start (no free-port race)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    app = create_app(make, TokenPolicy(token))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}", holder["c"]
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        sock.close()


def stop_process(proc: subprocess.Popen, timeout_s: float) -> None:
    """Ctrl-C a `cagecap` subprocess and reap it (killed when it does not exit within ``timeout_s``)."""
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()


def wait_for(pred, timeout_s: float = 20.0, every_s: float = 0.05, what: str = "condition"):  # noqa: ANN001
    """Poll ``pred()`` until it returns a truthy value; returns it, or raises AssertionError."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = pred()
        if last:
            return last
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what} (last: {last!r})")


def client(base: str, token: str | None = None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=base, headers=headers, timeout=20.0)


CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"  # Debian's package (tests/run.sh installs it as root)
BROWSER_MISSING = None if Path(CHROMIUM).is_file() else (
    "chromium is not installed, so the dashboard was NOT tested in a real browser: install it with "
    "`apt-get install chromium` (tests/run.sh does when run as root), or set CAGECAP_REQUIRE_BROWSER=1 "
    "to make its absence a failure")


def require_browser() -> None:
    """Skip (saying why) when chromium is missing; fail instead when CAGECAP_REQUIRE_BROWSER=1.

    With chromium present nothing is skipped: a missing Playwright or a browser that does not start
    fails the test."""
    import pytest

    if BROWSER_MISSING is None:
        return
    if os.environ.get("CAGECAP_REQUIRE_BROWSER") == "1":
        pytest.fail(BROWSER_MISSING)
    pytest.skip(BROWSER_MISSING)
CHROME_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--no-first-run"]


@contextmanager
def chromium_page(profile_dir: str, errors: list[str] | None = None) -> Iterator[object]:
    """A Playwright page in Debian's headless chromium with a fresh profile; page errors go to ``errors``."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(profile_dir, executable_path=CHROMIUM, args=CHROME_ARGS,
                                                    headless=True, viewport={"width": 1500, "height": 950})
        try:
            page = ctx.new_page()
            if errors is not None:
                page.on("pageerror", lambda e: errors.append(str(e)))
            yield page
        finally:
            ctx.close()
