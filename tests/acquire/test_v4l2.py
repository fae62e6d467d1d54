"""V4L2 below the device (none can exist here): settings mapping, timestamp-gap drops, stamping."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from cagecap.acquire.backends.v4l2 import TimestampGapCounter, V4L2Source, capture_settings
from cagecap.core.errors import AcquisitionError
from cagecap.core.rig import SyncConfig, rig_from_dict

pytestmark = pytest.mark.timeout(30)


def _cam(**kw):
    c = {"id": "web", "backend": "v4l2", "resolution": [640, 480], "source": {"device": "/dev/video3"}}
    c.update(kw)
    return rig_from_dict({"name": "w", "fps": 30, "cameras": [c]}).cameras[0]


def test_gap_counter() -> None:
    g = TimestampGapCounter(fps=100.0)
    period = 10_000_000
    ts = [0, 1, 2, 3, 6, 7, 8, 10, 11]  # lost 4, 5 and 9
    jitter = [0, 1_000_000, -2_000_000, 0, 1_500_000, 0, 0, -3_000_000, 0]
    lost = [g.lost_before(t * period + j) for t, j in zip(ts, jitter)]
    assert lost == [0, 0, 0, 0, 2, 0, 0, 1, 0]
    assert g.lost_before(5 * period) == 0  # clock went backwards (driver restart): re-anchor, no count
    assert g.lost_before(6 * period) == 0


def test_settings_mapping() -> None:
    s = {x.name: x for x in capture_settings(_cam(exposure_us=2500, gain_db=3, pixel_format="Mono8"), 30.0)}
    assert s["fourcc"].value == cv2.VideoWriter.fourcc(*"GREY")
    assert (s["width"].value, s["height"].value, s["fps"].value) == (640, 480, 30)
    assert s["exposure_us"].prop == cv2.CAP_PROP_EXPOSURE and s["exposure_us"].value == 25.0  # 100 us units
    assert s["auto_exposure"].value == 1.0  # manual
    assert s["gain_db"].prop == cv2.CAP_PROP_GAIN
    s2 = {x.name: x for x in capture_settings(_cam(pixel_format="BGR8", source={"device": 0, "fourcc": "YUYV",
                                                                                  "buffer_count": 2}), 30.0)}
    assert s2["fourcc"].value == cv2.VideoWriter.fourcc(*"YUYV") and s2["buffer_count"].value == 2
    assert "exposure_us" not in s2


class FakeCapture:
    """cv2.VideoCapture stand-in: frames at 30 Hz kernel timestamps with frames 3 and 4 missing."""

    def __init__(self, device, refuse=()):
        self.device, self.props, self.refuse, self.i = device, {}, set(refuse), 0
        self.ts_ms = [k * 1000 / 30 for k in (0, 1, 2, 5, 6, 7)]

    def isOpened(self) -> bool:  # noqa: N802
        return self.device != "/dev/missing"

    def set(self, prop, value) -> bool:
        if prop in self.refuse:
            return False
        self.props[prop] = value
        return True

    def get(self, prop) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.ts_ms[self.i - 1]
        return float(self.props.get(prop, 0.0))

    def read(self):
        if self.i >= len(self.ts_ms):
            return False, None
        self.i += 1
        img = np.full((480, 640, 3), self.i, np.uint8)
        return True, img

    def release(self) -> None:
        self.device = None


def test_source_stamps_and_counts_drops() -> None:
    src = V4L2Source(_cam(exposure_us=1000), 30.0, SyncConfig("freerun"), capture_factory=FakeCapture)
    src.open()
    src.start()
    frames = [src.read(0.1) for _ in range(6)]
    assert src.read(0.1) is None
    src.close()
    assert [f.lost_before for f in frames] == [0, 0, 0, 2, 0, 0]
    assert [f.sequence for f in frames] == [0, 1, 2, 5, 6, 7]
    assert frames[3].device_timestamp_ns == round(5 * 1e9 / 30)
    assert frames[0].image.shape == (480, 640) and frames[0].exposure_us == 1000.0  # Mono8: one channel


def test_source_errors_say_what_to_do() -> None:
    with pytest.raises(AcquisitionError, match="v4l2-ctl"):
        V4L2Source(_cam(source={"device": "/dev/missing"}), 30.0, SyncConfig("freerun"),
                   capture_factory=FakeCapture).open()
    with pytest.raises(AcquisitionError, match="list-formats-ext"):
        V4L2Source(_cam(), 30.0, SyncConfig("freerun"),
                   capture_factory=lambda d: FakeCapture(d, refuse={cv2.CAP_PROP_FRAME_WIDTH})).open()
    with pytest.raises(AcquisitionError, match="trigger"):
        V4L2Source(_cam(), 30.0, SyncConfig("hardware"), capture_factory=FakeCapture)
    src = V4L2Source(_cam(), 30.0, SyncConfig("freerun"),
                     capture_factory=lambda d: FakeCapture(d, refuse={cv2.CAP_PROP_FPS}))
    src.open()  # a refused frame rate is a note, not an error
    assert any("fps" in n for n in src.notes)
    src.close()


def test_kernel_monotonic_timestamps_are_used_as_capture_time() -> None:
    import time

    class MonoCapture(FakeCapture):
        def __init__(self, device):
            super().__init__(device)
            now_ms = time.monotonic_ns() / 1e6
            self.ts_ms = [now_ms - 30.0 + k for k in range(3)]  # captured 30 ms ago (driver latency)

    src = V4L2Source(_cam(), 30.0, SyncConfig("software"), capture_factory=MonoCapture)
    src.open()
    src.start()
    f = src.read(0.1)
    src.close()
    assert f.capture_monotonic_ns == f.device_timestamp_ns
    assert 25e6 < f.host_monotonic_ns - f.capture_monotonic_ns < 1e9
    # an emulated trigger that arrived 10 ms ago must not claim a frame captured 30 ms ago
    from cagecap.acquire.trigger import EmulatedTriggerNumbering

    num = EmulatedTriggerNumbering(fps=30.0)
    num.arrived(0, f.host_monotonic_ns - 10_000_000)
    assert num.number(f) is None
    # other clocks (a camera's own epoch) are left alone
    src = V4L2Source(_cam(), 30.0, SyncConfig("freerun"), capture_factory=FakeCapture)
    src.open()
    src.start()
    assert src.read(0.1).capture_monotonic_ns == -1
    src.close()
