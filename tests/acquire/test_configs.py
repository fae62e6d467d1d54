"""The bundled acquisition rigs load, and `cagecap trigger` broadcasts what it says."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest
import zmq
from cagecap.core import wire
from cagecap.core.rig import load_rig

from .conftest import REPO

pytestmark = pytest.mark.timeout(30)


@pytest.mark.parametrize("name, n, mode", [("viky", 3, "software"), ("gige-12cam-example", 12, "hardware"),
                                           ("v4l2-webcam-pair", 2, "software")])
def test_rig_configs_load(name: str, n: int, mode: str) -> None:
    rig = load_rig(REPO / "rig_configs" / f"{name}.yaml")
    assert len(rig.cameras) == n and rig.sync.mode == mode


def test_cagecap_trigger(zctx: zmq.Context) -> None:
    """A real `cagecap trigger` process binds a port of its choosing ("*"), says which, and broadcasts."""
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "trigger", "--rig",
                             str(REPO / "rig_configs" / "viky.yaml"), "--bind", "tcp://127.0.0.1:*",
                             "--fps", "200", "--count", "20", "--start-delay", "0.5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        m = re.search(r"200 Hz on (tcp://127\.0\.0\.1:\d+), 20 triggers", line)
        assert m, line
        sub = zctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(m.group(1))  # within the 0.5 s start delay
        got = []
        while len(got) < 20 and sub.poll(3000):
            got.append(wire.decode(sub.recv_multipart()))
        sub.close(0)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "sent 20 triggers" in out
    assert [m.number for m in got] == list(range(20)) and all(m.fps == 200.0 for m in got)
