"""Lifecycles: ``with`` closes a worker (its sockets, recording and camera source) and the recorders;
the worker's state is a :class:`wire.WorkerState` whose wire value is the plain string."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zmq
from cagecap.acquire.backends import MemorySource
from cagecap.acquire.frame_writer import AsyncRecorder
from cagecap.acquire.worker import RECORD_COLUMNS, CaptureWorker
from cagecap.core import wire
from cagecap.core.blobs import empty_blobs
from cagecap.core.rig import Rig
from cagecap.core.session import CameraRecorder

pytestmark = pytest.mark.timeout(30)


class CountingSource(MemorySource):
    """A MemorySource that counts close() calls (the worker must close the source it was given)."""

    closes = 0

    def close(self) -> None:
        self.closes += 1
        super().close()


def test_worker_context_closes_sockets_and_source(small_rig: Rig, render: Callable[[int], np.ndarray],
                                                  zctx: zmq.Context) -> None:
    cam = small_rig.cameras[0]
    pull = zctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    src = CountingSource(cam, 100.0, render, n_frames=4)
    with CaptureWorker(cam, src, None, sync_mode="freerun", fps=100.0, ctx=zctx,
                       blobs_endpoint=f"tcp://127.0.0.1:{port}", control_bind="tcp://127.0.0.1:0") as worker:
        assert worker.state is wire.WorkerState.STARTING
        assert worker.run() == 0
        assert worker.state is wire.WorkerState.STOPPED
        stats = wire.decode(wire.encode(worker.stats()))
        assert isinstance(stats, wire.WorkerStats) and stats.state == "stopped" and type(stats.state) is str
        assert src.closes == 0
    assert src.closes == 1
    assert worker.push is not None and worker.push.closed and worker.rep is not None and worker.rep.closed
    packets = [wire.decode(pull.recv_multipart()) for _ in range(4) if pull.poll(1000)]
    pull.close(0)
    assert [p.frame for p in packets] == [0, 1, 2, 3]


def test_worker_context_closes_on_error(small_rig: Rig, render: Callable[[int], np.ndarray],
                                        zctx: zmq.Context) -> None:
    cam = small_rig.cameras[0]
    src = CountingSource(cam, 100.0, render, n_frames=1)
    with pytest.raises(RuntimeError, match="inside the block"):
        with CaptureWorker(cam, src, None, sync_mode="freerun", fps=100.0, ctx=zctx, control_bind=None):
            raise RuntimeError("inside the block")
    assert src.closes == 1


def test_recorders_close_with_the_block(tmp_path: Path) -> None:
    blobs = empty_blobs()
    with CameraRecorder(tmp_path / "cam", RECORD_COLUMNS, write_images=False) as rec:
        with AsyncRecorder(rec) as writer:
            for i in range(5):
                assert writer.write(i, 1000 * i, None, blobs, (i, i, i, 500.0))
        assert writer.written == 5  # close() wrote what was queued
    rows = (tmp_path / "cam" / "frames.csv").read_text().splitlines()
    assert rows[0].split(",")[:2] == ["frame", "timestamp_ns"] and len(rows) == 6
