"""`cagecap demo` as a user runs it (README's first command): URL printed, 8 cameras and 3D live, Ctrl-C."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import httpx

from tests.conftest import REPO
from tests.server.harness import stop_process, wait_for


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_demo_runs_the_synthetic_cage_live(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "demo", "--port", "0", "--fps", "10"],
                            cwd=tmp_path,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pids: list[int] = []
    try:
        url = None
        lines = []
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline and proc.stdout is not None:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"dashboard: (http://127\.0\.0\.1:\d+/)$", line.strip())
            url = m.group(1) if m else None
        assert url, "".join(lines)
        with httpx.Client(base_url=url, timeout=10) as c:
            assert "cagecap" in c.get("/").text
            rows = wait_for(lambda: (r := c.get("/api/cameras").json()) and all(x["state"] == "running"
                                                                                 and x["frames"] > 5 for x in r) and r,
                            timeout_s=60, what="the 8 synthetic cameras running")
            assert len(rows) == 8 and all(x["blob_count"] > 5 for x in rows)
            scene = wait_for(lambda: (s := c.get("/api/scene").json())["markers"] and s, timeout_s=30,
                             what="3D markers")
            assert len(scene["markers"]) >= 10
            pids = [p["pid"] for p in c.get("/api/status").json()["processes"] if p["pid"]]
            assert len(pids) == 10  # 8 workers, the tracker, the trigger master
    finally:
        stop_process(proc, 30)
    assert proc.returncode == 0
    wait_for(lambda: not any(_alive(p) for p in pids), timeout_s=10, what="every child gone")
    assert (tmp_path / "sessions").is_dir() and (tmp_path / ".cagecap" / "logs").is_dir()
