"""LSL outlets of a live tracker, read by a pylsl inlet in another process (discovery kept on this
machine by the loopback configuration)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from cagecap.core import wire
from cagecap.core.rig import load_rig
from cagecap.synth import SyntheticTake
from cagecap.track.lsl_stream import LslConfig, loopback_config
from cagecap.track.streams import StreamBridge

from tests.conftest import REPO, live_tracker
from tests.stream_feed import feed, feed_and_collect, tracker_spec

pytest.importorskip("pylsl")
INLET = REPO / "tests" / "track" / "lsl_inlet_proc.py"


def test_lsl_inlet_gets_every_frame(tmp_path):
    n, slots = 300, 80
    rig = load_rig("synthetic-8cam")
    take = SyntheticTake(rig, motion="walk", n_frames=n, seed=31)
    spec = tracker_spec(rig, tmp_path, n)
    env = dict(os.environ, LSLAPICFG=loopback_config())
    with live_tracker(spec, (b"frame3d",)) as lt, \
            StreamBridge(lt.svc.frames_endpoint, lsl=LslConfig(slots=slots)) as br:
        # the outlet appears with the first SceneDescription: one frame creates it
        feed(lt.push, take, 1, 100.0)
        deadline = time.monotonic() + 10
        while br.lsl is None and time.monotonic() < deadline:
            time.sleep(0.05)
        inlet = subprocess.Popen([sys.executable, str(INLET), rig.name, "3", "0"], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, env=env)
        head = json.loads(inlet.stdout.readline())
        assert head.get("ready"), head
        time.sleep(0.5)
        first = lt.svc.frames_done  # frames before the inlet joined are not counted
        out, err = feed_and_collect(lt, take, n, 100.0, inlet)
    assert inlet.returncode == 0, err
    h = head["heads"]["markers"]
    assert h["count"] == 1 + 4 * slots and h["rate"] == rig.fps
    assert h["labels"][:5] == ["frame", "slot0_id", "slot0_X", "slot0_Y", "slot0_Z"]
    rows = [json.loads(line)["sample"] for line in out.splitlines()]
    ours = {m.frame: m for m in lt.got if isinstance(m, wire.Frame3D) and m.frame >= 0}
    sent = [f for f in ours if f >= first]
    got = {int(s[0]): s for s in rows}
    assert len(sent) >= 0.99 * (n - 1)
    assert len([f for f in sent if f in got]) >= 0.99 * len(sent)  # the inlet's share of the frames
    worst = 0.0
    for f, s in got.items():
        m = ours[f]
        a = np.array([np.nan if v is None else v for v in s[1:]], float).reshape(slots, 4)
        order = np.argsort(m.ids, kind="stable")[:slots]
        k = order.size
        assert np.array_equal(a[:k, 0].astype(int), m.ids[order]) and np.all(a[k:, 0] == -1)
        worst = max(worst, float(np.abs(a[:k, 1:] - m.xyz[order]).max()) if k else 0.0)
        assert np.all(np.isnan(a[k:, 1:]))
    assert worst <= 0.001  # mm: float32 rounding only
