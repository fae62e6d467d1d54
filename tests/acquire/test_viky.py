"""Viky end to end: GenTL producer -> harvesters -> detection of the moving square -> ZeroMQ packets."""

from __future__ import annotations

import threading
from dataclasses import replace

import cv2
import numpy as np
import pytest
import zmq
from cagecap.acquire.worker_process import WorkerSpec, build_worker
from cagecap.core import wire
from cagecap.core.rig import load_rig

from .conftest import REPO, viky_square_centre

pytestmark = pytest.mark.timeout(60)
VIKY = str(REPO / "rig_configs" / "viky.yaml")


def test_viky_worker_streams_the_moving_square(zctx: zmq.Context) -> None:
    rig = load_rig(VIKY)
    rig = replace(rig, sync=replace(rig.sync, mode="freerun"))  # every device frame: consecutive numbers
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    n = 60
    spec = WorkerSpec(rig_path=VIKY, camera_id="green", blobs_endpoint=f"tcp://127.0.0.1:{port}",
                      control_bind="tcp://127.0.0.1:0", max_frames=n)
    worker = build_worker(spec, zctx, rig=rig)
    req = zctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.connect(worker.control_endpoint)
    try:
        t = threading.Thread(target=worker.run, daemon=True)
        t.start()
        packets = []
        preview = None
        while len(packets) < n and pull.poll(3000):
            packets.append(wire.decode(pull.recv_multipart()))
            if len(packets) == 10:
                req.send_multipart(wire.encode(wire.Control("preview", request_id=9, params={"max_width": 200})))
            if len(packets) > 10 and preview is None and req.poll(0):
                preview = wire.decode(req.recv_multipart())
        t.join(10)
        if preview is None and req.poll(2000):
            preview = wire.decode(req.recv_multipart())
    finally:
        req.close(0)
        pull.close(0)
        worker.close()
        worker.source.close()
    assert [p.frame for p in packets] == list(range(n))  # consecutive, from the first frame
    assert all(p.camera_id == "green" and p.blobs.size == 1 for p in packets)
    x = np.array([p.blobs["x"][0] for p in packets])
    y = np.array([p.blobs["y"][0] for p in packets])
    assert np.all(np.diff(x) == 1.0) and np.all(np.diff(y) == 1.0)  # 1 px per frame, exactly
    ex, ey = viky_square_centre(np.arange(1, n + 1))  # device frame ids count from 1
    assert np.array_equal(x, ex) and np.array_equal(y, ey)
    assert np.all(np.abs(packets[0].blobs["area"] - 400) < 1)  # the 20 x 20 square
    assert all(p.device_timestamp_ns == -1 for p in packets)  # Viky has no device clock
    assert all(p.host_timestamp_ns > 0 and p.flags & wire.FLAG_FREE_RUN for p in packets)
    ts = np.array([p.host_timestamp_ns for p in packets])
    assert np.all(np.diff(ts) > 0)
    s = worker.stats()
    assert sum(s.drops.values()) == 0 and s.frames == n
    assert isinstance(preview, wire.PreviewReply) and preview.request_id == 9
    img = cv2.imdecode(np.frombuffer(preview.jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (200, 200)  # 400 x 400 downscaled to max_width
    bx, by = preview.blobs["x"][0] / 2, preview.blobs["y"][0] / 2  # the square is dark in the preview too
    assert img[int(by), int(bx)] < 60 and np.median(img) > 200


def test_viky_genicam_settings_and_errors() -> None:
    from cagecap.acquire.backends.genicam import GenICamSource
    from cagecap.core.errors import AcquisitionError

    rig = load_rig(VIKY)
    cam = rig.cameras[0]
    src = GenICamSource(cam, rig.fps, replace(rig.sync, mode="hardware"))
    with pytest.raises(AcquisitionError, match="TriggerMode"):
        src.open()  # Viky has no trigger nodes: hardware sync cannot work, and we say so
    src.close()
    bad = replace(cam, source={**cam.source, "device_id": "VikyTL_DEV_purple"})
    with pytest.raises(AcquisitionError, match="VikyTL_DEV_red"):
        GenICamSource(bad, rig.fps, rig.sync).open()  # the message lists the devices that exist
    src = GenICamSource(replace(cam, exposure_us=500.0), rig.fps, rig.sync)
    src.open()
    try:
        assert not src.capabilities.software_trigger  # emulated
        assert any("ExposureTime" in n for n in src.notes)  # said clearly, not silently ignored
        assert src.configure({"exposure_us": 100})["exposure_us"] != "ok"
        assert src.describe()["device_id"] == "VikyTL_DEV_red"
    finally:
        src.close()
