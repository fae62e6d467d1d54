"""The dashboard in a real headless browser (Debian's chromium driven by Playwright)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from types import SimpleNamespace

import httpx
import pytest

from tests.server.fakes import FakeTracker
from tests.server.harness import chromium_page, require_browser, running_server, wait_for


@pytest.fixture
def browser_page(tmp_path: Path):
    require_browser()  # required when chromium is installed; a skip says why and how to install it
    errors: list[str] = []
    with chromium_page(str(tmp_path / "chrome-profile"), errors) as page:
        yield page, errors


def tile_numbers(page, cam: str) -> tuple[int, str]:
    tile = page.locator(f'.tile[data-camera="{cam}"]')
    return int(tile.locator('[data-k="frames"]').inner_text()), tile.locator('[data-k="fps"]').inner_text()


def test_dashboard_tiles_update_and_scene_draws(offline_config, endpoints, fake_workers, browser_page, tmp_path):
    page, errors = browser_page
    with running_server(offline_config) as (base, controller):
        workers = [fake_workers(f"cam{i}") for i in range(8)]
        workers[2].inject("device", 4)
        workers[2].keep_dropping("device", 0.2)
        tracker = FakeTracker(endpoints.frames)
        try:
            page.goto(base + "/")
            page.wait_for_selector('.tile[data-camera="cam7"]', timeout=15000)
            assert page.locator(".tile").count() == 8
            wait_for(lambda: tile_numbers(page, "cam0")[0] > 0, what="frames in the cam0 tile")
            f1, fps = tile_numbers(page, "cam0")
            assert fps == "100.0"
            wait_for(lambda: tile_numbers(page, "cam0")[0] > f1 + 20, what="the frame counter to move")
            # the injected device drops turn cam2's device counter red (per mille > 0 in the last second)
            drop = page.locator('.tile[data-camera="cam2"] .drop[data-cause="device"]')
            wait_for(lambda: int(drop.locator("span").inner_text()) >= 4
                     and "now" in (drop.get_attribute("class") or ""), what="a red device drop counter")
            n_drop = int(drop.locator("span").inner_text())
            wait_for(lambda: int(drop.locator("span").inner_text()) > n_drop, what="the drop counter to count")
            assert "now" not in (page.locator('.tile[data-camera="cam0"] .drop[data-cause="device"]')
                                 .get_attribute("class") or "")
            # the 3D view draws the markers and follows new frames
            canvas = page.locator("canvas#scene")
            wait_for(lambda: canvas.get_attribute("data-markers") == "12", what="12 markers drawn")
            fr1 = int(canvas.get_attribute("data-frame") or -1)
            wait_for(lambda: int(canvas.get_attribute("data-frame") or -1) > fr1 + 5, what="new 3D frames")
            # a skeleton pose (once the tracker fits one) is drawn as bones
            controller.aggregator.handle(SimpleNamespace(KIND="skeleton", joints=[[0, 0, 950], [0, 0, 1450],
                                                                                  [0, 250, 1400], [0, -250, 1400]],
                                                         parents=[-1, 0, 1, 1]))
            wait_for(lambda: canvas.get_attribute("data-bones") == "3", what="3 bones drawn")
            # the latency histograms fill from the Frame3D timestamps (fake: 3 ms assembly, 1 ms processing...)
            text = httpx.get(base + "/metrics").text
            assert 'cagecap_tracked_markers 12.0' in text
            def metric(name: str) -> float:
                m = re.search(re.escape(name) + r" (\S+)", text)
                assert m, name
                return float(m.group(1))

            n = metric('cagecap_pipeline_latency_ms_count{stage="processing"}')
            assert n > 10  # the fake tracker: sent -> 3 ms -> received -> 1 ms -> published
            assert metric('cagecap_pipeline_latency_ms_bucket{le="1",stage="processing"}') == n
            assert metric('cagecap_pipeline_latency_ms_bucket{le="2",stage="assembly"}') == 0
            assert metric('cagecap_pipeline_latency_ms_bucket{le="3",stage="assembly"}') >= n
            assert metric('cagecap_pipeline_latency_ms_bucket{le="3",stage="end_to_end"}') == 0
            # pixels: markers are drawn in colour (the background and grid are grey)
            colourful = page.evaluate("""() => { const c = document.querySelector('canvas#scene');
                const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
                for (let i = 0; i < d.length; i += 4) { const mx = Math.max(d[i], d[i+1], d[i+2]),
                    mn = Math.min(d[i], d[i+1], d[i+2]); if (mx - mn > 80 && mx > 120) n++; } return n; }""")
            assert colourful > 100
            # previews arrive (fake workers answer with a JPEG)
            page.wait_for_function("""() => [...document.querySelectorAll('.tile img')]
                .filter(i => i.complete && i.naturalWidth > 0).length >= 4""", timeout=15000)
            # the detector threshold is changed live from a tile
            thr = page.locator('.tile[data-camera="cam3"] input[name="threshold"]')
            assert thr.input_value() == "60"  # from the rig file
            thr.fill("75")
            thr.dispatch_event("change")
            wait_for(lambda: workers[3].detector.get("threshold") == 75, what="the worker to get threshold 75")
            # session controls drive the server
            page.fill("#session-name", "browser-take")
            page.uncheck("#session-record")
            page.click("#btn-start")
            wait_for(lambda: page.locator("#state").inner_text().lower() == "live", what="state live")
            assert controller.machine.session is not None and controller.machine.session.name == "browser-take"
            page.fill("#session-name", "bad/name")
            page.click("#btn-stop")
            wait_for(lambda: page.locator("#state").inner_text().lower() == "idle", what="state idle")
            page.screenshot(path=os.environ.get("CAGECAP_SCREENSHOT") or str(tmp_path / "dashboard.png"))
        finally:
            tracker.close()
    assert errors == []
