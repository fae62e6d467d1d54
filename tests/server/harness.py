"""Run the real server (FastAPI app under uvicorn) on a random loopback port in a thread."""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import httpx
import uvicorn
from cagecap.server.app import create_app
from cagecap.server.controller import Controller, ServerConfig
from cagecap.server.security import TokenPolicy

from tests.conftest import free_port


@contextmanager
def running_server(config: ServerConfig, token: str | None = None,
                   timeout_s: float = 30.0) -> Iterator[tuple[str, Controller]]:
    """Yields (base_url, controller) once uvicorn serves; shuts it down (lifespan closes the controller)."""
    holder: dict[str, Controller] = {}

    def make() -> Controller:
        holder["c"] = Controller(config)
        return holder["c"]

    port = free_port()
    app = create_app(make, TokenPolicy(token))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="on"))
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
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


CHROMIUM = "/usr/bin/chromium"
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
