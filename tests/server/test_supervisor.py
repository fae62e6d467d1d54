"""The process supervisor with real child processes: restart after a crash, events, clean stop."""

from __future__ import annotations

import signal
import sys
import time

from cagecap.server.supervisor import ProcessSpec, Supervisor

from tests.server.harness import wait_for

CRASHER = "import sys, time; print('up', flush=True); time.sleep(0.3); print('boom', flush=True); sys.exit(3)"
SLEEPER = "import signal, sys, time; signal.signal(signal.SIGINT, lambda *a: sys.exit(0)); time.sleep(60)"


def test_crashed_process_is_restarted_and_reported(tmp_path):
    with Supervisor(tmp_path / "logs", poll_s=0.05) as sup:
        sup.start(ProcessSpec("crasher", (sys.executable, "-c", CRASHER)))
        wait_for(lambda: sup.status()[0]["restarts"] >= 2, timeout_s=15, what="two restarts")
        events = sup.events()
        exits = [e for e in events if e["event"] == "exited"]
        assert len(exits) >= 2 and all(e["returncode"] == 3 for e in exits)
        assert "boom" in exits[0]["log_tail"]
        assert [e["event"] for e in events[:3]] == ["started", "exited", "restarted"]
        # back-off: the second restart waited longer than the first
        t = [e["time_ns"] for e in events]
        assert (t[4] - t[3]) > (t[2] - t[1])
        assert (tmp_path / "logs" / "crasher.log").read_text().count("boom") >= 2


def test_stop_is_graceful_and_not_a_crash(tmp_path):
    with Supervisor(tmp_path / "logs", poll_s=0.05) as sup:
        sup.start(ProcessSpec("sleeper", (sys.executable, "-c", SLEEPER)))
        time.sleep(0.5)
        pid = sup.pid("sleeper")
        assert pid is not None and sup.status()[0]["state"] == "running"
        t0 = time.monotonic()
        rc = sup.stop("sleeper")
        assert rc == 0 and time.monotonic() - t0 < 3  # SIGINT was enough
        assert sup.status() == [] and not [e for e in sup.events() if e["event"] == "exited"]


def test_kill_is_reported_with_the_signal(tmp_path):
    with Supervisor(tmp_path / "logs", poll_s=0.05) as sup:
        sup.start(ProcessSpec("victim", (sys.executable, "-c", SLEEPER)))
        pid = wait_for(lambda: sup.pid("victim"), what="pid")
        import os

        os.kill(pid, signal.SIGKILL)
        ev = wait_for(lambda: [e for e in sup.events() if e["event"] == "exited"], what="exit event")
        assert ev[0]["returncode"] == -signal.SIGKILL
        wait_for(lambda: sup.pid("victim") not in (None, pid), timeout_s=5, what="a new process")


TWICE = ("import signal, sys, time\n"
         "hits = []\n"
         "def h(*a):\n"
         "    hits.append(1)\n"
         "    if len(hits) > 1: sys.exit(9)  # a second Ctrl-C: give up cleaning\n"
         "signal.signal(signal.SIGINT, h)\n"
         "print('ready', flush=True)\n"
         "while not hits: time.sleep(0.01)\n"
         "time.sleep(0.5)  # cleaning up (closing files)\n"
         "sys.exit(0)\n")


def test_stop_many_interrupts_once(tmp_path):
    with Supervisor(tmp_path / "logs", poll_s=0.05) as sup:
        for i in range(3):
            sup.start(ProcessSpec(f"p{i}", (sys.executable, "-c", TWICE)))
        wait_for(lambda: all("ready" in (tmp_path / "logs" / f"p{i}.log").read_text().splitlines()
                             for i in range(3)), what="children ready")  # (the header line quotes the argv)
        assert sup.stop_many(["p0", "p1", "p2"]) == {"p0": 0, "p1": 0, "p2": 0}


def test_crash_loop_is_failed_with_its_last_error_line(tmp_path):
    failing = "import sys; print('loading rig', flush=True); sys.exit('error: cannot bind tcp://127.0.0.1:1: denied')"
    with Supervisor(tmp_path / "logs", poll_s=0.05, crash_loop_after=3) as sup:
        sup.start(ProcessSpec("looper", (sys.executable, "-c", failing)))
        row = wait_for(lambda: (r := sup.status()[0])["state"] == "failed" and r, timeout_s=20,
                       what="the crash loop given up")
        assert row["restarts"] == 2 and row["last_returncode"] == 1
        assert row["last_error"] == "error: cannot bind tcp://127.0.0.1:1: denied"
        time.sleep(1.5)  # and it is not restarted any more
        assert sup.status()[0]["restarts"] == 2 and sup.events()[-1]["event"] == "gave-up"
