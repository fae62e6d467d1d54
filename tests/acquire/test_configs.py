"""The bundled acquisition rigs load, and `cagecap trigger` broadcasts what it says."""

from __future__ import annotations

import threading

import pytest
import zmq
from cagecap.core import wire
from cagecap.core.rig import load_rig
from cagecap.server.cli import main as cagecap

from .conftest import REPO

pytestmark = pytest.mark.timeout(30)


@pytest.mark.parametrize("name, n, mode", [("viky", 3, "software"), ("gige-12cam-example", 12, "hardware"),
                                           ("v4l2-webcam-pair", 2, "software")])
def test_rig_configs_load(name: str, n: int, mode: str) -> None:
    rig = load_rig(REPO / "rig_configs" / f"{name}.yaml")
    assert len(rig.cameras) == n and rig.sync.mode == mode


def test_cagecap_trigger(zctx: zmq.Context, port: int) -> None:
    sub = zctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(f"tcp://127.0.0.1:{port}")
    codes: list[int] = []
    t = threading.Thread(target=lambda: codes.append(cagecap(
        ["trigger", "--rig", str(REPO / "rig_configs" / "viky.yaml"), "--bind", f"tcp://127.0.0.1:{port}",
         "--fps", "200", "--count", "20", "--start-delay", "0.5"])), daemon=True)
    t.start()
    got = []
    while len(got) < 20 and sub.poll(3000):
        got.append(wire.decode(sub.recv_multipart()))
    t.join(5)
    sub.close(0)
    assert codes == [0]
    assert [m.number for m in got] == list(range(20)) and all(m.fps == 200.0 for m in got)
