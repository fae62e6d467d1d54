"""Start-up fails loudly: a tracker whose port is taken is named with its error in /api/status notes."""

from __future__ import annotations

from pathlib import Path

import pytest
import zmq
from cagecap.server.controller import ServerConfig
from cagecap.server.pipeline import PipelineEndpoints
from cagecap.synth.small_rig import write_small_synthetic_rig

from .harness import client, running_server, wait_for


@pytest.mark.timeout(90)
def test_port_clash_is_named_in_the_status(tmp_path: Path, zctx: zmq.Context) -> None:
    eps = PipelineEndpoints.random()
    squatter = zctx.socket(zmq.PULL)  # another program holds the tracker's blobs port
    squatter.setsockopt(zmq.LINGER, 0)
    squatter.bind(eps.blobs)
    rig = write_small_synthetic_rig(tmp_path / "rig.yaml", n_cameras=1, fps=10.0)
    cfg = ServerConfig(rig=str(rig), sessions_dir=tmp_path / "s", run_dir=tmp_path / "run", endpoints=eps)
    try:
        with running_server(cfg) as (base, controller), client(base) as c:
            notes = wait_for(lambda: [n for n in c.get("/api/status").json()["notes"] if n.startswith("tracker ")],
                             timeout_s=60, every_s=0.3, what="the tracker's failure in the notes")
            assert "exit 2" in notes[0] and "cannot bind the blobs socket to " + eps.blobs in notes[0], notes
            row = next(p for p in c.get("/api/status").json()["processes"] if p["name"] == "tracker")
            assert "cannot bind" in row["last_error"]
    finally:
        squatter.close(0)
