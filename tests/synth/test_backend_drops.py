"""The synthetic camera's frame accounting: every frame the take drops is reported as ``lost_before``
on the next delivered frame, also when reads time out in between (a read timeout shorter than a frame
period is what a worker's loop uses).  Counted against the take's own list of dropped frames."""

from __future__ import annotations

import time

import pytest
from cagecap.core.rig import rig_from_dict
from cagecap.synth.backend import make_source
from cagecap.synth.small_rig import small_synthetic_rig


def _source(sync: str, fps: float, drop: float):  # noqa: ANN202 -- a started SyntheticSource
    raw = small_synthetic_rig(1, scale=0.1, fps=fps, sync=sync).to_dict()
    raw["cameras"][0]["source"]["drop_frames"] = drop
    rig = rig_from_dict(raw)
    src = make_source(rig, rig.cameras[0], rig.fps)
    src.open()
    src.start()
    return src


def _check(src, frames: list) -> None:  # noqa: ANN001
    assert len(frames) >= 20, len(frames)
    last = frames[-1].device_frame_id - 1  # (the source numbers its frames n = 0, 1, ...; id n + 1)
    truth = sum(src.take.is_dropped(src.camera_id, src._frame(n)) for n in range(last + 1))
    reported = sum(f.lost_before for f in frames)
    assert len(frames) + reported == last + 1  # every frame number delivered or reported lost
    assert reported == truth, (reported, truth)
    assert 0.15 < truth / (last + 1) < 0.45  # the take drops ~30 %


@pytest.mark.parametrize("timeout_s", [0.002, 0.2])
def test_free_run_drops_are_all_reported(timeout_s: float) -> None:
    src = _source("freerun", 200.0, 0.3)
    frames, t_end = [], time.monotonic() + 0.6
    while time.monotonic() < t_end:
        f = src.read(timeout_s)
        if f is not None:
            frames.append(f)
    src.stop()
    _check(src, frames)


def test_triggered_drops_are_all_reported_across_timeouts() -> None:
    src = _source("software", 50.0, 0.3)
    frames = []
    for n in range(80):
        src.fire_trigger(n)
        while (f := src.read(0.001)) is not None:
            frames.append(f)
        assert src.read(0.0) is None  # nothing more: the dropped trigger's read timed out
    src.stop()
    _check(src, frames)
