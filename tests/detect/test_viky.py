"""The documented Viky detector mapping finds the real Viky GenTL simulator's square (separate process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# The mapping docs/detection.md gives for rig_configs/viky.yaml (every device, Mono8 and RGBa8).
VIKY_DETECTOR = {"polarity": "dark", "threshold": 60, "min_area_px": 100}

SCRIPT = r"""
import json, os, sys
import numpy as np
import genicam
from harvesters.core import Harvester
from cagecap.detect import Detector

cfg = json.loads(sys.argv[1])
h = Harvester()
h.add_file(os.path.join(os.path.dirname(genicam.__file__), "viky.cti"))
h.update()
out = []
try:
    for dev in ("VikyTL_DEV_red", "VikyTL_DEV_green", "VikyTL_DEV_blue"):
        for fmt in ("RGBa8", "Mono8"):
            ia = h.create({"id_": dev})
            try:
                ia.remote_device.node_map.PixelFormat.value = fmt
                w = ia.remote_device.node_map.Width.value
                hh = ia.remote_device.node_map.Height.value
                det = Detector(cfg, resolution=(w, hh), pixel_format=fmt)
                ia.start()
                for _ in range(4):
                    with ia.fetch(timeout=3) as buf:
                        data = buf.payload.components[0].data.copy()
                    blobs = det.detect(data)
                    img = data.reshape(hh, w, -1)
                    ys, xs = np.nonzero((img[..., :3] != 255).any(axis=2))
                    out.append({"dev": dev, "fmt": fmt, "blobs": [[float(b["x"]), float(b["y"]), float(b["area"])]
                                                              for b in blobs],
                                "truth": [float(xs.min() + xs.max()) / 2, float(ys.min() + ys.max()) / 2]})
                ia.stop()
            finally:
                ia.destroy()
finally:
    h.reset()
print(json.dumps(out))
"""


def test_viky_square_found_on_every_device_and_format():
    try:
        import genicam  # noqa: F401
        import harvesters  # noqa: F401
    except ImportError as exc:  # the test env always has them (pyproject); say so if not
        pytest.fail(f"genicam/harvesters missing: {exc}")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    res = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(VIKY_DETECTOR)], capture_output=True, text=True,
                         env=env, cwd=REPO, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    rows = json.loads(res.stdout.strip().splitlines()[-1])
    assert len(rows) == 3 * 2 * 4
    for r in rows:
        assert len(r["blobs"]) == 1, r
        x, y, area = r["blobs"][0]
        assert abs(x - r["truth"][0]) < 1e-6 and abs(y - r["truth"][1]) < 1e-6, r
        assert area == 400  # the 20x20 square
